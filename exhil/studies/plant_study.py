"""What each non-ideality does to the controllers: one at a time on the paper's machine, the rest off.

    python -m exhil.studies.plant_study [--controllers fo-astsmc,pid] [--scenario s1] [--json out.json]

Each row runs the bus-free simulation (exhil.running.sim.simulate, which equals the lockstep run over the bus)
with today's gains (gains/, tuned on the paper's machine) on the paper's machine, the plant changed by one non-ideality through the
scenario's [plant] overrides (the gateway keeps the paper's machine, as it would keep its datasheet),
at the realistic machine's values (plant_server/nonidealities.py). The valve dead band comes with the
valve stage's compensation a commissioning engineer would set (the realistic profile's). Also: the
paper's machine as it is, and the realistic machine (profile `realistic`) with everything on, on today's
gains and on the gains tuned on it (gains/realistic/).
Prints a Markdown table (docs/plant.md has the last one).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

from exhil_lib.machine import load_machine
from exhil.running.run import RunConfig, resolve_profile
from exhil.running.toml_writer import toml_value
from gateway.controllers.base import default_gain_set
from plant_server.nonidealities import one_at_a_time


def scenario_with(base: str, overrides: dict, folder: Path, key: str) -> Path:
    """A scenario file: `base` with a [plant] table of dotted-path overrides."""
    path = folder / f"{base}-{key}.toml"
    lines = [f'base = "{base}"', f'name = "{base}+{key}"', "", "[plant]"]
    lines += [f'"{k}" = {toml_value(v)}' for k, v in overrides.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_study(controllers=("fo-astsmc", "pid"), scenario: str = "s1", progress=print) -> list[dict]:
    from exhil.running.sim import simulate
    rows = []
    realistic = load_machine("realistic")
    with tempfile.TemporaryDirectory() as tmp:
        # (key, label, the paper's machine with these overrides (None: the realistic machine), deadband,
        # gains: "paper" the set tuned on the paper's machine, "profile" the set the profile picks)
        cases = [("paper", "the paper's machine (everything off)", {}, None, "paper")]
        cases += [(key, ni.label, ni.overrides, ni.deadband, "paper") for key, ni in one_at_a_time(realistic)]
        cases += [("realistic", "the realistic machine: everything on (profile realistic)", None, None, "paper")]
        cases += [("realistic-tuned", "the realistic machine, gains tuned on it (gains/realistic/)", None, None,
                   "profile")]
        for key, label, overrides, deadband, gain_choice in cases:
            row = {"key": key, "label": label, "results": {}}
            for controller in controllers:
                t0 = time.perf_counter()
                if overrides is None:      # the realistic machine
                    gains = default_gain_set(controller) if gain_choice == "paper" else None
                    cfg = RunConfig(scenario=scenario, controller=controller, profile="realistic", gains=gains)
                    profile = resolve_profile(cfg)
                else:
                    path = scenario_with(scenario, overrides, Path(tmp), key) if overrides else scenario
                    cfg = RunConfig(scenario=str(path), controller=controller)
                    profile = resolve_profile(cfg)
                    if deadband is not None:
                        valves = {j: dataclasses.replace(v, deadband=deadband) for j, v in profile.valves.items()}
                        profile = dataclasses.replace(profile, valves=valves)
                r = simulate(cfg, profile=profile)
                if r.fault is not None:
                    raise RuntimeError(f"{key} {controller}: the gateway latched {r.fault['fault']} at "
                                       f"t = {r.fault['t']:.3f} s: {r.fault['reason']}")
                m = r.metrics
                row["results"][controller] = {
                    "rmse_mm": m["average"]["rmse_mm"], "maxe_mm": m["average"]["maxe_mm"],
                    "joints": {j: {"rmse_mm": v["rmse_mm"], "maxe_mm": v["maxe_mm"]} for j, v in m["joints"].items()},
                    "worst_maxe_mm": max(v["maxe_mm"] for v in m["joints"].values()),
                    "sensor_frames": r.sensor_frames, "wall_s": time.perf_counter() - t0}
                progress(f"{key:14s} {controller:10s} RMSE {m['average']['rmse_mm']:8.3f} mm  MAXE "
                         f"{m['average']['maxe_mm']:8.3f} mm  ({time.perf_counter() - t0:.0f} s)")
            rows.append(row)
    return rows


def markdown(rows: list[dict], controllers) -> str:
    head = "| non-ideality (alone on the paper's machine) | " + " | ".join(
        f"{c} RMSE / MAXE (mm)" for c in controllers) + " |"
    out = [head, "|---|" + "---|" * len(controllers)]
    for row in rows:
        cells = []
        for c in controllers:
            r = row["results"][c]
            cells.append(f"{r['rmse_mm']:.3f} / {r['maxe_mm']:.3f}")
        out.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="fo-astsmc,pid")
    ap.add_argument("--scenario", default="s1")
    ap.add_argument("--json", help="write the rows as JSON")
    a = ap.parse_args(argv)
    controllers = [c.strip() for c in a.controllers.split(",") if c.strip()]
    rows = run_study(controllers, a.scenario)
    print()
    print(markdown(rows, controllers))
    if a.json:
        Path(a.json).write_text(json.dumps({"scenario": a.scenario, "controllers": controllers, "rows": rows},
                                           indent=1) + "\n")


if __name__ == "__main__":
    main()
