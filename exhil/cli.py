"""`exhil`: the one command of excavator-hil.

    exhil run        plant + ECU + gateway together, one scenario and controller; prints RMSE/MAXE
    exhil plant      the simulated excavator alone, on a shared bus
    exhil gateway    the controller node alone
    exhil ecu        the simulated machine ECU (`exhil ecu run`), or a request to it (`exhil ecu estop`)
    exhil busload    worst-case bus load of the DBC
    exhil bench      compute time, real-time jitter against the machine's floor, lockstep speed
    exhil faults     the fault matrix: each fault injected over the bus, detection and time to neutral
    exhil tune       tune a controller on S1: CMA-ES + local search, the same budget for every controller
    exhil compare    the paper's comparison (FO-ASTSMC, TSMC, AFSMC, PID; S1, S2) over the CAN path
    exhil campaign   robustness campaign: machines drawn from tolerances x scenarios x controllers, on Dask
    exhil replay     a recorded log fed back through the gateway, offline: the same commands bit for bit
    exhil preflight  the checks before AUTO: every sensor present, plausible, fresh; valves answering; ECU
    exhil jog        bring-up: one cylinder, a small bounded command, a dead man's handle
    exhil canopen    a CANopen machine: scan its nodes, bring them up, generate its DBC, emulate its devices
    exhil uml        run a command inside user-mode Linux with vcan0 (kernels without SocketCAN)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from exhil.cli_common import _add_controller_args, _add_log_args, _add_node_args, _Parser, _run_config, run_command
from exhil_lib.errors import BadValue, NotFound, positive
from exhil.node_commands import add_node_commands, live_view, print_result


def cmd_run(args) -> int:
    from exhil.run import check_config, run, write_json
    cfg = _run_config(args)
    title = None
    if args.sample:                          # a campaign's sample: its scenario, machine and controller
        from exhil.campaign.cli import sample_run_config
        cfg, title = sample_run_config(args.sample, cfg, horizon=args.horizon)
    elif args.horizon is not None:           # the scenario's first HORIZON s, cut as a campaign cuts it
        from exhil.engine import scenario_file, shipped_scenario
        from exhil.tune import truncated_scenario
        from exhil_lib.scenario import load_scenario
        try:
            short = truncated_scenario(load_scenario(cfg.scenario), args.horizon, cfg.scenario)
        except ValueError as exc:
            raise BadValue(f"--horizon {args.horizon:g}: {exc}") from None
        title = f"{Path(str(cfg.scenario)).stem.upper()}, first {args.horizon:g} s"
        cfg = dataclasses.replace(cfg, scenario=scenario_file(shipped_scenario(short)))
    check_config(cfg)
    print(f"exhil run: {title or 'scenario ' + str(cfg.scenario)}, controller {cfg.controller}, {cfg.mode}, "
          f"bus {cfg.bus or 'profile default'}", flush=True)
    from exhil_lib.rt import apply_realtime
    rt = apply_realtime(args.rt_priority, args.cpu, args.mlockall, args.gc_freeze)
    if rt.lines():
        print("\n".join(rt.lines()), file=sys.stderr, flush=True)
    from exhil.run import PeerFailed
    from exhil.telemetry.cli import telemetry_from_args
    try:
        with telemetry_from_args(args) as tel:
            result = run(cfg, telemetry=tel)
    except PeerFailed as exc:
        print(f"exhil run: {exc}", file=sys.stderr)
        return 1
    if title:
        result["title"] = title
    if args.json:                        # a run with no result says why in its JSON too
        write_json(result, args.json)
    if not result["completed"]:
        print(f"exhil run: no result: {result['why']}", file=sys.stderr)
        if result.get("until_fault"):    # what a campaign's row of a faulted sample holds
            a = result["until_fault"]["average"]
            print(f"exhil run: the cycle up to the fault at t = {result['fault']['t']:.3f} s: average RMSE "
                  f"{a['rmse_mm']:.3f} mm, MAXE {a['maxe_mm']:.3f} mm (not a whole cycle)", file=sys.stderr)
        timing = ("SENSOR_TIMEOUT", "OVERRUN_STREAK", "ECU_HEARTBEAT_LOST", "E2E_SEQUENCE")
        if cfg.mode == "realtime" and result["fault"]["code"] in timing:
            # the supervisor did its job; on a shared or loaded machine the simulated nodes stall too
            print("exhil run: in real time the timeouts are a real machine's (3 ms for a sensor). A loaded or "
                  "shared computer stalls the simulated nodes for several ms now and then: see `exhil bench` "
                  "for this machine's floor, run --mode lockstep, or relax the timeouts for a bench run, e.g. "
                  "--timing sensor_timeout=0.05 --timing valve_timeout=0.05 --timing heartbeat_timeout=0.2 "
                  "--timing overrun_streak=50", file=sys.stderr)
        if args.json:
            print(f"wrote {args.json}")
        return 1
    print_result(result)
    if args.json:
        print(f"wrote {args.json}")
    return 0


def cmd_preflight(args) -> int:
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import load_profile
    from exhil.canopen_cli import preflight_lines
    from gateway.preflight import passed, preflight
    profile = load_profile(args.profile).with_bus(args.bus)
    bus = open_bus(profile.bus, listen_only=True)
    try:
        # a CANopen profile: the per-node scan first (its devices send PDOs only once a master started them)
        checks = preflight_lines(bus, profile, args.duration) or preflight(bus, profile, duration=args.duration)
    finally:
        bus.shutdown()
    print("\n".join(str(c) for c in checks))
    ok = passed(checks)
    print("pre-flight: " + ("all checks passed" if ok else "FAILED"))
    return 0 if ok else 1


def cmd_jog(args) -> int:
    from exhil_lib.clock import RealTimeClock
    from exhil.run import GATEWAY_READS, build_gateway, open_node_bus, resolve_profile
    from gateway.jog import JogRequest
    cfg = _run_config(args)
    profile = resolve_profile(cfg)
    bus = open_node_bus(profile, GATEWAY_READS)
    try:
        gw = build_gateway(bus, profile, cfg)
        alive = None
        if args.deadman and sys.stdin.isatty():
            alive = _deadman_keyboard(args.deadman)
            print(f"hold Enter (repeatedly) to keep jogging; let go for {args.deadman} s and it stops", flush=True)
        gw.jog = JogRequest(args.joint, args.command, args.duration, limit=args.limit, alive=alive)
        clock = RealTimeClock(profile.timing.period)
        gw.run(clock, until_cycle_done=False, max_time=args.duration + args.wait, every=live_view, every_s=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    j = gw.jog
    if j.started is None:
        print("jog did not run: no ECU enable (AUTO), or a fault: " + gw.supervisor.fault.name)
        return 1
    print(f"jog {args.joint} at {j.value:+.3f} stopped: {j.why}")
    return 0


def _deadman_keyboard(timeout: float):
    """A dead man's handle on the terminal: alive while Enter was pressed within `timeout` s."""
    import select
    import threading
    last = [time.monotonic()]

    def reader():
        while True:
            r, _, _ = select.select([sys.stdin], [], [], 0.1)
            if r:
                sys.stdin.readline()
                last[0] = time.monotonic()
    threading.Thread(target=reader, daemon=True).start()
    return lambda: time.monotonic() - last[0] <= timeout


def cmd_busload(args) -> int:
    import cantools
    from dbc.busload import report
    from exhil_lib.profile import load_profile
    from dbc.busload import bus_load
    if args.bitrate <= 0:
        raise BadValue(f"--bitrate {args.bitrate}: must be a positive number of bit/s")
    path = args.dbc or str(load_profile(args.profile).dbc_path)
    if not Path(path).is_file():
        raise NotFound(f"no DBC file {path!r}")
    db = cantools.database.load_file(path)
    print(report(db, args.bitrate, path))
    percent, _ = bus_load(db, args.bitrate)
    if percent > 100.0:
        print(f"this layout cannot run at {args.bitrate} bit/s: its frames need {percent:.1f} % of the bus "
              f"(a bus carries at most 100 %); use a higher bitrate or fewer, shorter or slower frames")
        return 1
    return 0


def cmd_bench(args) -> int:
    from exhil.bench import main as bench_main
    return bench_main(args)


def cmd_faults(args) -> int:
    from exhil.faults import main as faults_main
    return faults_main(args)


def cmd_tune(args) -> int:
    from exhil.tune import search_space, tune
    search_space(args.controller)           # an unknown controller is said before the header
    if args.profile:
        from exhil_lib.profile import load_profile
        load_profile(args.profile)          # an unknown profile too
    output = args.output or f"{args.controller}-tuned.toml"
    print(f"tune {args.controller} on {args.scenario.upper()}"
          + (f" on profile {args.profile}'s machine" if args.profile else "") + f", feedforward {args.feedforward}: {args.budget} "
          f"closed-loop runs (bus-free, "
          f"bit-identical to lockstep over the bus), {args.workers} workers, seed {args.seed}", flush=True)

    def progress(info):
        if info.get("stage") == "start":
            return
        best = info.get("best")
        eta = info.get("eta_s")
        print(f"[{info['i']}/{info['n']}] {info['stage']}: J {info['objective']:.4f}, best {best:.4f}"
              + (f", {info['elapsed_s']:.0f} s elapsed, about {eta:.0f} s left" if eta is not None else ""),
              flush=True)

    r = tune(args.controller, args.budget, workers=args.workers, seed=args.seed, scenario=args.scenario,
             progress=progress, output=output, horizon=args.horizon, feedforward=args.feedforward,
             scheduler=args.scheduler, profile=args.profile)
    a = r.metrics["metrics"]["average"]
    print(f"best J {r.objective:.4f}: {args.scenario.upper()} average RMSE {a['rmse_mm']:.3f} mm, "
          f"MAXE {a['maxe_mm']:.3f} mm; wrote {r.path}")
    return 0


def cmd_compare(args) -> int:
    from exhil.compare import main as compare_main
    return compare_main(args)


def cmd_replay(args) -> int:
    from exhil.replay import main as replay_main
    return replay_main(args)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="exhil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default="warning", help="debug, info, warning (default), error")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="plant + ECU + gateway for one scenario and controller")
    _add_node_args(r)
    _add_controller_args(r)
    r.add_argument("--processes", choices=["auto", "single", "multi"], default="auto",
                   help="single: one process (virtual bus); multi: plant and ECU as child processes "
                        "(auto: multi for any bus but virtual)")
    r.add_argument("--json", help="write the results as JSON to this file")
    r.add_argument("--sample", metavar="CAMPAIGN:K", help="run sample K of a campaign (exhil campaign): its "
                                                         "scenario, machine tolerances and controller")
    r.add_argument("--horizon", type=positive(float),
                   help="only the scenario's waypoints up to HORIZON s, as `exhil campaign --horizon` and "
                        "`exhil tune --horizon` cut it (with --sample: a campaign run with --horizon)")
    _add_log_args(r)
    from exhil_lib.rt import add_realtime_args
    add_realtime_args(r)
    r.set_defaults(func=cmd_run)

    add_node_commands(sub)

    b = sub.add_parser("busload", help="worst-case bus load of the DBC")
    b.add_argument("--bitrate", type=positive(int), default=1_000_000)
    b.add_argument("--dbc", help="a DBC file (default: the profile's)")
    b.add_argument("--profile")
    b.set_defaults(func=cmd_busload)

    be = sub.add_parser("bench", help="compute time, real-time jitter against the floor, lockstep speed")
    be.add_argument("--json", help="write the figures as JSON")
    be.add_argument("--bus", help="bus for the real-time part (default: socketcan:vcan0 if present, "
                                  "else udp_multicast)")
    be.add_argument("--duration", type=positive(float), default=22.0, help="real-time run length, s (default: one 22 s cycle)")
    be.add_argument("--repeat", type=positive(int), default=3,
                    help="repetitions of the lockstep and real-time parts (default 3); the JSON's figures are "
                         "the median repetition's, `repetitions` has each")
    be.add_argument("--profile")
    be.set_defaults(func=cmd_bench)

    f = sub.add_parser("faults", help="the fault matrix: inject each fault over the bus, time the reaction")
    f.add_argument("--json", help="write the matrix as JSON (and Markdown next to it)")
    f.add_argument("--bus", help="one bus for every case (default: a udp_multicast group per case)")
    f.add_argument("--profile")
    f.add_argument("--only", action="append", help="run only the cases whose name contains this text")
    f.add_argument("--lifecycle", action="store_true",
                   help="the operator and restart sequences instead (exhil/lifecycle.py, docs/operation.md)")
    f.set_defaults(func=cmd_faults)

    pf = sub.add_parser("preflight", help="the pre-flight check before AUTO: sensors, valves, ECU on the bus")
    pf.add_argument("--profile")
    pf.add_argument("--bus")
    pf.add_argument("--duration", type=positive(float), default=1.0, help="how long to listen, s")
    pf.set_defaults(func=cmd_preflight)

    from exhil.canopen_cli import add_parser as add_canopen_parser
    add_canopen_parser(sub)

    jg = sub.add_parser("jog", help="bring-up: move one cylinder with a small bounded command, dead man's handle")
    _add_node_args(jg, scenario=False)
    jg.set_defaults(scenario="s1", mode="realtime")
    _add_controller_args(jg)
    jg.add_argument("--joint", required=True, choices=["boom", "arm", "bucket"])
    jg.add_argument("--command", type=float, required=True, help="spool command, normalised (clamped to --limit)")
    jg.add_argument("--duration", type=positive(float), default=1.0, help="at most this long, s (never more than 5)")
    jg.add_argument("--limit", type=positive(float), default=0.2, help="largest |command| a jog may use")
    jg.add_argument("--deadman", type=positive(float), default=0.3, help="on a terminal: stop when Enter was not pressed for this long, s")
    jg.add_argument("--wait", type=positive(float), default=5.0, help="how long to wait for the ECU's enable first, s")
    jg.set_defaults(func=cmd_jog)

    tn = sub.add_parser("tune", help="tune a controller's gains on S1 (the same budget for every controller)")
    tn.add_argument("--controller", required=True)
    tn.add_argument("--budget", type=positive(int), default=200, help="closed-loop evaluations (default 200)")
    tn.add_argument("--workers", type=positive(int), default=2, help="parallel runs on an embedded Dask cluster "
                                                                    "(default 2; also sets the CMA-ES population's rounding)")
    tn.add_argument("--scheduler", metavar="tcp://HOST:8786", help="send the runs to this Dask scheduler")
    tn.add_argument("--seed", type=int, default=1)
    tn.add_argument("--scenario", default="s1")
    tn.add_argument("--horizon", type=positive(float), help="tune on the first HORIZON s only (quick looks)")
    tn.add_argument("--profile", help="tune on this profile's machine (default bench: the paper's); "
                                      "a profile's gains/<folder>/ is what run and compare read on it")
    tn.add_argument("--feedforward", choices=["velocity", "none"], default="velocity",
                    help="tune with the shared feedforward (default) or without (gains/no-feedforward/ "
                         "is what run and compare read with --feedforward none)")
    tn.add_argument("--output", help="gain file to write (default ./<controller>-tuned.toml; "
                                     "gains/<controller>.toml is what run and compare read)")
    tn.set_defaults(func=cmd_tune)

    cp = sub.add_parser("compare", help="the paper's comparison over the CAN path: every controller on S1 and S2")
    cp.add_argument("--json", help="write the results as JSON (and Markdown next to it)")
    cp.add_argument("--plots", metavar="DIR", help="write the paper's figures 6-11 as PNG")
    cp.add_argument("--alpha-sweep", action="store_true", help="also Table 3: FO-ASTSMC at alpha 0.1-0.95")
    cp.add_argument("--horizon", type=positive(float), help="only the first HORIZON s of the cycle (quick checks)")
    cp.add_argument("--workers", type=positive(int), help="parallel runs (default: 2)")
    cp.add_argument("--profile")
    cp.add_argument("--feedforward", choices=["velocity", "none"], default="velocity",
                    help="with the shared feedforward (default), or without it: every law on its gains "
                         "tuned without it (gains/no-feedforward/)")
    cp.set_defaults(func=cmd_compare)

    rp = sub.add_parser("replay", help="feed a recorded gateway log back through the gateway, offline")
    rp.add_argument("log", help="a log written with --log (.log, .asc or .blf; its FILE.json next to it)")
    rp.add_argument("--json", help="write the comparison as JSON")
    rp.set_defaults(func=cmd_replay)

    from exhil.telemetry.cli import add_commands
    add_commands(sub)
    from exhil.campaign.cli import add_parser as add_campaign_parser
    add_campaign_parser(sub)

    u = sub.add_parser("uml", help="run a command in user-mode Linux with vcan0 (see docs/vcan-on-any-kernel.md)",
                       add_help=False)
    u.set_defaults(func=None)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["uml"]:
        from exhil import uml
        return uml.main(argv[1:])
    return run_command(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
