"""Command-line side of the telemetry: the shared flags, `exhil monitor`, `exhil record`, `exhil report`.

exhil/cli/commands.py calls:
    add_node_arguments(parser)     on run, gateway, plant and ecu: --telemetry/--no-telemetry, --machine,
                                   the Zenoh flags
    telemetry_from_args(args)      a context manager: the Telemetry to pass to exhil.running.run (None if off)
    open_telemetry(args)           the same, opened, or None (close it in a finally)
    add_commands(subparsers)       monitor, record, report

The same commands also run without exhil/cli/commands.py: `python -m exhil.telemetry monitor|record|report ...`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from exhil_lib.errors import BadValue, number, positive

from exhil.telemetry.access import LOOPBACK_FLAG
from exhil.telemetry.config import DEFAULT_RENDEZVOUS, settings_from_args


def _add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh (telemetry transport; see docs/telemetry.md)")
    g.add_argument("--machine", default=os.environ.get("EXHIL_MACHINE", "bench"),
                   help="machine name in the key expressions excavator/<machine>/... (default: bench)")
    from exhil.cli.args import zenoh_config_arg
    g.add_argument("--zenoh-config", metavar="FILE", type=zenoh_config_arg,
                   help="a Zenoh JSON5 configuration (mode, endpoints, TLS, user/password, access control); "
                        "examples in zenoh/")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                   help="client mode, connected to this router or peer, e.g. tcp/192.168.1.20:7447 (repeatable)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                   help="also listen here, e.g. tcp/0.0.0.0:7447 to be reachable from other hosts (repeatable)")
    g.add_argument("--zenoh-mode", choices=["peer", "client", "router"], help="override the session mode")
    g.add_argument("--zenoh-rendezvous", metavar="ENDPOINT",
                   help=f"loopback peer mode: the endpoint every process listens on or connects to "
                        f"(default: $EXHIL_ZENOH_RENDEZVOUS or {DEFAULT_RENDEZVOUS})")
    g.add_argument("--zenoh-child", action="store_true", help=argparse.SUPPRESS)


def add_node_arguments(p: argparse.ArgumentParser) -> None:
    """The telemetry flags of a node command (run, gateway, plant, ecu)."""
    default = os.environ.get("EXHIL_TELEMETRY", "0").lower() in ("1", "true", "yes", "on")
    p.add_argument("--telemetry", action=argparse.BooleanOptionalAction, default=default,
                   help="publish telemetry over Zenoh (watch with `exhil monitor`, keep with `exhil record`); "
                        "default: off, or $EXHIL_TELEMETRY")
    p.add_argument("--zenoh-commands", action="store_true",
                   help="ECU: accept operator requests over Zenoh (exactly excavator/<machine>/ecu/request); "
                        "refused unless the session is an authenticated client of a router with access control "
                        "(zenoh/client-machine.json5 + zenoh/router-acl.json5), or has its own")
    p.add_argument(LOOPBACK_FLAG, dest="zenoh_commands_unauthenticated_loopback", action="store_true",
                   help="ECU: accept operator requests over Zenoh WITHOUT authentication or access control, for "
                        "a bench on this host only (every endpoint on loopback); warns at every start")
    _add_zenoh_arguments(p)


def telemetry_from_args(args):
    """A context manager giving the Telemetry these flags ask for, or None (telemetry off)."""
    loopback = bool(getattr(args, "zenoh_commands_unauthenticated_loopback", False))
    commands = bool(getattr(args, "zenoh_commands", False)) or loopback
    if not getattr(args, "telemetry", False):
        if commands:
            raise BadValue(f"{'--zenoh-commands' if not loopback else LOOPBACK_FLAG} needs --telemetry (the "
                           f"requests come through the telemetry's Zenoh session)")
        return contextlib.nullcontext(None)
    from exhil.telemetry.config import check_settings
    from exhil.telemetry.publish.publisher import Telemetry
    settings = check_settings(settings_from_args(args))      # a configuration Zenoh refuses: one line, now
    return Telemetry(args.machine, settings, commands=commands, unauthenticated_loopback=loopback)


def open_telemetry(args):
    """The Telemetry these flags ask for, opened (close it with .close()), or None."""
    tel = telemetry_from_args(args)
    return tel.open() if tel is not None and hasattr(tel, "open") else None


# ---------------------------------------------------------------------------- commands
def add_commands(sub) -> None:
    m = sub.add_parser("monitor", help="live view of a machine's telemetry (any host of the Zenoh network)",
                       description="Live terminal view of a machine's telemetry: per joint reference, position, "
                                   "error and command; loop time and jitter; ECU mode; faults.")
    _add_zenoh_arguments(m)
    m.add_argument("--rate", type=positive(float, 1000.0), default=10.0, help="screen refreshes per second (default 10)")
    m.add_argument("--once", action="store_true", help="print one snapshot once data has arrived, and exit")
    m.add_argument("--frames", type=positive(int, 10**6), help="print this many snapshots (plain text, no screen control), then exit")
    m.add_argument("--timeout", type=positive(float, 86400.0), default=10.0,
                   help="--once/--frames: give up after this many s without data (exit status 1)")
    m.add_argument("--plain", action="store_true", help="no ANSI screen control (one snapshot after another)")
    m.add_argument("--schema", action="store_true", help="print the telemetry schema (JSON) and exit")
    m.set_defaults(func=_cmd_monitor)

    r = sub.add_parser("record", help="record a run's telemetry to a file (MCAP: Foxglove, exhil report)",
                       description="Record all telemetry of a machine to an MCAP file, until the run it watches "
                                   "ends (its gateway ends its stream or disappears), or Ctrl-C.")
    from exhil.cli.args import mcap_arg, output_dir, output_file
    r.add_argument("file", type=output_file, help="output file (.mcap)")
    _add_zenoh_arguments(r)
    r.add_argument("--wait", type=positive(float, 86400.0), default=None,
                   help="give up if no gateway appears within this many s (default: wait forever)")
    r.add_argument("--max-time", type=positive(float, 1e6), default=None, help="stop after this many s of recording")
    r.add_argument("--grace", type=positive(float, 3600.0), default=1.0,
                   help="after the gateway ends: wait this long for the other nodes' last samples (s)")
    r.add_argument("--ready-file", help=argparse.SUPPRESS)
    r.set_defaults(func=_cmd_record)

    p = sub.add_parser("report", help="RMSE, MAXE, loop figures and plots from a recording",
                       description="Recompute RMSE and MAXE per cylinder, the loop statistics and the plots "
                                   "from a recording made by `exhil record`.")
    p.add_argument("file", type=mcap_arg, help="a recording (.mcap)")
    p.add_argument("--json", type=output_file, help="write the figures as JSON (the keys of `exhil run --json`)")
    p.add_argument("--plots", metavar="DIR", type=output_dir, help="directory for the plots (default: next to FILE)")
    p.add_argument("--no-plots", action="store_true", help="no plots")
    p.add_argument("--cycle", type=number(int, -10**6, 10**6), default=-1, help="which dig cycle of the recording (default: the last)")
    p.set_defaults(func=_cmd_report)


def _cmd_monitor(args) -> int:
    from exhil.telemetry.config import check_settings
    from exhil.telemetry.monitor import main
    check_settings(settings_from_args(args))
    return main(args)


def _cmd_record(args) -> int:
    from exhil.telemetry.config import check_settings
    from exhil.telemetry.record import main
    check_settings(settings_from_args(args))
    return main(args)


def _cmd_report(args) -> int:
    from exhil.telemetry.report import main
    return main(args)


def main(argv: list[str] | None = None) -> int:
    """`python -m exhil.telemetry monitor|record|report ...`"""
    p = argparse.ArgumentParser(prog="python -m exhil.telemetry", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
