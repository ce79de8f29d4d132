"""What every `exhil` command shares: the one-line argparse, logging through a queue, the options of a
node and of a controller, their parsing into a RunConfig, and the turning of a user's mistake into one line
on stderr (exit code 2). exhil/cli/commands.py (every command) and exhil/cli/nodes.py (the three nodes) build on it."""

from __future__ import annotations

import argparse
import logging
import logging.handlers
import queue
import signal
import sys

from exhil_lib.errors import BadValue, UserError


def _setup_logging(level: str) -> logging.handlers.QueueListener:
    # the 1 kHz loops log through a queue: a log call only enqueues, a thread does the writing
    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s", "%H:%M:%S"))
    listener = logging.handlers.QueueListener(q, handler)
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(q)]
    root.setLevel(getattr(logging, level.upper(), logging.WARNING))
    listener.start()
    return listener


_MAY_BE_ZERO = {"wake_early", "plant_lead"}      # 0: the gateway sleeps to each deadline; the nodes keep their phase


def _timing_overrides(items: list[str] | None) -> dict:
    import dataclasses
    from exhil_lib.profile import Timing
    fields = {f.name: f.type for f in dataclasses.fields(Timing)}
    out = {}
    for item in items or []:
        key, sep, value = (x.strip() for x in item.partition("="))
        if not sep or key not in fields:
            raise BadValue(f"--timing {item!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        kind = int if fields[key] in (int, "int") else float
        out[key] = _number(value, kind, f"--timing {key}")
        if out[key] < 0 or (out[key] == 0 and key not in _MAY_BE_ZERO):
            raise BadValue(f"--timing {key}={value}: must be positive"
                           + (" or zero" if key in _MAY_BE_ZERO else ""))
        lo, hi = _TIMING_BOUNDS.get(key, (None, None))
        if (lo is not None and out[key] < lo) or (hi is not None and out[key] > hi):
            raise BadValue(f"--timing {key}={value}: must be within {lo:g} .. {hi:g}")
    return out


def _timing_bounds() -> dict:
    from exhil_lib.profile import MAX_PERIOD, MAX_TIMEOUT, MIN_PERIOD
    return {"period": (MIN_PERIOD, MAX_PERIOD), "sensor_timeout": (0, MAX_TIMEOUT), "valve_timeout": (0, MAX_TIMEOUT),
            "heartbeat_timeout": (0, MAX_TIMEOUT), "max_counter_delta": (1, 15), "overrun_streak": (1, 10**9),
            "wake_early": (0, MAX_PERIOD), "plant_lead": (0, MAX_PERIOD)}


_TIMING_BOUNDS = _timing_bounds()


def timing_item(text: str) -> str:
    """--timing KEY=VALUE, checked alone while the command line is parsed (a value against the others and
    the profile's, e.g. a timeout shorter than the period, when the profile is known)."""
    try:
        _timing_overrides([text])
    except BadValue as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


timing_item.kind = "timing"


def gain_item(text: str) -> str:
    """--gain [JOINT.]NAME=VALUE, its form and number checked while the command line is parsed (the name,
    against the law's gains, once the law is known)."""
    try:
        _gain_overrides([text])
    except BadValue as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


gain_item.kind = "gain"


def _gain_overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = (x.strip() for x in item.partition("="))
        section, _, name = key.rpartition(".")
        if not sep or not name or section not in ("", "common", "boom", "arm", "bucket"):
            raise BadValue(f"--gain {item!r}: expected [JOINT.]NAME=VALUE with JOINT one of common, boom, arm, "
                           f"bucket, e.g. boom.lambda0=12")
        out[key] = _number(value, float, f"--gain {key}")
    return out


def _number(text: str, kind, what: str):
    import math
    try:
        value = kind(text)
    except ValueError:
        raise BadValue(f"{what}={text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if not math.isfinite(value):
        raise BadValue(f"{what}={text!r} is not a finite number")
    return value


def _add_node_args(p: argparse.ArgumentParser, *, scenario: bool = True) -> None:
    from exhil.cli.args import bus_arg, profile_arg, scenario_arg
    p.add_argument("--profile", type=profile_arg,
                   help="hardware profile: a name in profiles/ or a TOML path (default: bench)")
    p.add_argument("--bus", type=bus_arg, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0, udp_multicast:239.74.163.2 "
                                 "(default: the profile's bus; bench: embedded:exhil, this project's in-process "
                                 "bus, one process)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: simulated time advanced by the plant's tick (deterministic); "
                        "realtime: the wall clock (default: lockstep)")
    p.add_argument("--timing", action="append", metavar="KEY=VALUE", type=timing_item,
                   help="override a [timing] value of the profile, e.g. sensor_timeout=0.01")
    if scenario:
        p.add_argument("--scenario", default="s1", type=scenario_arg,
                       help="scenario name in scenarios/ or a TOML path (default: s1)")
    from exhil.telemetry.cli import add_node_arguments
    add_node_arguments(p)


def _add_log_args(p: argparse.ArgumentParser) -> None:
    from exhil.cli.args import output_file
    p.add_argument("--log", action="append", metavar="FILE", type=output_file,
                   help="log every frame the gateway handles and sends: .log (candump -L), .asc or .blf, "
                        "read by can-utils, cantools and Vector tools; `exhil replay FILE` replays it")


def _add_controller_args(p: argparse.ArgumentParser) -> None:
    from exhil.cli.args import controller_arg, gains_arg
    p.add_argument("--controller", default="fo-astsmc", type=controller_arg, help="control law by name (default: fo-astsmc)")
    p.add_argument("--gains", type=gains_arg,
                   help="gain file name in gains/ or a TOML path (default: gains/<controller>.toml)")
    p.add_argument("--gain", action="append", metavar="[JOINT.]NAME=VALUE", type=gain_item, help="override one gain")
    p.add_argument("--feedforward", choices=["velocity", "none"], default="velocity",
                   help="shared reference-velocity feedforward, the same for every controller (default: velocity)")


def _run_config(args):
    from exhil.running.run import RunConfig
    return RunConfig(scenario=args.scenario, controller=getattr(args, "controller", "fo-astsmc"),
                     gains=getattr(args, "gains", None), mode=args.mode, profile=args.profile, bus=args.bus,
                     processes=getattr(args, "processes", "auto"),
                     feedforward=getattr(args, "feedforward", "velocity"),
                     gain_overrides=_gain_overrides(getattr(args, "gain", None)),
                     timing_overrides=_timing_overrides(args.timing), log=getattr(args, "log", None) or [],
                     gateway_mode=("listen-only" if getattr(args, "listen_only", False) else
                                   "dry-run" if getattr(args, "dry_run", False) else "normal"))




def refuse_in_process_bus(profile, command: str) -> None:
    """A node command, a request or a check in a process of its own needs a bus that crosses processes:
    the embedded (or virtual) bus lives inside one process (exhil run's), where nothing else is."""
    from exhil_lib.busio import IN_PROCESS
    if profile.bus.interface in IN_PROCESS:
        raise BadValue(f"the {profile.bus} bus lives inside one process (exhil run's): `exhil {command}` in a "
                       f"process of its own would be alone on it; give the bus the other nodes are on, e.g. "
                       f"--bus udp_multicast:239.74.163.2 (no root) or socketcan:vcan0 "
                       f"(docs/bench-in-three-terminals.md)")


def _stop_flag():
    """SIGTERM (and Ctrl-C) end a node cleanly: it leaves its loop (even a lockstep wait) and writes its
    report. flag[0]: a stop was asked; flag[1]: by Ctrl-C (SIGINT), not SIGTERM."""
    flag = [False, False]

    def handler(signum, frame):
        flag[0] = True
        flag[1] = flag[1] or signum == signal.SIGINT
        raise KeyboardInterrupt

    # A SIGTERM (or a Ctrl-C) that lands in a finalizer (llvmlite's, while a node starts) has its
    # KeyboardInterrupt swallowed by Python, which prints it as "Exception ignored" with a traceback. The
    # flag still ends the node at its next check: nothing to print.
    default_hook = sys.unraisablehook

    def unraisable(info):
        if not (flag[0] and info.exc_type is KeyboardInterrupt):
            default_hook(info)
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = unraisable
    return flag


def _finite_float(text: str) -> float:
    import math
    value = float(text)                      # ValueError: argparse says "invalid float value"
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse, answering a wrong argument in one line (not the whole usage) and exit code 2; an option
    of type float takes finite numbers only (NaN and inf are never a setting)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("type", float, _finite_float)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _user_errors() -> tuple[type[BaseException], ...]:
    """What a user's input can raise: the project's own UserError, and the errors of the libraries that
    read the user's files and buses (python-can, cantools, TOML)."""
    import tomllib
    import can
    from dbc.codec import ContractError
    errors: list[type[BaseException]] = [UserError, ContractError, tomllib.TOMLDecodeError,
                                         can.CanInitializationError, can.CanInterfaceNotImplementedError]
    try:
        from cantools.database import UnsupportedDatabaseFormatError
        errors.append(UnsupportedDatabaseFormatError)
    except ImportError:
        pass
    return tuple(errors)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def run_command(args) -> int:
    """Run a parsed command: its logging set up, a user's mistake in one line (exit 2), a run the machine
    refused in one line (exit 1, as a run with no result); anything else is a bug and keeps its traceback."""
    from exhil_lib.errors import RunFailed
    listener = _setup_logging(args.log_level)
    try:
        return args.func(args)
    except _user_errors() as exc:
        print(f"exhil {args.command}: {_one_line(exc)}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"exhil {args.command}: {_one_line(exc)}", file=sys.stderr)
        return 1
    finally:
        listener.stop()
