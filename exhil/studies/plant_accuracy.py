"""How accurate the plant's integration is and what it costs: each integration (scheme x substeps) against a
fine reference over the same command history, and the choice of the leanest one within the sensors' resolution.

    python -m exhil.studies.plant_accuracy [--json docs/plant-accuracy.json] [--no-closed-loop]
    python -m exhil.studies.plant_accuracy --costs-only --json docs/plant-accuracy.json

For the paper's machine (profile bench) and the realistic machine (profile realistic), on S1 and S2:
- the closed loop (FO-ASTSMC, the bus-free simulation, the plant at euler with 20 substeps: the
  machines' integration before this study) gives the command history: every period's valve commands
  and rod loads, as the plant received them;
- that history is replayed open loop through the plant at each integration and compared with the
  reference (the trapezoidal scheme at 400 substeps per 1 ms period, itself checked against 800): the
  cylinder positions (um) and the chamber and supply pressures (bar), over the whole run (an open-loop
  replay: a small phase error of a lightly damped oscillation grows to its amplitude) and over windows of
  10 ms and 100 ms that each start from the reference's state (what the integration adds within the time
  the closed loop takes to correct it);
- the kernel's own cost per period over the replay (`exhil.benchmarks.plant.kernel_replay`: process
  CPU time of the compiled calls, medians of interleaved repetitions);
- the choice, per machine: the cheapest integration whose worst position error over the 100 ms windows
  (S1 and S2) is within one step of the position signal's resolution (the DBC's 5 um);
- with the closed loop (default): every controller's S1 and S2 tracking figures at the reference, at
  euler with 20 substeps and at the chosen integration, beside their spread under a change no one would
  call a change (the arm's Coulomb friction x (1 +- 1e-5), at the chosen integration).
Every figure but the costs is deterministic and independent of the integration the machine files set;
--costs-only measures the costs again (in a quieter hour: the host's load moves them) into an existing JSON,
its accuracy figures kept, and makes the choice again with them.
docs/plant.md ("Integration") has the figures and the choice.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exhil_lib.machine import JOINTS, with_plant_overrides

MACHINES = (("bench", None), ("realistic", "realistic"))     # (label, profile)
SCENARIOS = ("s1", "s2")
CONTROLLERS = ("fo-astsmc", "tsmc", "afsmc", "pid")
HISTORY_CONTROLLER = "fo-astsmc"
HISTORY_INTEGRATION = ("euler", 20)
REFERENCE = ("trapezoidal", 400)
REFERENCE_CHECK = (("trapezoidal", 800), ("euler", 400))
INTEGRATIONS = ([("euler", n) for n in (200, 100, 40, 20, 10, 5, 2)]
                + [("trapezoidal", n) for n in (100, 40, 32, 25, 20, 16, 10, 8, 5, 4, 2)])
WINDOWS = (10, 100)          # periods (1 ms each)
DECIDING_WINDOW = 100
COST_REPEATS = 5
PERTURBATION = 1e-5          # relative change of the arm's Coulomb friction for the closed loop's spread


@dataclass
class History:
    """What the plant received in one closed-loop run, and what it gave."""

    label: str                # machine label
    scenario: str
    machine: object           # the plant's machine (scenario overrides applied)
    integration: tuple        # (scheme, substeps) the run used
    dt: float
    start: np.ndarray         # reset positions, m
    start_forces: object      # reset rod loads, N (or None)
    commands: np.ndarray      # (n, 3) valve commands of each period
    forces: np.ndarray        # (n, 3) rod loads of each period, N
    positions: np.ndarray     # (n, 3) the plant's positions after each period, m
    final_state: np.ndarray   # the integrator's state after the last period
    resolution: float         # one step of the position signal, m
    metrics: dict             # the run's tracking figures


@contextmanager
def recorded_plants():
    """Inside: every plant the bus-free simulation builds records its inputs and outputs (a list of the
    plants, in order). The plant is the real one (a subclass that keeps what it was given)."""
    import plant_server.model as model        # the plant factory builds the built-in plant from here

    original = model.ExcavatorPlant
    plants = []

    class RecordingPlant(original):
        def reset(self, positions, external_forces=None):
            self.recorded = {"start": np.array(positions, dtype=float).copy(),
                             "start_forces": None if external_forces is None else np.array(external_forces, float),
                             "commands": [], "forces": [], "positions": [], "dt": None}
            return super().reset(positions, external_forces)

        def step(self, dt, spool_commands, external_forces=None):
            r = self.recorded
            r["dt"] = dt
            r["commands"].append(np.array(spool_commands, dtype=float))
            r["forces"].append(np.zeros(3) if external_forces is None else np.array(external_forces, float))
            st = super().step(dt, spool_commands, external_forces)
            r["positions"].append(st.positions)
            return st

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            plants.append(self)

    model.ExcavatorPlant = RecordingPlant
    try:
        yield plants
    finally:
        model.ExcavatorPlant = original


def record(label: str, profile_name, scenario: str, controller: str = HISTORY_CONTROLLER, cfg=None,
           integration=None) -> History:
    """The command history of one bus-free closed-loop run (the plant at `integration`, (scheme, substeps);
    None: the machine's own)."""
    from dbc.codec import BusContract
    from exhil.studies.plant_study import scenario_with
    from exhil.running.run import RunConfig, resolve_profile
    from exhil.running.sim import simulate
    from exhil_lib import roles

    name = scenario
    with tempfile.TemporaryDirectory() as tmp:
        if integration is not None:
            scheme, n = integration
            scenario = str(scenario_with(name, {"integration.scheme": scheme, "integration.max_substep": 1e-3 / n},
                                         Path(tmp), f"{scheme}-{n}"))
        cfg = cfg or RunConfig(scenario=scenario, controller=controller, profile=profile_name)
        profile = resolve_profile(cfg)
        with recorded_plants() as plants:
            result = simulate(cfg, profile=profile)
    if not plants or plants[-1].recorded["dt"] is None:
        raise RuntimeError("the simulation stepped no plant built through plant_server.model.ExcavatorPlant: "
                           "update exhil.studies.plant_accuracy.recorded_plants")
    p = plants[-1]
    r = p.recorded
    contract = BusContract.from_profile(profile)
    integ = p.machine.integration
    return History(label, name, p.machine, (integ.scheme, p.substeps), r["dt"], r["start"], r["start_forces"],
                   np.array(r["commands"]), np.array(r["forces"]), np.array(r["positions"]), p.state_vector(),
                   max(contract.resolution(role) for role in roles.POSITION), result.metrics)


def with_integration(machine, scheme: str, substeps: int, dt: float):
    return with_plant_overrides(machine, {"integration.scheme": scheme, "integration.max_substep": dt / substeps})


def replay(h: History, scheme: str, substeps: int, *, restart_every: int = 0, restart_states=None,
           keep_states_every: int = 0):
    """Open-loop replay of the history at one integration: positions (n, 3) m, pressures (n, 7) Pa (cap x3,
    rod x3, supply) after each period; with restart_every, the plant restarts from restart_states[k //
    restart_every] at every k % restart_every == 0; with keep_states_every, the states at those periods."""
    from plant_server.model import ExcavatorPlant

    plant = ExcavatorPlant(with_integration(h.machine, scheme, substeps, h.dt))
    plant.reset(h.start, h.start_forces)
    n = len(h.commands)
    y = np.empty((n, 3))
    p = np.empty((n, 7))
    kept = []
    for k in range(n):
        if keep_states_every and k % keep_states_every == 0:
            kept.append(plant.state_vector())
        if restart_every and k % restart_every == 0:
            plant.load_state(restart_states[k // restart_every])
        st = plant.step(h.dt, h.commands[k], h.forces[k])
        y[k] = st.positions
        p[k, 0:3] = st.cap_pressures
        p[k, 3:6] = st.rod_pressures
        p[k, 6] = st.supply_pressure
    return y, p, kept


def errors(y, p, y_ref, p_ref) -> dict:
    ey = np.abs(y - y_ref)
    ep = np.abs(p[:, :6] - p_ref[:, :6])
    es = np.abs(p[:, 6] - p_ref[:, 6])
    return {"position_max_um": float(ey.max()) * 1e6, "position_rms_um": float(np.sqrt((ey ** 2).mean())) * 1e6,
            "position_p99_um": float(np.percentile(ey, 99)) * 1e6,
            "position_max_um_per_joint": {j: float(ey[:, i].max()) * 1e6 for i, j in enumerate(JOINTS)},
            "chamber_pressure_max_bar": float(ep.max()) / 1e5,
            "chamber_pressure_rms_bar": float(np.sqrt((ep ** 2).mean())) / 1e5,
            "supply_pressure_max_bar": float(es.max()) / 1e5}


def reference(h: History, every: int = math.gcd(*WINDOWS)):
    """The reference's replay of h: positions, pressures, and its states every `every` periods."""
    return replay(h, *REFERENCE, keep_states_every=every)


def window_errors(h: History, scheme: str, substeps: int, window: int, ref, every: int = math.gcd(*WINDOWS)) -> dict:
    """The errors of one integration over windows of `window` periods, each restarted from the reference's
    state (ref: `reference(h, every)`)."""
    y_ref, p_ref, states = ref
    y, p, _ = replay(h, scheme, substeps, restart_every=window, restart_states=states[::window // every])
    return errors(y, p, y_ref, p_ref)


def accuracy(h: History, progress=print) -> dict:
    """Every integration of INTEGRATIONS (and the reference's checks) against the reference, over h."""
    ref = reference(h)
    y_ref, p_ref, _ = ref
    out = {"periods": len(h.commands), "rows": []}
    # the replay at the run's own integration is the run itself, to the bit (the history is complete)
    y_own, _, _ = replay(h, *h.integration)
    out["replay_equals_run"] = bool(np.array_equal(y_own, h.positions))
    if not out["replay_equals_run"]:
        raise RuntimeError(f"{h.label} {h.scenario}: the replay at the run's own integration differs from the run")
    for scheme, n in REFERENCE_CHECK + tuple(INTEGRATIONS):
        y, p, _ = replay(h, scheme, n)
        row = {"scheme": scheme, "substeps": n, "substep_us": h.dt / n * 1e6, "whole_run": errors(y, p, y_ref, p_ref)}
        for w in WINDOWS:
            row[f"window_{w}ms"] = window_errors(h, scheme, n, w, ref)
        row["reference_check"] = (scheme, n) in REFERENCE_CHECK
        out["rows"].append(row)
        wd = row[f"window_{DECIDING_WINDOW}ms"]
        progress(f"  {h.label:9s} {h.scenario} {scheme:11s} {n:3d} substeps: position max {wd['position_max_um']:7.2f} "
                 f"um over {DECIDING_WINDOW} ms windows (whole run {row['whole_run']['position_max_um']:7.2f}, "
                 f"RMS {row['whole_run']['position_rms_um']:6.2f}); chamber pressure max "
                 f"{wd['chamber_pressure_max_bar']:6.3f} bar")
    return out


def kernel_costs(histories: list[History], integrations) -> dict:
    """{label: {(scheme, n): median kernel CPU us per period}} over each machine's S1 history, the
    integrations interleaved in each repetition."""
    from exhil.benchmarks.plant import kernel_replay
    from plant_server.model import ExcavatorPlant

    samples = {}
    plants = {}
    for h in histories:
        for scheme, n in integrations:
            plant = ExcavatorPlant(with_integration(h.machine, scheme, n, h.dt))
            plant.reset(h.start, h.start_forces)
            plants[h.label, scheme, n] = (plant, h)
            kernel_replay(plant, h.dt, h.commands[:200], h.forces[:200])        # warm: compiled, cached
    for _ in range(COST_REPEATS):
        for key, (plant, h) in plants.items():
            r = kernel_replay(plant, h.dt, h.commands, h.forces)
            samples.setdefault(key, []).append(r["cpu_s"][0] / r["periods"] * 1e6)
    out = {}
    for (label, scheme, n), s in samples.items():
        out.setdefault(label, {})[f"{scheme}:{n}"] = statistics.median(s)
    return out


def choose(label: str, acc: list[dict], costs: dict, bound_um: float) -> dict:
    """The cheapest integration whose worst position error over the deciding windows, over the machine's
    scenarios, is within bound_um."""
    worst = {}
    for a in acc:
        for row in a["rows"]:
            if row["reference_check"]:
                continue
            key = f"{row['scheme']}:{row['substeps']}"
            worst[key] = max(worst.get(key, 0.0), row[f"window_{DECIDING_WINDOW}ms"]["position_max_um"])
    within = [k for k, v in worst.items() if v <= bound_um]
    if not within:
        return {"machine": label, "choice": None, "worst_um": worst}
    best = min(within, key=lambda k: costs[k])
    scheme, n = best.split(":")
    return {"machine": label, "choice": best, "scheme": scheme, "substeps": int(n), "max_substep": 1e-3 / int(n),
            "worst_position_error_um": worst[best], "kernel_us_per_period": costs[best], "worst_um": worst}


def closed_loop(label: str, profile_name, integrations, spread_at, controllers, progress=print) -> list[dict]:
    """Each controller's S1 and S2 figures at each integration, and at the integration spread_at with the
    arm's Coulomb friction x (1 +- PERTURBATION)."""
    from exhil.studies.plant_study import scenario_with
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    from exhil_lib.machine import load_machine

    base_machine = load_machine(profile_name) if profile_name else load_machine()
    friction = base_machine.cylinders["arm"].coulomb_friction
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in SCENARIOS:
            cases = [(f"{s}:{n}", {"integration.scheme": s, "integration.max_substep": 1e-3 / n})
                     for s, n in integrations]
            scheme, n = spread_at
            cases += [(f"{scheme}:{n}, friction x (1 {'+' if sign > 0 else '-'} {PERTURBATION:g})",
                       {"integration.scheme": scheme, "integration.max_substep": 1e-3 / n,
                        "cylinders.arm.coulomb_friction": friction * (1.0 + sign * PERTURBATION)}) for sign in (1, -1)]
            for key, overrides in cases:
                path = scenario_with(scenario, overrides, Path(tmp), f"{label}-{len(rows)}")
                for controller in controllers:
                    r = simulate(RunConfig(scenario=str(path), controller=controller, profile=profile_name))
                    a = r.metrics["average"] if r.metrics else {"rmse_mm": math.nan, "maxe_mm": math.nan}
                    rows.append({"machine": label, "scenario": scenario, "controller": controller, "case": key,
                                 "rmse_mm": a["rmse_mm"], "maxe_mm": a["maxe_mm"],
                                 "fault": None if r.fault is None else r.fault["fault"]})
                    progress(f"  closed loop {label:9s} {scenario} {controller:9s} {key:26s} RMSE "
                             f"{a['rmse_mm'] * 1e3:8.3f} um  MAXE {a['maxe_mm'] * 1e3:8.2f} um")
    return rows


def run_study(closed: bool = True, controllers=CONTROLLERS, progress=print) -> dict:
    t0 = time.perf_counter()
    histories = {(label, sc): record(label, prof, sc, integration=HISTORY_INTEGRATION)
                 for label, prof in MACHINES for sc in SCENARIOS}
    bound_um = max(h.resolution for h in histories.values()) * 1e6
    result = {"reference": {"scheme": REFERENCE[0], "substeps": REFERENCE[1]}, "bound_um": bound_um,
              "deciding_window_ms": DECIDING_WINDOW, "history_controller": HISTORY_CONTROLLER,
              "history_integration": list(HISTORY_INTEGRATION), "cases": []}
    acc = {}
    for (label, sc), h in histories.items():
        a = accuracy(h, progress)
        acc.setdefault(label, []).append(a)
        result["cases"].append({"machine": label, "scenario": sc, "integration": list(h.integration),
                                "tracking": h.metrics["average"], **a})
    progress("  kernel cost per period over the S1 replays ...")
    costs = kernel_costs([histories[label, "s1"] for label, _ in MACHINES], INTEGRATIONS)
    result["kernel_us_per_period"] = costs
    result["choice"] = {label: choose(label, acc[label], costs[label], bound_um) for label, _ in MACHINES}
    if closed:
        rows = []
        for label, prof in MACHINES:
            chosen = result["choice"][label]
            integ = [REFERENCE, HISTORY_INTEGRATION]
            spread_at = HISTORY_INTEGRATION
            if chosen["choice"]:
                spread_at = (chosen["scheme"], chosen["substeps"])
                if spread_at not in integ:
                    integ.append(spread_at)
            rows += closed_loop(label, prof, integ, spread_at, controllers, progress)
        result["closed_loop"] = rows
    result["wall_s"] = time.perf_counter() - t0
    return result


def measure_costs_again(r: dict, progress=print) -> dict:
    """r (a study's JSON) with the kernel costs measured again and the choice made again with them."""
    t0 = time.perf_counter()
    histories = [record(label, prof, "s1", integration=HISTORY_INTEGRATION) for label, prof in MACHINES]
    progress("  kernel cost per period over the S1 replays ...")
    costs = kernel_costs(histories, INTEGRATIONS)
    cases = {label: [c for c in r["cases"] if c["machine"] == label] for label, _ in MACHINES}
    return {**r, "kernel_us_per_period": costs,
            "choice": {label: choose(label, cases[label], costs[label], r["bound_um"]) for label, _ in MACHINES},
            "costs_wall_s": time.perf_counter() - t0}


def report(r: dict) -> str:
    """The figures as Markdown tables (docs/plant.md, "Integration")."""
    out = []
    ref = r["reference"]
    w = r["deciding_window_ms"]
    out.append(f"Position error against the reference ({ref['scheme']}, {ref['substeps']} substeps), um: worst over "
               f"{w} ms windows / over 10 ms windows / whole open-loop run (RMS over the run); worst chamber "
               f"pressure error over {w} ms windows, bar. Worst of S1 and S2.")
    for label, _ in MACHINES:
        cases = [c for c in r["cases"] if c["machine"] == label]
        costs = r["kernel_us_per_period"][label]
        out += ["", f"**{label}** (kernel us per period: median CPU over the S1 replay)", "",
                "| scheme | substeps | position, um | pressure, bar | kernel us / period |", "|---|---|---|---|---|"]
        keys = [(row["scheme"], row["substeps"]) for row in cases[0]["rows"]]
        for scheme, n in keys:
            rows = [next(x for x in c["rows"] if (x["scheme"], x["substeps"]) == (scheme, n)) for c in cases]
            pw = max(x[f"window_{w}ms"]["position_max_um"] for x in rows)
            p10 = max(x["window_10ms"]["position_max_um"] for x in rows)
            pr = max(x["whole_run"]["position_max_um"] for x in rows)
            prms = max(x["whole_run"]["position_rms_um"] for x in rows)
            pp = max(x[f"window_{w}ms"]["chamber_pressure_max_bar"] for x in rows)
            cost = costs.get(f"{scheme}:{n}")
            out.append(f"| {scheme} | {n} | {pw:.2f} / {p10:.2f} / {pr:.1f} ({prms:.2f}) | {pp:.3f} | "
                       f"{'' if cost is None else f'{cost:.2f}'} |")
        ch = r["choice"][label]
        out.append("")
        out.append(f"choice: {ch['choice']} ({ch['worst_position_error_um']:.2f} um, {ch['kernel_us_per_period']:.2f} us "
                   f"per period)" if ch["choice"] else f"choice: none within {r['bound_um']:g} um")
    if r.get("closed_loop"):
        hist = "{}:{}".format(*r["history_integration"])
        refk = "{}:{}".format(ref["scheme"], ref["substeps"])
        out += ["", f"Closed loop, average RMSE / MAXE (um): at the reference, at {hist}, at the machine's chosen "
                f"integration, and at that one with the arm's Coulomb friction x (1 + {PERTURBATION:g}) and "
                f"x (1 - {PERTURBATION:g}).", "",
                f"| machine | scenario | controller | {refk} | {hist} | chosen | chosen, friction +- |",
                "|---|---|---|---|---|---|---|"]
        rows = {}
        for row in r["closed_loop"]:
            rows.setdefault((row["machine"], row["scenario"], row["controller"]), {})[row["case"]] = row

        def cell(x):
            return "" if x is None else f"{x['rmse_mm'] * 1e3:.2f} / {x['maxe_mm'] * 1e3:.1f}"

        for (machine, scenario, controller), cases in rows.items():
            chosen = r["choice"][machine]["choice"] or hist
            spread = [x for k, x in cases.items() if k.startswith(f"{chosen}, friction")]
            out.append(f"| {machine} | {scenario} | {controller} | {cell(cases.get(refk))} | {cell(cases.get(hist))} | "
                       f"{chosen}: {cell(cases.get(chosen, cases.get(hist)))} | "
                       + "; ".join(cell(x) for x in spread) + " |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures as JSON")
    ap.add_argument("--no-closed-loop", action="store_true", help="only the open-loop replays and the costs")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS), help="closed loop: these controllers")
    ap.add_argument("--costs-only", action="store_true",
                    help="measure the kernel costs again into the --json file, its accuracy figures kept")
    a = ap.parse_args(argv)
    controllers = [c.strip() for c in a.controllers.split(",") if c.strip()]
    if a.costs_only:
        if not a.json or not Path(a.json).is_file():
            ap.exit(2, "exhil.studies.plant_accuracy: --costs-only needs --json with an existing study's JSON\n")
        r = measure_costs_again(json.loads(Path(a.json).read_text()))
    else:
        r = run_study(not a.no_closed_loop, controllers)
    print()
    print(report(r))
    print(f"\n({r.get('costs_wall_s', r['wall_s']):.0f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1) + "\n")
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
