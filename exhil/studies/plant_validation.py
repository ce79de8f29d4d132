"""The figures of docs/plant-validation.md: the plant linearised along the S1 cycle against the paper's
Eq. 7, Bode plots, and the closed-valve ring-down of both machines.

    python -m exhil.studies.plant_validation [--out docs]
    python -m exhil.studies.plant_validation --sensitivity     # the realistic boom with its estimates changed

Writes plant-validation-modes.png, plant-validation-bode.png, plant-ringdown.png and
plant-validation.json into --out, and prints the tables. The math is exhil/studies/plant_linearize.py's;
hil_tests/test_plant_validation.py checks the same comparison.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from exhil_lib.machine import JOINTS, load_machine
from exhil.running.run import build_cycle
from exhil_lib.scenario import load_scenario
from exhil.studies import plant_linearize as lz
from plant_server.model import ExcavatorPlant

#: operating points of the Bode plot: a moment of the cycle where that cylinder moves
BODE_TIMES = {"boom": 12.0, "arm": 4.5, "bucket": 8.5}
#: ring-down poses: the bucket in the air (S1's start) and lifted (end of lifting)
RING_POSES = {"start (0 s)": 0.0, "lifted (14.6 s)": 14.6}
RING_FORCE = {"boom": 20e3, "arm": 10e3, "bucket": 3e3}     # N for 10 ms


def cycle_modes(machine_name=None) -> list[dict]:
    machine = load_machine(machine_name)
    plant = ExcavatorPlant(machine)
    cycle = build_cycle(load_scenario("s1"), load_machine())
    rows = []
    for t in np.arange(0.5, 22.0, 0.5):
        ref = cycle.cylinder_reference(float(t))
        moving = [j for j in range(3) if abs(ref.velocity[j]) >= 0.02]
        if not moving:
            continue
        z, _ = lz.moving_point(plant, ref.position, ref.velocity)
        reached = plant.state.velocities
        for j in moving:
            try:
                mode = lz.numerical_mode(plant, z, j)
            except ValueError:            # overdamped there (the realistic machine's bucket in the soil)
                rows.append({"t": float(t), "joint": JOINTS[j], "overdamped": True})
                continue
            eq7 = lz.eq7_model(plant, z, j)
            printed = lz.eq7_model(plant, z, j, printed=True)
            rows.append({"t": float(t), "joint": JOINTS[j], "stroke_fraction": float(ref.position[j] / plant.strokes[j]),
                         "velocity_mm_s": float(ref.velocity[j] * 1e3), "reached_mm_s": float(reached[j] * 1e3),
                         "plant_hz": mode.natural_frequency / (2 * math.pi), "plant_zeta": mode.damping,
                         "eq7_hz": eq7.natural_frequency / (2 * math.pi), "eq7_zeta": eq7.damping,
                         "printed_hz": printed.natural_frequency / (2 * math.pi), "printed_zeta": printed.damping,
                         "V1_l": eq7.parts["V1"] * 1e3, "V2_l": eq7.parts["V2"] * 1e3, "m_t_kg": eq7.parts["m_t"]})
    return rows


#: the estimates of docs/plant-validation.md's "what it does not show", changed one at a time on the
#: realistic machine: its boom's hydraulic frequency at S1 points where the boom moves (and is reached)
SENSITIVITY_TIMES = (11.0, 12.0, 21.0)
SENSITIVITY = {
    "as estimated (hose wall 5e8 Pa, boom hoses 2.5 m)": {},
    "hose wall rigid (1e12 Pa)": {"lines": {"hose_wall_bulk_modulus": 1.0e12}},
    "hose wall 2.5e8 Pa": {"lines": {"hose_wall_bulk_modulus": 2.5e8}},
    "hose wall 1e9 Pa": {"lines": {"hose_wall_bulk_modulus": 1.0e9}},
    "boom hoses 1.25 m": {"cylinders": {"boom": {"hose_length": 1.25}}},
    "boom hoses 5 m": {"cylinders": {"boom": {"hose_length": 5.0}}},
}


def estimate_sensitivity(variants=None, times=SENSITIVITY_TIMES) -> list[dict]:
    """The realistic boom's linearised hydraulic frequency at `times` of S1, per variant of SENSITIVITY."""
    from exhil_lib.machine import with_plant_overrides

    cycle = build_cycle(load_scenario("s1"), load_machine())
    base = load_machine("realistic")
    rows = []
    for label in variants or SENSITIVITY:
        plant = ExcavatorPlant(with_plant_overrides(base, {"machine": SENSITIVITY[label]}))
        for t in times:
            ref = cycle.cylinder_reference(t)
            z, _ = lz.moving_point(plant, ref.position, ref.velocity)
            mode = lz.numerical_mode(plant, z, 0)
            rows.append({"variant": label, "t": t, "stroke_fraction": float(ref.position[0] / plant.strokes[0]),
                         "velocity_mm_s": float(ref.velocity[0] * 1e3),
                         "reached_mm_s": float(plant.state.velocities[0] * 1e3),
                         "plant_hz": mode.natural_frequency / (2 * math.pi), "plant_zeta": mode.damping})
    return rows


def print_sensitivity(rows) -> None:
    base = {r["t"]: r["plant_hz"] for r in rows if r["variant"] == next(iter(SENSITIVITY))}
    print("realistic machine, boom: hydraulic frequency (Hz) at S1 points, each estimate changed alone")
    print("| variant | " + " | ".join(f"{t:g} s ({next(r['stroke_fraction'] for r in rows if r['t'] == t):.2f} "
                                      f"of stroke)" for t in SENSITIVITY_TIMES) + " |")
    print("|---|" + "---|" * len(SENSITIVITY_TIMES))
    for label in SENSITIVITY:
        cells = []
        for t in SENSITIVITY_TIMES:
            r = next(r for r in rows if r["variant"] == label and r["t"] == t)
            cells.append(f"{r['plant_hz']:.2f} ({100 * (r['plant_hz'] / base[t] - 1):+.0f} %)"
                         + ("" if _reached(r) else f"; driven at {r['reached_mm_s']:.0f} mm/s, not the "
                                                    f"cycle's {r['velocity_mm_s']:.0f}"))
        print(f"| {label} | " + " | ".join(cells) + " |")


def _reached(row) -> bool:
    """The open-loop drive reached the cycle's speed (within 10 %) at that point."""
    return abs(row["reached_mm_s"] - row["velocity_mm_s"]) <= 0.1 * abs(row["velocity_mm_s"])


def ringdowns() -> dict:
    out = {}
    traces = {}
    cycle = build_cycle(load_scenario("s1"), load_machine())
    for name in ("mini_excavator", "realistic"):
        plant = ExcavatorPlant(load_machine(name))
        for pose, t in RING_POSES.items():
            pos = cycle.cylinder_reference(t).position
            for j, joint in enumerate(JOINTS):
                try:
                    f, zeta, ts, ys = lz.closed_valve_ringing(plant, pos, j, RING_FORCE[joint])
                    out[f"{name}/{pose}/{joint}"] = {"hz": f, "zeta": zeta, "swing_mm": float(np.ptp(ys) * 1e3)}
                    traces[(name, pose, joint)] = (ts, ys)
                except ValueError as exc:
                    out[f"{name}/{pose}/{joint}"] = {"error": str(exc)}
    return out, traces


def plot_modes(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for c, joint in enumerate(JOINTS):
        r = [x for x in rows if x["joint"] == joint and not x.get("overdamped")]
        t = [x["t"] for x in r]
        ax[0, c].plot(t, [x["plant_hz"] for x in r], "ko", label="plant, linearised")
        ax[0, c].plot(t, [x["eq7_hz"] for x in r], "r+", ms=9, label="Eq. 7, V and K_ce at the pose")
        ax[0, c].plot(t, [x["printed_hz"] for x in r], "bx", label="Eq. 7, V = V1 + V2")
        ax[1, c].plot(t, [x["plant_zeta"] for x in r], "ko")
        ax[1, c].plot(t, [x["eq7_zeta"] for x in r], "r+", ms=9)
        ax[1, c].plot(t, [x["printed_zeta"] for x in r], "bx")
        ax[0, c].set_title(f"{joint} cylinder")
        ax[1, c].set_xlabel("S1 cycle time (s)")
    ax[0, 0].set_ylabel("hydraulic natural frequency (Hz)")
    ax[1, 0].set_ylabel("damping ratio")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle("The paper's machine along S1: the linearised plant (other joints locked) against Eq. 7")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_bode(path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    machine = load_machine()
    plant = ExcavatorPlant(machine)
    cycle = build_cycle(load_scenario("s1"), machine)
    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5))
    for c, joint in enumerate(JOINTS):
        t = BODE_TIMES[joint]
        ref = cycle.cylinder_reference(t)
        z, _ = lz.moving_point(plant, ref.position, ref.velocity)
        f = np.geomspace(0.3, 500.0, 400)
        p, m = lz.bode(plant, z, c, f)
        printed = lz.eq7_model(plant, z, c, printed=True)
        _, mp = lz.bode(plant, z, c, f, model=printed)
        for h, style, label in ((p, "k-", "plant, linearised"), (m, "r--", "Eq. 7, V and K_ce at the pose"),
                                (mp, "b:", "Eq. 7, V = V1 + V2")):
            ax[0, c].loglog(f, np.abs(h) * 1e3, style, label=label)
            ax[1, c].semilogx(f, np.unwrap(np.angle(h)) * 180 / math.pi, style)
        ax[0, c].set_title(f"{joint}, S1 at {t:g} s ({ref.velocity[c] * 1e3:+.0f} mm/s)")
        ax[1, c].set_xlabel("frequency (Hz)")
    ax[0, 0].set_ylabel("|y / x_v| (mm per unit spool opening)")
    ax[1, 0].set_ylabel("phase (deg)")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle("Spool position -> cylinder position, the paper's machine")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_ringdown(traces, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    for c, joint in enumerate(("boom", "arm")):
        for name, style in (("mini_excavator", "k-"), ("realistic", "r-")):
            key = (name, "start (0 s)", joint)
            if key in traces:
                ts, ys = traces[key]
                ax[c].plot(ts, (ys - ys[-1]) * 1e3, style, lw=0.9, label=name)
        ax[c].set_title(f"{joint}: valves closed, {RING_FORCE[joint] / 1e3:g} kN for 10 ms on the rod")
        ax[c].set_xlabel("time (s)")
        ax[c].set_xlim(0.0, 1.0)
    ax[0].set_ylabel("cylinder position, from where it settles (mm)")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--sensitivity", action="store_true",
                    help="only print the realistic boom's frequency with its estimates changed (hose wall, hoses)")
    a = ap.parse_args(argv)
    if a.sensitivity:
        print_sensitivity(estimate_sensitivity())
        return
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = cycle_modes()
    real_rows = cycle_modes("realistic")
    rings, traces = ringdowns()
    plot_modes(rows, out / "plant-validation-modes.png")
    plot_bode(out / "plant-validation-bode.png")
    plot_ringdown(traces, out / "plant-ringdown.png")
    (out / "plant-validation.json").write_text(json.dumps({"paper": rows, "realistic": real_rows,
                                                           "ringdown": rings}, indent=1) + "\n")
    for label, rs in (("paper's machine", rows), ("realistic machine", real_rows)):
        print(f"\n{label}: worst deviation of Eq. 7 (V, K_ce at the pose) from the linearised plant, per cylinder")
        print("| cylinder | points | within 10 % | worst frequency | worst damping | (points with zeta < 0.4) |")
        print("|---|---|---|---|---|---|")
        for joint in JOINTS:
            over = sum(1 for x in rs if x["joint"] == joint and x.get("overdamped"))
            missed = sum(1 for x in rs if x["joint"] == joint and not x.get("overdamped") and not _reached(x))
            r = [x for x in rs if x["joint"] == joint and not x.get("overdamped") and _reached(x)]
            ok = [x for x in r if x["plant_zeta"] < 0.4]
            dw = max((abs(x["eq7_hz"] / x["plant_hz"] - 1) for x in ok), default=float("nan"))
            dz = max((abs(x["eq7_zeta"] / x["plant_zeta"] - 1) for x in ok), default=float("nan"))
            within = sum(1 for x in r if abs(x["eq7_hz"] / x["plant_hz"] - 1) <= 0.1
                         and abs(x["eq7_zeta"] / x["plant_zeta"] - 1) <= 0.1)
            fr = [x["plant_hz"] for x in r]
            print(f"| {joint} | {len(r)} (+{over} overdamped, {missed} speed not reached) | {within} | "
                  f"{dw * 100:.1f} % | {dz * 100:.1f} % | {len(ok)}; {min(fr):.1f}-{max(fr):.1f} Hz |")
    print("\nclosed-valve ring-down (first three cycles)")
    print("| machine | pose | cylinder | frequency (Hz) | damping ratio | swing (mm) |")
    print("|---|---|---|---|---|---|")
    for key, r in rings.items():
        name, pose, joint = key.split("/")
        if "error" in r:
            print(f"| {name} | {pose} | {joint} | - | - | ({r['error']}) |")
        else:
            print(f"| {name} | {pose} | {joint} | {r['hz']:.1f} | {r['zeta']:.3f} | {r['swing_mm']:.2f} |")


if __name__ == "__main__":
    main()
