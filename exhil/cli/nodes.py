"""The three node commands, `exhil gateway`, `exhil plant` and `exhil ecu`: each a node process on a
shared bus. exhil/cli/commands.py offers them among every other command; the lifecycle launcher's forked
children run them through this module's `main`, which knows only these three."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from exhil.cli.common import (_add_controller_args, _add_log_args, _add_node_args, _number, _Parser, _run_config,
                              _stop_flag, _timing_overrides, refuse_in_process_bus, run_command)
from exhil_lib.clock import LockstepStalled
from exhil_lib.errors import positive
from exhil.cli.args import output_file
from exhil.running.run_result import live_view, print_result


def cmd_gateway(args) -> int:
    # first: a Ctrl-C or a SIGTERM while the gateway starts ends it too (one that lands in a finalizer of
    # numba's cache loading would be lost otherwise, and the gateway would run its whole cycle)
    stop = _stop_flag()
    try:
        return _gateway(args, stop)
    except KeyboardInterrupt:
        print(f"gateway stopped{' by Ctrl-C' if stop[1] else ''} before its loop started")
        return 130 if stop[1] else 0


def _gateway(args, stop) -> int:
    from exhil_lib.busio import open_bus
    from exhil.running.run import (GATEWAY_READS, bring_up_over_bus, build_gateway, check_config, close_gateway_log,
                           make_clock, open_node_bus, result_dict)
    from exhil.running.run_result import write_json
    cfg = _run_config(args)
    profile = check_config(cfg, bus=False)        # the bus opens below (listen-only where asked)
    refuse_in_process_bus(profile, "gateway")
    listen_only = cfg.gateway_mode == "listen-only"
    bus = open_bus(profile.bus, listen_only=listen_only) if listen_only else open_node_bus(profile, GATEWAY_READS)
    # what queues from here until the loop begins is dropped then, by its receive times (Inbox.discard_pending)
    logging.getLogger("exhil.gateway").info("gateway on %s: bus open", profile.bus)
    if args.preflight:
        from exhil.cli.canopen import preflight_lines
        from gateway.preflight import passed, preflight
        # a CANopen profile: the per-node scan first (its devices send PDOs only once a master started them)
        checks = preflight_lines(bus, profile, 1.0) or preflight(bus, profile)
        print("\n".join(str(c) for c in checks))
        if not passed(checks):
            print("pre-flight check failed: the gateway does not start")
            bus.shutdown()
            return 1
    from exhil.telemetry.cli import open_telemetry
    tel = open_telemetry(args)
    interrupted = False
    stalled = None
    try:
        gw = build_gateway(bus, profile, cfg, telemetry=tel)
        bring_up_over_bus(gw, args.stall_timeout)        # the machine adapter's devices (not in listen-only, dry-run)
        clock = make_clock(gw, cfg.mode, capacity_s=gw.table.duration + 60, stall_timeout=args.stall_timeout)
        t0 = time.perf_counter()
        if cfg.gateway_mode != "normal":
            print(f"gateway in {cfg.gateway_mode} mode on {profile.bus}: it transmits nothing", flush=True)
        from exhil_lib.rt import apply_realtime
        rt = apply_realtime(args.rt_priority, args.cpu, args.mlockall, args.gc_freeze)
        if rt.lines():
            print("\n".join(rt.lines()), file=sys.stderr, flush=True)
        try:
            gw.run(clock, until_cycle_done=not args.forever and args.max_time is None and not listen_only,
                   max_time=args.max_time, stop=lambda: stop[0], every=live_view if listen_only or args.verbose else None)
        except KeyboardInterrupt:
            pass
        except LockstepStalled as exc:
            stalled = exc
        finally:
            interrupted = stop[1]              # Ctrl-C (SIGTERM is a normal end), even one a finalizer swallowed
            rt.restore()
            close_gateway_log(gw)
            if args.report:
                write_json(gw.report(clock), args.report)
        result = result_dict(cfg, profile, gw, clock, time.perf_counter() - t0, processes="multi")
    finally:
        bus.shutdown()
        if tel is not None:
            tel.close()
    if args.json:
        write_json(result, args.json)
    if stalled is not None:
        return _stalled("gateway", profile, stalled)
    if not result["completed"]:
        print(f"gateway stopped{' by Ctrl-C' if interrupted else ''}: no result: {result['why']}")
        return 130 if interrupted else (1 if gw.sequencer.cycle_aborted or gw.supervisor.fault_code else 0)
    print_result(result)
    if args.strict and not result["valid"]:
        print("gateway: --strict: the result is not valid: " + "; ".join(result["invalid_because"]))
        return 1
    return 0


def _stalled(command: str, profile, exc) -> int:
    """A node alone in lockstep: it waited for its peer's frame until its stall timeout. One line, exit 1."""
    peer = {"plant": "is `exhil gateway`", "ecu run": "is `exhil plant`",
            "gateway": "are `exhil plant` and `exhil ecu run`"}.get(command, "are its peers")
    print(f"exhil {command}: {exc}: in lockstep it advances only when its peers' frames arrive; {peer} "
          f"running on {profile.bus} in lockstep? "
          f"(docs/bench-in-three-terminals.md)", file=sys.stderr)
    return 1


@contextmanager
def _node_process(profile, reads, args):
    """What a plant or ECU process holds while its node runs: its bus (with the node's filters), the
    stop flag SIGTERM sets, and its telemetry; Ctrl-C ends the node as SIGTERM does; both close on the
    way out, whatever happened."""
    from exhil.running.run import open_node_bus
    from exhil.telemetry.cli import open_telemetry
    bus = open_node_bus(profile, reads)
    stop = _stop_flag()
    tel = None
    try:
        tel = open_telemetry(args)
        yield bus, tel, stop
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
        if tel is not None:
            tel.close()


def cmd_plant(args) -> int:
    from exhil.running.run import PLANT_READS, build_plant, make_clock, resolve_profile
    profile = resolve_profile(_run_config(args))
    refuse_in_process_bus(profile, "plant")
    plant = None
    try:
        with _node_process(profile, PLANT_READS, args) as (bus, tel, stop):
            plant = build_plant(bus, profile, args.scenario, faults=args.fault or None,
                                sim_clock=args.mode == "lockstep", telemetry=tel,
                                await_start=args.await_start and args.mode == "lockstep")
            period = profile.timing.period
            clock = make_clock(plant, args.mode, stall_timeout=args.stall_timeout)
            print(f"plant on {profile.bus} ({args.mode}), scenario {args.scenario}", flush=True)
            plant.adapter.serve_bring_up(stop=lambda: stop[0])      # a machine's devices (its adapter's)
            max_ticks = int(args.max_time / period) if args.max_time else None
            try:
                plant.run(clock, stop=lambda: stop[0] or (max_ticks is not None and plant.ticks >= max_ticks))
            except LockstepStalled as exc:
                return _stalled("plant", profile, exc)
    finally:                                   # what the plant saw is written even when it failed
        if args.report and plant is not None:
            Path(args.report).write_text(json.dumps(plant.report()))
        if plant is not None:
            plant.plant.close()
    if plant.model_failure is not None:        # its last line: what the run's parent reports
        print(f"exhil plant: plant model failed: {plant.model_failure}", file=sys.stderr, flush=True)
        return 3
    return 0


def cmd_ecu(args) -> int:
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile).with_bus(args.bus)
    if args.over_zenoh and args.action != "run":          # a Zenoh query: no bus of this process's own
        return _ecu_request_over_zenoh(args)
    refuse_in_process_bus(profile, f"ecu {args.action}")
    if args.action == "run":
        from exhil.running.run import ECU_READS, build_ecu, make_clock
        import dataclasses
        if args.timing:
            profile = dataclasses.replace(profile, timing=dataclasses.replace(profile.timing, **_timing_overrides(args.timing)))
        mute = args.mute
        with _node_process(profile, ECU_READS, args) as (bus, tel, stop):
            ecu = build_ecu(bus, profile, autostart=args.autostart, paced_by_plant=args.mode == "lockstep", mute=mute,
                            telemetry=tel)
            clock = make_clock(ecu, args.mode, stall_timeout=args.stall_timeout)
            print(f"ECU on {profile.bus} ({args.mode}){', autostart' if args.autostart else ''}", flush=True)
            try:
                ecu.run(clock, stop=lambda: stop[0])
            except LockstepStalled as exc:
                return _stalled("ecu run", profile, exc)
        return 0
    from ecu_sim.client import EcuClient
    with EcuClient(profile) as client:
        if args.action == "status":
            status = client.status(timeout=args.timeout)
            if status is None:
                print(f"no ECU_STATUS on {profile.bus} within {args.timeout} s")
                return 1
            print(json.dumps(status, indent=2))
            return 0
        ok = client.request(args.action, wait=args.timeout)
        print(ok.message)
        return 0 if ok.accepted else 1


def _ecu_request_over_zenoh(args) -> int:
    """`exhil ecu ACTION --over-zenoh`: the request as a Zenoh query (TelemetryClient.request), with this
    command's Zenoh flags (an operator's identity: zenoh/client-operator.json5)."""
    from exhil_lib.errors import BadValue
    from exhil.telemetry.client import TelemetryClient
    from exhil.telemetry.config import settings_from_args
    if args.action in ("run", "status"):
        raise BadValue(f"--over-zenoh sends a request (estop, reset, auto, ...), not {args.action!r} "
                       f"(the ECU's status over Zenoh: exhil monitor)")
    try:
        client = TelemetryClient(args.machine, settings_from_args(args), retry_for=args.timeout).open()
    except ConnectionError as exc:
        print(f"ECU: {args.action} not sent: {exc}")
        return 1
    try:
        answer = client.request(args.action, timeout=args.timeout)
    finally:
        client.close()
    if answer.get("accepted"):
        print(f"ECU: {args.action} done over Zenoh (mode {answer.get('mode')})")
        return 0
    why = answer.get("error") or answer.get("result")
    mode = f" (mode {answer['mode']})" if answer.get("mode") else ""
    print(f"ECU: {args.action} over Zenoh refused: {why}{mode}")
    return 1


MAX_TIME = 1e6         # s of a node's run (11 days): beyond, a typo


def fault_spec(text: str) -> str:
    """--fault KIND[:JOINT][@START[+DURATION]][,PARAM=VALUE...], checked while the command line is parsed."""
    from plant_server.faults import FaultSpec
    from exhil_lib.errors import UserError
    try:
        FaultSpec.parse(text)
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


fault_spec.hostile = [("bogus:arm@1", "an unknown fault kind"), ("frozen:stick@1", "an unknown joint"),
                      ("frozen:arm@nan", "a NaN start")]


def mute_window(text: str) -> tuple[float, float]:
    """--mute START+DURATION (s of the ECU's time; no +DURATION: for ever)."""
    import math
    a, _, b = text.partition("+")
    try:
        start = _number(a, float, "--mute START")
        duration = _number(b, float, "--mute DURATION") if b else math.inf
    except Exception as exc:  # noqa: BLE001 - BadValue: the user's
        raise argparse.ArgumentTypeError(str(exc)) from None
    if start < 0 or duration <= 0:
        raise argparse.ArgumentTypeError(f"--mute {text!r}: START >= 0 and DURATION > 0, s")
    return start, duration


mute_window.hostile = [("soon", "not a number"), ("1+nan", "a NaN duration"), ("-1+2", "a negative start"),
                       ("1+0", "a zero duration")]


def add_node_commands(sub) -> None:
    """The gateway, plant and ecu sub-commands, on an argparse sub-parsers object."""
    g = sub.add_parser("gateway", help="the controller node alone, on a shared bus")
    _add_node_args(g)
    _add_controller_args(g)
    g.add_argument("--json", type=output_file, help="write the results as JSON")
    _add_log_args(g)
    g.add_argument("--forever", action="store_true", help="keep running after the dig cycle")
    g.add_argument("--max-time", type=positive(float, MAX_TIME), help="stop after this much time, s")
    g.add_argument("--report", type=output_file, help="on exit, write the supervisor's history and the loop figures as JSON")
    g.add_argument("--listen-only", action="store_true", help="bring-up: decode and show the sensors, never transmit")
    g.add_argument("--dry-run", action="store_true", help="bring-up: compute the commands (as if enabled, through "
                                                         "the dig cycle) and publish them as telemetry; transmit nothing")
    g.add_argument("--preflight", action="store_true", help="run the pre-flight check first; do not start if it fails")
    g.add_argument("--verbose", action="store_true", help="a live line every second")
    g.add_argument("--strict", action="store_true",
                   help="exit status 1 when the result is not valid (a real-time loop that missed more than 1 %% of "
                        "its deadlines)")
    from exhil_lib.rt import add_realtime_args
    add_realtime_args(g)
    g.add_argument("--stall-timeout", type=positive(float, 3600.0), default=30.0, help="lockstep: give up after this many s")
    g.set_defaults(func=cmd_gateway)

    pl = sub.add_parser("plant", help="the simulated excavator alone, on a shared bus")
    _add_node_args(pl)
    pl.add_argument("--max-time", type=positive(float, MAX_TIME), help="stop after this much (simulated) time, s")
    pl.add_argument("--fault", action="append", metavar="SPEC", type=fault_spec,
                    help="inject a sensor-side fault, e.g. frozen:arm@5.0 or loss:boom@3+0.5,p=0.3 "
                         "(plant_server/faults.py lists them)")
    pl.add_argument("--report", type=output_file, help="on exit, write what the plant saw (valve states, faults, trace) as JSON")
    pl.add_argument("--await-start", action="store_true",
                    help="lockstep: tick 0 waits for the ECU's cycle start (an ECU run with --autostart), so "
                         "that the gateway sees it on the same tick in every layout")
    pl.add_argument("--stall-timeout", type=positive(float, 3600.0), default=60.0, help="lockstep: give up after this many s")
    pl.set_defaults(func=cmd_plant)

    e = sub.add_parser("ecu", help="the simulated machine ECU, or a request to it")
    e.add_argument("action", nargs="?", default="run",
                   choices=["run", "status", "auto", "manual", "off", "estop", "reset", "start", "stop"],
                   help="run: the ECU node; status: print the ECU's status; others: send that request")
    _add_node_args(e, scenario=False)
    e.add_argument("--autostart", action="store_true", help="run: go to AUTO and start a dig cycle once the gateway is seen")
    e.add_argument("--timeout", type=positive(float, 3600.0), default=1.0, help="requests: how long to wait for the ECU's answer, s")
    e.add_argument("--over-zenoh", action="store_true",
                   help="requests: send it over Zenoh (excavator/<machine>/ecu/request, the ECU run with "
                        "--zenoh-commands) with the Zenoh flags below, not on the bus")
    e.add_argument("--mute", metavar="START+DURATION", type=mute_window, help="run: fault injection, the heartbeat goes silent "
                                                            "over this window of the ECU's time, s")
    e.add_argument("--stall-timeout", type=positive(float, 3600.0), default=60.0, help="lockstep: give up after this many s")
    e.set_defaults(func=cmd_ecu)


def main(argv: list[str] | None = None) -> int:
    """`gateway ...`, `plant ...` or `ecu ...`, as `exhil` takes them."""
    p = _Parser(prog="exhil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default="warning", type=str.lower, choices=("debug", "info", "warning", "error"),
                   help="debug, info, warning (default), error")
    add_node_commands(p.add_subparsers(dest="command", required=True, parser_class=_Parser))
    return run_command(p.parse_args(list(sys.argv[1:] if argv is None else argv)))


if __name__ == "__main__":
    sys.exit(main())
