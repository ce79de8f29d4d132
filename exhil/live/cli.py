"""Command-line side of the live views: `exhil foxglove` and `exhil panel`.

exhil/cli/commands.py calls `add_commands(subparsers)`, as it does exhil/telemetry/cli.py's. The same commands
run without it: `python -m exhil.live foxglove|panel ...`.
"""

from __future__ import annotations

import argparse
import sys

from exhil_lib.errors import positive

from exhil.telemetry.cli import _add_zenoh_arguments


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (0-65535)")
    return v


def add_commands(sub) -> None:
    f = sub.add_parser("foxglove", help="serve a machine's telemetry live to Foxglove / Lichtblick (WebSocket)",
                       description="Serve a machine's telemetry over the Foxglove WebSocket protocol (foxglove-sdk): "
                                   "the channels `exhil record` writes, a 3D scene of the machine, the events as a "
                                   "log. Open it in Foxglove or Lichtblick with the layout docs/foxglove-layout.json "
                                   "(docs/live-views.md).")
    _add_zenoh_arguments(f)
    f.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0 for other hosts: no authentication)")
    f.add_argument("--port", type=_port, default=8765, help="WebSocket port (default 8765; 0: a free one)")
    f.add_argument("--wait", type=positive(float), default=30.0,
                   help="give up (exit 2) when no node of the machine is on the network within this many s (default 30)")
    f.add_argument("--backlog", type=positive(int), default=4096,
                   help="messages kept per viewer that falls behind before its oldest are dropped (default 4096)")
    f.add_argument("--write-layout", metavar="FILE",
                   help="write the Foxglove layout for --machine to FILE (docs/foxglove-layout.json is bench's) and exit")
    f.set_defaults(func=_cmd_foxglove)

    p = sub.add_parser("panel", help="a bench panel in the browser: live plots, state, operator buttons (localhost)",
                       description="Serve one page on localhost (a Bokeh server): per cylinder the reference, the "
                                   "position and the error; the ECU's mode, the gateway's state and fault; the "
                                   "loop's overruns; buttons for the operator requests, sent through the ECU's Zenoh "
                                   "request path (its --zenoh-commands) under the identity of --zenoh-config. A "
                                   "bench convenience, not a safety function (docs/live-views.md).")
    _add_zenoh_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this computer only)")
    p.add_argument("--port", type=_port, default=8080, help="HTTP port (default 8080)")
    p.add_argument("--wait", type=positive(float), default=30.0,
                   help="give up (exit 2) when the machine's gateway is not on the network within this many s (default 30)")
    p.add_argument("--window", type=positive(float), default=10.0, help="seconds of each plot (default 10)")
    p.add_argument("--points", type=positive(float), default=100.0,
                   help="points a second in the plots (default 100: every 10th tick at 1 kHz)")
    p.add_argument("--refresh", type=positive(float), default=20.0, help="redraws a second (default 20)")
    p.add_argument("--view-only", action="store_true", help="no buttons (no operator identity needed)")
    from exhil.telemetry.access import LOOPBACK_FLAG
    p.add_argument(LOOPBACK_FLAG, dest="loopback_bench", action="store_true",
                   help="buttons without an identity, for an ECU on this computer run with the same flag "
                        "(unauthenticated requests on loopback only)")
    p.set_defaults(func=_cmd_panel)


def _cmd_foxglove(args) -> int:
    if args.write_layout:
        from pathlib import Path
        from exhil.live.layout import text
        from exhil_lib.errors import NotFound
        out = Path(args.write_layout)
        if not out.resolve().parent.is_dir():
            raise NotFound(f"cannot write {args.write_layout}: no directory {str(out.resolve().parent)!r}")
        out.write_text(text(args.machine))
        print(f"wrote {out} (machine {args.machine})")
        return 0
    from exhil.live.foxglove_bridge import main
    return main(args)


def _cmd_panel(args) -> int:
    from exhil.live.panel import serve
    return serve(args)


def main(argv: list[str] | None = None) -> int:
    """`python -m exhil.live foxglove|panel ...`"""
    from exhil.cli.common import _Parser, run_command
    p = _Parser(prog="python -m exhil.live", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default="warning")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_commands(sub)
    return run_command(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
