"""What the plant node's lockstep tick costs, and its parts: S1 in lockstep on the embedded bus.

    python -m exhil.benchmarks.plant_tick [--profile bench] [--scenario s1] [--repeat 2] [--parts] [--json F]

One warm-up run, then `--repeat` runs of `run_embedded_lockstep` (the three nodes in one process, as
`exhil run`), each timing `PlantNode.step` (and the ECU's and the gateway's step) with a wrapper around
each call: µs a tick, the wall time a tick. With `--parts`, the parts of the plant's step are wrapped too
(the model's step, the sensors' frames, the read, the valves' commands, the status frames after the step):
each wrapper adds about 0.3 µs to the step that holds it, so compare runs made the same way. The model's
part is `ExcavatorPlant.advance` where the node takes it (the built-in model), else the model's `step`.
docs/performance.md ("Issue 24, the plant node's tick") has the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep

_clock = time.perf_counter_ns


def _wrap(obj, name: str, key: str, acc: dict) -> None:
    f = getattr(obj, name)
    a = acc.setdefault(key, [0, 0])

    def timed(*args):
        t0 = _clock()
        r = f(*args)
        a[0] += _clock() - t0
        a[1] += 1
        return r
    setattr(obj, name, timed)


def measure(cfg: RunConfig, profile, parts: bool) -> dict:
    """One run: {"wall_us_per_tick", "ticks", "<part>_us": µs a tick}."""
    acc: dict = {}

    def on_start(plant, ecu, gateway):
        _wrap(plant, "step", "plant_step", acc)
        _wrap(ecu, "step", "ecu_step", acc)
        _wrap(gateway, "step", "gateway_step", acc)
        if parts:
            if getattr(plant, "_advance", None) is not None:
                _wrap(plant, "_advance", "model", acc)
            else:
                _wrap(plant.plant, "step", "model", acc)
            _wrap(plant.adapter, "send_sensors", "send_sensors", acc)
            _wrap(plant.inbox, "drain", "drain", acc)
            _wrap(plant.adapter, "apply_commands", "apply_commands", acc)
            _wrap(plant.adapter, "after_step", "after_step", acc)

    t0 = time.perf_counter()
    run_embedded_lockstep(cfg, profile, on_start=on_start)
    wall = time.perf_counter() - t0
    ticks = acc["plant_step"][1]
    out = {"ticks": ticks, "wall_us_per_tick": wall / ticks * 1e6}
    out.update({f"{k}_us": ns / ticks / 1000.0 for k, (ns, _) in acc.items()})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exhil.benchmarks.plant_tick", description=__doc__.split("\n")[0])
    ap.add_argument("--profile", default="bench")
    ap.add_argument("--scenario", default="s1")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--parts", action="store_true", help="time the parts of the plant's step too")
    ap.add_argument("--json", help="write the repetitions and medians to this file")
    args = ap.parse_args(argv)
    cfg = RunConfig(profile=args.profile, scenario=args.scenario)
    profile = resolve_profile(cfg)
    measure(cfg, profile, args.parts)                   # warm-up: imports, caches, compiled code loaded
    reps = [measure(cfg, profile, args.parts) for _ in range(max(1, args.repeat))]
    medians = {k: statistics.median(r[k] for r in reps) for k in reps[0]}
    for k, v in medians.items():
        if k != "ticks":
            print(f"{k:22s} {v:8.2f}" + ("" if k.endswith("tick") else " µs a tick")
                  + "   (" + ", ".join(f"{r[k]:.2f}" for r in reps) + ")")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"profile": args.profile, "scenario": args.scenario, "repetitions": reps, "median": medians}, f,
                      indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
