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
import time
from pathlib import Path

from exhil.cli_common import (_add_controller_args, _add_log_args, _add_node_args, _Parser, _run_config,
                              refuse_in_process_bus, run_command)
from exhil_lib.errors import BadValue, NotFound, number, positive
from exhil.cli_args import (bus_arg, controller_arg, dbc_arg, frame_log_arg, output_dir, output_file, profile_arg,
                             scenario_arg)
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
    profile = check_config(cfg)
    from exhil.telemetry.cli import telemetry_from_args
    telemetry = telemetry_from_args(args)         # its Zenoh settings checked before anything starts
    from exhil.run import choose_processes
    if profile.plant is not None and choose_processes(cfg, profile) == "single":
        print(f"exhil run: the plant's FMU {profile.plant.name} runs in this one process with the gateway and "
              f"the ECU: a crash in its library ends the whole run (it cannot protect them); with --bus "
              f"udp_multicast:239.74.163.2 the plant runs in a process of its own", file=sys.stderr, flush=True)
    print(f"exhil run: {title or 'scenario ' + str(cfg.scenario)}, controller {cfg.controller}, {cfg.mode}, "
          f"profile {profile.name}, "
          f"bus {profile.bus}" + ("" if cfg.bus else " (the profile's)"), flush=True)
    from exhil.run import warm_up
    warm_up(cfg, profile, lambda line: print(line, flush=True))
    from exhil_lib.rt import apply_realtime
    rt = apply_realtime(args.rt_priority, args.cpu, args.mlockall, args.gc_freeze)
    if rt.lines():
        print("\n".join(rt.lines()), file=sys.stderr, flush=True)
    from exhil.run import PeerFailed
    try:
        with telemetry as tel:
            result = run(cfg, telemetry=tel)
    except PeerFailed as exc:
        print(f"exhil run: {exc}", file=sys.stderr)
        return 1
    if title:
        result["title"] = title
    if args.json:                        # a run with no result says why in its JSON too
        write_json(result, args.json)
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
    if args.strict and not result["valid"]:
        print("exhil run: --strict: the result is not valid: " + "; ".join(result["invalid_because"]), file=sys.stderr)
        return 1
    return 0


def cmd_preflight(args) -> int:
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import load_profile
    from exhil.canopen_cli import preflight_lines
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
    from exhil_lib.clock import RealTimeClock
    from exhil.run import GATEWAY_READS, build_gateway, check_config, open_node_bus
    from gateway.jog import JogRequest
    cfg = _run_config(args)
    profile = check_config(cfg, bus=False)
    refuse_in_process_bus(profile, "jog")
    where = f"--bus {profile.bus}" + (f" --profile {args.profile}" if args.profile else "")
    bus = open_node_bus(profile, GATEWAY_READS)
    state = {"enabled": False, "said": -10.0}

    def view(gw, t):
        # while the ECU has not enabled the gateway: what it says, every 5 s; a live line while it jogs
        if gw.drive.jog.started is None and not state["enabled"]:
            if t - state["said"] >= 5.0:
                from dbc.codec import choice_table
                modes = {v: k for k, v in choice_table(gw.contract, "ecu.mode").items()}
                heard = gw.measurements.ecu_mode is not None and gw.measurements.ecu_mode in modes
                print(f"  waiting for AUTO: " + (f"the ECU is in {modes[gw.measurements.ecu_mode]}" if heard else
                                                 "no ECU heard on the bus yet")
                      + f", {max(0.0, args.wait - t):.0f} s left", flush=True)
                state["said"] = t
            return
        live_view(gw, t)

    def stop():
        if gw.drive.jog.started is not None and not state["enabled"]:
            state["enabled"] = True
            print(f"ECU enabled: jogging {args.joint} at {gw.drive.jog.value:+.3f}", flush=True)
        return gw.supervisor.fault_code != 0           # a latched fault ends the jog at once

    try:
        gw = build_gateway(bus, profile, cfg)
        alive = None
        if args.deadman and sys.stdin.isatty():
            alive = _deadman_keyboard(args.deadman)
            print(f"hold Enter (repeatedly) to keep jogging; let go for {args.deadman} s and it stops", flush=True)
        gw.drive.jog = JogRequest(args.joint, args.command, args.duration, limit=args.limit, alive=alive)
        print(f"jog {args.joint} {gw.drive.jog.value:+.3f} for at most {gw.drive.jog.duration:g} s: waiting up to {args.wait:g} s "
              f"for the ECU's enable (AUTO). The ECU accepts AUTO only while it hears this gateway: switch it "
              f"now, from a second terminal (`exhil ecu auto {where}` on a bench, the machine's AUTO switch on "
              f"a machine)", flush=True)
        clock = RealTimeClock(profile.timing.period)
        gw.run(clock, until_cycle_done=False, max_time=args.duration + args.wait, stop=stop, every=view, every_s=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    j, sup = gw.drive.jog, gw.supervisor
    if sup.fault_code:
        print(f"jog stopped: fault {sup.fault.name} latched: {sup.fault_reason}. The valves are at neutral. Find the cause (`exhil preflight {where}`), "
              f"then jog again: a new jog starts with no fault; a gateway that keeps running clears a latched "
              f"fault only on an ECU reset (`exhil ecu reset {where}`)")
        return 1
    if j.started is None:
        print(f"jog did not run: no enable from the ECU within {args.wait:g} s (is it in AUTO? `exhil ecu status "
              f"{where}`; switch it with `exhil ecu auto {where}` while the jog waits)")
        return 1
    summary = (f"jog {args.joint} at {j.value:+.3f} stopped: {j.why}; it drove {j.elapsed:.2f} s and the "
               f"{args.joint} cylinder moved {j.moved * 1000:+.2f} mm ({j.start_position * 1000:.2f} -> "
               f"{j.position * 1000:.2f} mm)")
    print(summary)
    d = profile.valves[args.joint].deadband
    if d > 0:
        from gateway.feedforward import ValveOutputStage
        u = [0.0, 0.0, 0.0]
        u[j.index] = j.value
        on_bus = float(ValveOutputStage(profile.valves).apply(u, [0.0, 0.0, 0.0])[j.index])
        print(f"on the bus the command was {on_bus:+.3f}, not {j.value:+.3f}: the valve stage adds its dead-band "
              f"compensation, (1 - d) u + d tanh(u / (d / 4)) with d = {d:g} (deadband in [valves.{args.joint}] "
              f"of profile {profile.name}), so that the spool opens as far as a valve without a dead zone would")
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

    be = sub.add_parser("bench", help="compute time, real-time jitter against the floor, lockstep speed")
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
    be.set_defaults(func=cmd_bench)

    f = sub.add_parser("faults", help="the fault matrix: inject each fault over the bus, time the reaction")
    f.add_argument("--json", type=output_file, help="write the matrix as JSON (and Markdown next to it)")
    f.add_argument("--bus", type=bus_arg, help="one bus for every case (default: a udp_multicast group per case)")
    f.add_argument("--profile", type=profile_arg)
    f.add_argument("--only", action="append", help="run only the cases whose name contains this text")
    f.add_argument("--lifecycle", action="store_true",
                   help="the operator and restart sequences instead (exhil/lifecycle.py, docs/operation.md)")
    f.set_defaults(func=cmd_faults)

    pf = sub.add_parser("preflight", help="the pre-flight check before AUTO: sensors, valves, ECU on the bus")
    pf.add_argument("--profile", type=profile_arg)
    pf.add_argument("--bus", type=bus_arg, help="INTERFACE:CHANNEL of a bus the machine's nodes are on (not the "
                                                "embedded bus, which lives inside one process)")
    pf.add_argument("--duration", type=positive(float, 600.0), default=1.0, help="how long to listen, s")
    pf.set_defaults(func=cmd_preflight)

    from exhil.canopen_cli import add_parser as add_canopen_parser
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
