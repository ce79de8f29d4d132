"""The project's own errors: what a user got wrong, or what the machine would not do, said in one line.

The CLI (exhil/cli/commands.py) turns a `UserError` (and the errors of the libraries it wraps: python-can's,
cantools', TOML's) into one line on stderr and exit code 2: the command line must change. A `RunFailed`
is one line and exit code 1, as a run that ended without a result: the command was right, the machine
(or a node of the run) said no. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user asked for: a name, a file, a value. Its message is the whole answer."""


class NotFound(UserError, FileNotFoundError):
    """A named resource (profile, machine, scenario, gain set, campaign, ...) or a file that is not there."""


class BadValue(UserError, ValueError):
    """A value the user gave that cannot be used (malformed, out of range, of the wrong kind)."""


def number(kind, lo=None, hi=None, *, above: bool = False, what: str = ""):
    """An argparse type: a finite number of `kind` (int or float) within [lo, hi] (`above`: lo itself
    excluded); None: no bound that side. The bounds are on the type (`.bounds`), for the tests that
    try every option with values just out of them (hil_tests/test_cli_surface.py)."""
    import argparse
    import math

    def parse(text: str):
        try:
            value = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if lo is not None and (value <= lo if above else value < lo):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'above' if above else 'at least'} {lo:g}"
                                             + (f" {what}" if what else ""))
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"{text!r} must be at most {hi:g}" + (f" {what}" if what else ""))
        return value
    parse.__name__ = f"{kind.__name__}"
    parse.bounds = (lo, hi, above)
    parse.kind = kind
    return parse


def positive(kind, most=None):
    """An argparse type: a number of `kind` (int or float) above zero, finite, and at most `most`."""
    import argparse
    inner = number(kind, 0, most, above=True)

    def parse(text: str):
        try:
            return inner(text)
        except argparse.ArgumentTypeError as exc:
            if "must be above" in str(exc):
                raise argparse.ArgumentTypeError(f"{text!r} must be above zero") from None
            raise
    parse.__name__ = f"positive {kind.__name__}"
    parse.bounds = inner.bounds
    parse.kind = kind
    return parse


class RunFailed(Exception):
    """The run could not go on, with a command line that was right: the machine or a node refused (a CANopen
    device's bring-up, ...). Its message is the whole answer; exit code 1, as a run with no result."""

