"""`python -m exhil_dev.uml` and `exhil uml`: the command line, and ``run_in_uml``, the same as a Python call.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
from typing import BinaryIO, Iterable, Mapping, Sequence, TextIO

from exhil_dev.uml.boot import EXIT_BOOT, probe, report, run_kernel
from exhil_dev.uml.host import UmlError, native_vcan, say
from exhil_dev.uml.provision import setup


def run_in_uml(command: Sequence[str], cwd: str | os.PathLike | None = None,
               timeout: float | None = None, env: Mapping[str, str] | None = None, *,
               vcan: int = 1, mem: str = "1G", stdout: BinaryIO | TextIO | None = None,
               stderr: BinaryIO | TextIO | None = None, verbose: bool = False) -> int:
    """Run ``command`` inside UML with vcan0..vcan{vcan-1} up; return its exit code.

    Its stdout/stderr are streamed to ``stdout``/``stderr`` (default: this process's). ``env`` adds
    to (overrides) this process's environment, which the command inherits. Returns 124 on timeout
    (measured from the command's start), 125 when UML or vcan did not come up (reason on stderr).
    """
    try:
        kernel = setup()
        r = run_kernel(kernel, list(command), cwd=os.path.abspath(cwd or os.getcwd()), timeout=timeout,
                       env=env, vcan=vcan, mem=mem, stdout=sys.stdout if stdout is None else stdout,
                       stderr=sys.stderr if stderr is None else stderr, verbose=verbose,
                       keep=bool(os.environ.get("EXHIL_UML_KEEP")))
    except (UmlError, OSError) as e:
        say(f"UML not started: {e}")
        return EXIT_BOOT
    report(r)
    if verbose:
        say(f"vcan up after {r.seconds_boot:.2f} s; total {r.seconds_total:.2f} s; exit {r.code}")
    return r.code


def check() -> int:
    ok, why = native_vcan()
    if ok:
        print(f"native: {why}")
        return 0
    print(f"native: {why}")
    try:
        k = setup()
        ok, why2 = probe(k)
    except (UmlError, OSError) as e:
        print(f"uml: {e}")
        return 1
    if ok:
        print(f"uml: works with {k.describe()}: {why2}")
        return 2
    print(f"uml: {k.describe()} does not work: {why2} (try `python -m exhil_dev.uml --setup --force`)")
    return 1


def _parse_env(items: Iterable[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            raise SystemExit(f"--env {it!r}: expected NAME=VALUE")
        out[k] = v
    return out


def _env_item(text: str) -> str:
    k, sep, _ = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    return text


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= n <= 64:
        raise argparse.ArgumentTypeError(f"{text!r} must be within 1 .. 64")
    return n


_count.bounds = (1, 64, False)
_count.kind = int


def _seconds(text: str) -> float:
    import math
    try:
        s = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(s) and 0 < s <= 86400 * 7):
        raise argparse.ArgumentTypeError(f"{text!r} must be above 0 and at most 604800 s")
    return s


_seconds.bounds = (0, 86400 * 7, True)
_seconds.kind = float


class _OneLineParser(argparse.ArgumentParser):
    """A wrong argument in one line and exit code 2, as every exhil command answers."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(prog: str = "python -m exhil_dev.uml") -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog=prog, description="Run a command on a user-mode-linux kernel with SocketCAN vcan up "
        "(for hosts, WSL2 and containers without vcan).",
        epilog="exit status: the command's; 124 timeout; 125 UML/vcan did not come up. "
               "Cache: $EXHIL_UML_DIR (default ~/.cache/excavator-hil/uml).")
    p.add_argument("--setup", action="store_true", help="find or provision a working kernel, then exit")
    p.add_argument("--force", action="store_true", help="with --setup: ignore the cached kernel")
    p.add_argument("--check", action="store_true",
                   help="exit 0 if native vcan works, 2 if UML is needed and works, 1 if neither")
    p.add_argument("--vcan", type=_count, default=1, metavar="N", help="create vcan0..vcanN-1 (1)")
    p.add_argument("--mem", default="1G", help="UML memory (1G)")
    p.add_argument("--cwd", default=None, metavar="DIR", help="working directory (current)")
    p.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                   help="kill the command after S seconds (exit 124)")
    p.add_argument("--env", action="append", default=[], metavar="K=V", type=_env_item, help="set for the command")
    p.add_argument("-v", "--verbose", action="store_true", help="show the kernel's console too")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    return p


def main(argv: Sequence[str] | None = None, prog: str = "python -m exhil_dev.uml") -> int:
    args = build_parser(prog).parse_args(argv)
    cmd = list(args.command)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if args.check:
        return check()
    if args.setup:
        try:
            k = setup(force=args.force)
        except (UmlError, OSError) as e:
            say(str(e))
            return 1
        print(f"exhil-uml: kernel: {k.describe()}")
        return 0
    if not cmd:
        build_parser(prog).print_usage(sys.stderr)
        say("no command given (use: -- COMMAND ARGS...)")
        return 2

    def _term(signum, frame):  # a killed runner must not leave a kernel running
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not in the main thread
        signal.signal(signal.SIGTERM, _term)
    return run_in_uml(cmd, cwd=args.cwd, timeout=args.timeout, env=_parse_env(args.env),
                      vcan=args.vcan, mem=args.mem, verbose=args.verbose)
