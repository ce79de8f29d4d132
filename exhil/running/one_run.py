"""`exhil run`: one run as the command line resolved it: the machine warmed up, the run, its result printed
(`print_result`) and written (`--json`); exit 1 for a run with no result."""

from __future__ import annotations

import sys

from exhil.running.run_result import print_result


def run_and_report(cfg, profile, telemetry, *, title: str | None = None, realtime=(None, None, False, False),
                   json_path=None, strict: bool = False) -> int:
    """`exhil run` once its arguments are resolved (cfg checked into `profile`, `telemetry` a context):
    said as it starts, run, its result printed and written. realtime: (priority, cpu, mlockall, gc_freeze)."""
    from exhil.running.run import run
    from exhil.running.run_result import write_json
    from exhil.running.run import choose_processes
    if profile.plant is not None and choose_processes(cfg, profile) == "single":
        print(f"exhil run: the plant's FMU {profile.plant.name} runs in this one process with the gateway and "
              f"the ECU: a crash in its library ends the whole run (it cannot protect them); with --bus "
              f"udp_multicast:239.74.163.2 the plant runs in a process of its own", file=sys.stderr, flush=True)
    print(f"exhil run: {title or 'scenario ' + str(cfg.scenario)}, controller {cfg.controller}, {cfg.mode}, "
          f"profile {profile.name}, "
          f"bus {profile.bus}" + ("" if cfg.bus else " (the profile's)"), flush=True)
    from exhil.running.warm_up import warm_up
    warm_up(cfg, profile, lambda line: print(line, flush=True))
    from exhil_lib.rt import apply_realtime
    rt = apply_realtime(*realtime)
    if rt.lines():
        print("\n".join(rt.lines()), file=sys.stderr, flush=True)
    from exhil.running.run import PeerFailed
    try:
        with telemetry as tel:
            result = run(cfg, telemetry=tel)
    except PeerFailed as exc:
        print(f"exhil run: {exc}", file=sys.stderr)
        return 1
    if title:
        result["title"] = title
    if json_path:                        # a run with no result says why in its JSON too
        write_json(result, json_path)
    if not result["completed"]:
        # the plant's model failed or its process ended: that first, then what the gateway did of it
        cause = (f"plant model failed: {result['plant_failure']}" if result.get("plant_failure")
                 else result.get("node_exited"))
        print(f"exhil run: no result: {cause}; the gateway: {result['why']} (valves neutral)" if cause
              else f"exhil run: no result: {result['why']}", file=sys.stderr)
        if result.get("until_fault"):    # what a campaign's row of a faulted sample holds
            a = result["until_fault"]["average"]
            print(f"exhil run: the cycle up to the fault at t = {result['fault']['t']:.3f} s: average RMSE "
                  f"{a['rmse_mm']:.3f} mm, MAXE {a['maxe_mm']:.3f} mm (not a whole cycle)", file=sys.stderr)
        timing = ("SENSOR_TIMEOUT", "OVERRUN_STREAK", "ECU_HEARTBEAT_LOST", "E2E_SEQUENCE")
        if cfg.mode == "realtime" and result["fault"]["code"] in timing and not cause:
            # the supervisor did its job; on a shared or loaded machine the simulated nodes stall too
            print("exhil run: in real time the timeouts are a real machine's (3 ms for a sensor). A loaded or "
                  "shared computer stalls the simulated nodes for several ms now and then: see `exhil benchmark` "
                  "for this machine's floor, run --mode lockstep, or relax the timeouts for a bench run, e.g. "
                  "--timing sensor_timeout=0.05 --timing valve_timeout=0.05 --timing heartbeat_timeout=0.2 "
                  "--timing overrun_streak=50", file=sys.stderr)
        if json_path:
            print(f"wrote {json_path}")
        return 1
    print_result(result)
    if json_path:
        print(f"wrote {json_path}")
    if strict and not result["valid"]:
        print("exhil run: --strict: the result is not valid: " + "; ".join(result["invalid_because"]), file=sys.stderr)
        return 1
    return 0
