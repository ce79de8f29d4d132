"""`exhil`: the one command of excavator-hil.

    exhil run        plant + ECU + gateway together, one scenario and controller; prints RMSE/MAXE
    exhil plant      the simulated excavator alone, on a shared bus
    exhil gateway    the controller node alone
    exhil ecu        the simulated machine ECU (`exhil ecu run`), or a request to it (`exhil ecu estop`)
    exhil busload    worst-case bus load of the DBC
    exhil benchmark  compute time, real-time jitter against the machine's floor, lockstep speed
    exhil faults     the fault matrix: each fault injected over the bus, detection and time to neutral
    exhil tune       tune a controller on S1: CMA-ES + local search, the same budget for every controller
    exhil compare    the paper's comparison (FO-ASTSMC, TSMC, AFSMC, PID; S1, S2) over the CAN path
    exhil campaign   robustness campaign: machines drawn from tolerances x scenarios x controllers, on Dask
    exhil replay     a recorded log fed back through the gateway, offline: the same commands bit for bit
    exhil preflight  the checks before AUTO: every sensor present, plausible, fresh; valves answering; ECU
    exhil jog        bring-up: one cylinder, a small bounded command, a dead man's handle
    exhil canopen    a CANopen machine: scan its nodes, bring them up, generate its DBC, emulate its devices
    exhil fmu        an FMU as the plant: info, check a profile's mapping, export the built-in plant
    exhil foxglove   a machine's telemetry live in Foxglove / Lichtblick (WebSocket), with a 3D scene
    exhil panel      a bench panel in the browser: live plots, state, operator buttons (localhost)
    exhil uml        run a command inside user-mode Linux with vcan0 (kernels without SocketCAN; a development
                     tool: devtools/, installed by the test command)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from exhil.cli.common import (_add_controller_args, _add_log_args, _add_node_args, _Parser, _run_config,
                              refuse_in_process_bus, run_command)
from exhil_lib.errors import BadValue, NotFound, number, positive
from exhil.cli.args import (bus_arg, controller_arg, dbc_arg, frame_log_arg, output_dir, output_file, profile_arg,
                             scenario_arg)
from exhil.cli.nodes import add_node_commands


def cmd_run(args) -> int:
    from exhil.running.one_run import run_and_report
    from exhil.running.run import check_config
    cfg = _run_config(args)
    title = None
    if args.sample:                          # a campaign's sample: its scenario, machine and controller
        from exhil.campaign.cli import sample_run_config
        cfg, title = sample_run_config(args.sample, cfg, horizon=args.horizon)
    elif args.horizon is not None:           # the scenario's first HORIZON s, cut as a campaign cuts it
        from exhil.running.engine import scenario_file, shipped_scenario
        from exhil.studies.tune import truncated_scenario
        from exhil_lib.scenario import load_scenario
        try:
            short = truncated_scenario(load_scenario(cfg.scenario), args.horizon, cfg.scenario)
        except ValueError as exc:
            raise BadValue(f"--horizon {args.horizon:g}: {exc}") from None
        title = f"{Path(str(cfg.scenario)).stem.upper()}, first {args.horizon:g} s"
        cfg = dataclasses.replace(cfg, scenario=scenario_file(shipped_scenario(short)))
    profile = check_config(cfg)
    from exhil.telemetry.cli import telemetry_from_args
    telemetry = telemetry_from_args(args)         # its Zenoh settings checked before anything starts
    return run_and_report(cfg, profile, telemetry, title=title, json_path=args.json, strict=args.strict,
                          realtime=(args.rt_priority, args.cpu, args.mlockall, args.gc_freeze))


def cmd_preflight(args) -> int:
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import load_profile
    from exhil.cli.canopen import preflight_lines
    from gateway.preflight import passed, preflight, verdict
    profile = load_profile(args.profile).with_bus(args.bus)
    refuse_in_process_bus(profile, "preflight")
    bus = open_bus(profile.bus, listen_only=True)
    try:
        # a CANopen profile: the per-node scan first (its devices send PDOs only once a master started them)
        checks = preflight_lines(bus, profile, args.duration) or preflight(bus, profile, duration=args.duration)
    finally:
        bus.shutdown()
    print("\n".join(str(c) for c in checks))
    ok = passed(checks)
    print("pre-flight: " + verdict(checks))
    return 0 if ok else 1


def cmd_jog(args) -> int:
    from exhil.running.jog import jog
    from exhil.running.run import check_config
    cfg = _run_config(args)
    profile = check_config(cfg, bus=False)
    refuse_in_process_bus(profile, "jog")
    return jog(args, cfg, profile)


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
    percent, loads = bus_load(db, args.bitrate)
    if not any(f.interval_ms for f in loads):
        raise BadValue(f"{path}: none of its {len(db.messages)} frames has a cycle time (GenMsgCycleTime): there is "
                       f"no load to compute (a DBC cut short loses its attributes, which come last)")
    print(report(db, args.bitrate, path))
    if percent > 100.0:
        print(f"this layout cannot run at {args.bitrate} bit/s: its frames need {percent:.1f} % of the bus "
              f"(a bus carries at most 100 %); use a higher bitrate or fewer, shorter or slower frames")
        return 1
    return 0


def cmd_benchmark(args) -> int:
    from exhil.benchmarks.loop import main as benchmark_main
    return benchmark_main(args)


def cmd_faults(args) -> int:
    from exhil.judging.faults import main as faults_main
    return faults_main(args)


def cmd_tune(args) -> int:
    from exhil.studies.tune import main as tune_main
    return tune_main(args)


def cmd_compare(args) -> int:
    from exhil.studies.compare import main as compare_main
    return compare_main(args)


def cmd_replay(args) -> int:
    from exhil.judging.replay import main as replay_main
    return replay_main(args)


LOG_LEVELS = ("debug", "info", "warning", "error")
MAX_BITRATE = 20_000_000        # bit/s: beyond any CAN FD data phase
MAX_WORKERS = 1024


def controller_list(text: str) -> list[str]:
    """--controllers A,B: registered laws, each once."""
    from gateway.controllers.base import controller_class
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("no controller named (A,B, e.g. fo-astsmc,pid)")
    for n in names:
        try:
            controller_class(n)
        except NotFound as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r} names a controller twice")
    return names


controller_list.hostile = [("no-such-law", "an unknown law"), ("pid,pid", "a law twice"), (",", "no law")]


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="exhil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default="warning", type=str.lower, choices=LOG_LEVELS,
                   help="debug, info, warning (default), error")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="plant + ECU + gateway for one scenario and controller")
    _add_node_args(r)
    _add_controller_args(r)
    r.add_argument("--processes", choices=["auto", "single", "multi"], default="auto",
                   help="single: one process (virtual bus); multi: plant and ECU as child processes "
                        "(auto: multi for any bus but virtual)")
    r.add_argument("--json", type=output_file, help="write the results as JSON to this file")
    r.add_argument("--sample", metavar="CAMPAIGN:K", help="run sample K of a campaign (exhil campaign): its "
                                                         "scenario, machine tolerances and controller")
    r.add_argument("--horizon", type=positive(float),
                   help="only the scenario's waypoints up to HORIZON s, as `exhil campaign --horizon` and "
                        "`exhil tune --horizon` cut it (with --sample: a campaign run with --horizon)")
    _add_log_args(r)
    r.add_argument("--strict", action="store_true",
                   help="exit status 1 when the result is not valid: a real-time loop that missed more than 1 %% "
                        "of its deadlines (the JSON's valid and invalid_because say it either way)")
    from exhil_lib.rt import add_realtime_args
    add_realtime_args(r)
    r.set_defaults(func=cmd_run)

    add_node_commands(sub)

    b = sub.add_parser("busload", help="worst-case bus load of the DBC")
    b.add_argument("--bitrate", type=positive(int, MAX_BITRATE), default=1_000_000)
    b.add_argument("--dbc", type=dbc_arg, help="a DBC file (default: the profile's)")
    b.add_argument("--profile", type=profile_arg)
    b.set_defaults(func=cmd_busload)

    be = sub.add_parser("benchmark", help="compute time, real-time jitter against the floor, lockstep speed")
    be.add_argument("--json", type=output_file, help="write the figures as JSON")
    be.add_argument("--bus", type=bus_arg, help="bus for the real-time part (default: socketcan:vcan0 if present, "
                                  "else udp_multicast)")
    be.add_argument("--duration", type=positive(float, 3600.0), default=22.0, help="real-time run length, s (default: one 22 s cycle)")
    be.add_argument("--repeat", type=positive(int, 100), default=3,
                    help="repetitions of the lockstep and real-time parts (default 3); the JSON's figures are "
                         "the median repetition's, `repetitions` has each")
    be.add_argument("--profile", type=profile_arg)
    be.add_argument("--scenario", type=scenario_arg, default="s1",
                    help="the cycle of the lockstep and real-time parts (default s1, the figures docs/ give)")
    be.set_defaults(func=cmd_benchmark)

    f = sub.add_parser("faults", help="the fault matrix: inject each fault over the bus, time the reaction")
    f.add_argument("--json", type=output_file, help="write the matrix as JSON (and Markdown next to it)")
    f.add_argument("--bus", type=bus_arg, help="one bus for every case (default: a udp_multicast group per case)")
    f.add_argument("--profile", type=profile_arg)
    f.add_argument("--only", action="append", help="run only the cases whose name contains this text")
    f.add_argument("--lifecycle", action="store_true",
                   help="the operator and restart sequences instead (exhil/judging/lifecycle.py, docs/operation.md)")
    f.set_defaults(func=cmd_faults)

    pf = sub.add_parser("preflight", help="the pre-flight check before AUTO: sensors, valves, ECU on the bus")
    pf.add_argument("--profile", type=profile_arg)
    pf.add_argument("--bus", type=bus_arg, help="INTERFACE:CHANNEL of a bus the machine's nodes are on (not the "
                                                "embedded bus, which lives inside one process)")
    pf.add_argument("--duration", type=positive(float, 600.0), default=1.0, help="how long to listen, s")
    pf.set_defaults(func=cmd_preflight)

    from exhil.cli.canopen import add_parser as add_canopen_parser
    add_canopen_parser(sub)

    jg = sub.add_parser("jog", help="bring-up: move one cylinder with a small bounded command, dead man's handle")
    _add_node_args(jg, scenario=False)
    jg.set_defaults(scenario="s1", mode="realtime")
    _add_controller_args(jg)
    jg.add_argument("--joint", required=True, choices=["boom", "arm", "bucket"])
    jg.add_argument("--command", type=number(float, -1.0, 1.0), required=True,
                    help="spool command, normalised -1..1 (clamped to --limit); the valve stage adds its "
                         "dead-band compensation to what leaves on the bus")
    jg.add_argument("--duration", type=positive(float, 5.0), default=1.0, help="at most this long, s (at most 5)")
    jg.add_argument("--limit", type=positive(float, 1.0), default=0.2, help="largest |command| a jog may use")
    jg.add_argument("--deadman", type=positive(float, 10.0), default=0.3, help="on a terminal: stop when Enter was not pressed for this long, s")
    jg.add_argument("--wait", type=positive(float, 3600.0), default=30.0,
                    help="how long to wait for the ECU's enable (AUTO) first, s (default 30)")
    jg.set_defaults(func=cmd_jog)

    tn = sub.add_parser("tune", help="tune a controller's gains on S1 (the same budget for every controller)")
    tn.add_argument("--controller", type=controller_arg, required=True)
    tn.add_argument("--budget", type=positive(int, 1_000_000), default=200, help="closed-loop evaluations (default 200)")
    tn.add_argument("--workers", type=positive(int, MAX_WORKERS), default=2, help="parallel runs on an embedded Dask cluster "
                                                                    "(default 2; also sets the CMA-ES population's rounding)")
    tn.add_argument("--scheduler", metavar="tcp://HOST:8786", help="send the runs to this Dask scheduler")
    tn.add_argument("--seed", type=number(int, 0, 2**32 - 1), default=1)
    tn.add_argument("--scenario", type=scenario_arg, default="s1")
    tn.add_argument("--horizon", type=positive(float, 3600.0), help="tune on the first HORIZON s only (quick looks)")
    tn.add_argument("--profile", type=profile_arg, help="tune on this profile's machine (default bench: the paper's); "
                                      "a profile's gains/<folder>/ is what run and compare read on it")
    tn.add_argument("--feedforward", choices=["velocity", "none"], default="velocity",
                    help="tune with the shared feedforward (default) or without (gains/no-feedforward/ "
                         "is what run and compare read with --feedforward none)")
    tn.add_argument("--output", type=output_file, help="gain file to write (default ./<controller>-tuned.toml; "
                                     "gains/<controller>.toml is what run and compare read)")
    tn.set_defaults(func=cmd_tune)

    cp = sub.add_parser("compare", help="the paper's comparison over the CAN path: every controller on S1 and S2")
    cp.add_argument("--json", type=output_file, help="write the results as JSON (and Markdown next to it)")
    cp.add_argument("--plots", metavar="DIR", type=output_dir, help="write the paper's figures 6-11 as PNG")
    cp.add_argument("--alpha-sweep", action="store_true", help="also Table 3: FO-ASTSMC at alpha 0.1-0.95")
    cp.add_argument("--horizon", type=positive(float, 3600.0),
                    help="only the first HORIZON s of the cycle (quick checks: no verdict, figures not the paper's)")
    cp.add_argument("--over-bus", action="store_true",
                    help="each run in lockstep on the embedded bus, real frames through the DBC (default: the "
                         "bus-free simulation of the same path, equal to it to the last digit and faster)")
    cp.add_argument("--workers", type=positive(int, MAX_WORKERS), help="parallel runs (default: 2)")
    cp.add_argument("--controllers", metavar="A,B", type=controller_list,
                    help="the laws to compare, by name (default: every registered law)")
    cp.add_argument("--profile", type=profile_arg)
    cp.add_argument("--feedforward", choices=["velocity", "none"], default="velocity",
                    help="with the shared feedforward (default), or without it: every law on its gains "
                         "tuned without it (gains/no-feedforward/)")
    cp.set_defaults(func=cmd_compare)

    rp = sub.add_parser("replay", help="feed a recorded gateway log back through the gateway, offline")
    rp.add_argument("log", type=frame_log_arg, help="a log written with --log (.log, .asc or .blf; its FILE.json next to it)")
    rp.add_argument("--json", type=output_file, help="write the comparison as JSON")
    rp.set_defaults(func=cmd_replay)

    from exhil.telemetry.cli import add_commands
    add_commands(sub)
    from exhil.live.cli import add_commands as add_live_commands
    add_live_commands(sub)
    from exhil.campaign.cli import add_parser as add_campaign_parser
    add_campaign_parser(sub)
    from exhil.fmu.cli import add_parser as add_fmu_parser
    add_fmu_parser(sub)

    for name, what in DEV_COMMANDS.items():
        sub.add_parser(name, help=f"{what} (a development tool: excavator-hil-dev)", add_help=False)
    return p


# development tools: not part of the runtime packages; a package of their own (devtools/, installed by
# the test command) provides them through the `exhil.dev_commands` entry points
DEV_COMMANDS = {"uml": "run a command in user-mode Linux with vcan0 (see docs/vcan-on-any-kernel.md)"}


def dev_command(name: str, argv: list[str]) -> int:
    """`exhil NAME ARGS`: the development tool's own main(ARGS), from the package that provides it."""
    from importlib.metadata import entry_points
    found = list(entry_points(group="exhil.dev_commands", name=name))
    if not found:
        print(f"exhil {name}: a development tool, not installed here: pip install -e devtools (in a clone of "
              f"excavator-hil; the test command, hil_tests/run, installs it)", file=sys.stderr)
        return 2
    return found[0].load()(argv)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in DEV_COMMANDS:
        return dev_command(argv[0], argv[1:])
    return run_command(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
