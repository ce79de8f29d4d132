"""The argparse types of `exhil`'s options that name a file, a resource or a bus: each checks its value
while the command line is parsed, before anything starts, and a wrong one is one line and exit code 2
(argparse's own error, `exhil CMD: error: argument --x: ...`).

    p.add_argument("--profile", type=profile_arg)          # a name in profiles/ or a TOML path, loaded
    p.add_argument("--json", type=output_file)             # a file to write: its folder must exist

Each type says what it is on itself (`reads`: the kind of file it reads; `writes`: "file" or "dir"),
so that hil_tests/test_cli_surface.py, which walks the whole parser, tries every such option with
hostile files: missing, empty, a directory, unreadable, another format's, truncated.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from exhil_lib.errors import UserError


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _checked(kind: str, check):
    """An argparse type that runs `check(text)` (raising the project's UserError, or the errors of the
    library that reads the file) and keeps the text as given."""
    def parse(text: str):
        try:
            check(text)
        except argparse.ArgumentTypeError:
            raise
        except (UserError, OSError, ValueError, KeyError, TypeError) as exc:
            raise argparse.ArgumentTypeError(_one_line(exc) or f"{text!r}: not a usable {kind}") from None
        return text
    parse.__name__ = kind
    parse.reads = kind
    return parse


def _readable_file(path: Path, what: str) -> None:
    if not path.exists():
        raise UserError(f"no {what} {str(path)!r}")
    if path.is_dir():
        raise UserError(f"{str(path)!r} is a folder, not a {what}")
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as exc:
        raise UserError(f"cannot read {what} {str(path)!r}: {exc.strerror or exc}") from None


# ---------------------------------------------------------------------------- the project's resources
def _profile(text: str) -> None:
    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile
    load_machine(load_profile(text).machine)          # a profile whose machine file is not usable, too


def _scenario(text: str) -> None:
    from exhil_lib.scenario import load_scenario
    load_scenario(text)


def _gains(text: str) -> None:
    import math
    from gateway.controllers.base import load_gains
    gains = load_gains(text)
    stray = [k for k, v in gains.items() if k not in ("common", "boom", "arm", "bucket") and isinstance(v, (dict, list))]
    if stray:
        raise UserError(f"gain file {text}: not a gain file: its tables are [common], [boom], [arm], [bucket], not "
                        f"{', '.join(stray)}")
    if not any(gains.get(s) for s in ("common", "boom", "arm", "bucket")):
        raise UserError(f"gain file {text}: no gain in it ([common], [boom], [arm], [bucket] are empty)")
    for section, table in gains.items():
        if section in ("common", "boom", "arm", "bucket"):
            if not isinstance(table, dict):
                raise UserError(f"gain file {text}: [{section}] must be a table")
            for key, value in table.items():
                values = value if isinstance(value, list) else [value]
                if not values or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                    raise UserError(f"gain file {text}: [{section}] {key} = {value!r} is not a finite number")


def _controller(text: str) -> None:
    from gateway.controllers.base import controller_class
    controller_class(text)


def _bus(text: str) -> None:
    from exhil_lib.profile import BusSpec
    if not text.strip():
        raise UserError("an empty bus: INTERFACE:CHANNEL, e.g. udp_multicast:239.74.163.2")
    BusSpec.parse(text)


def _dbc(text: str) -> None:
    path = Path(text)
    _readable_file(path, "DBC file")
    import cantools
    try:
        db = cantools.database.load_file(str(path), database_format="dbc" if path.suffix.lower() == ".dbc" else None)
    except Exception as exc:  # noqa: BLE001 - whatever cantools says of a file that is not a DBC
        raise UserError(f"{text}: not a DBC cantools can read: {_one_line(exc)[:200]}") from None
    if not db.messages:
        raise UserError(f"{text}: a DBC with no frame in it")


def _zenoh_config(text: str) -> None:
    path = Path(text)
    _readable_file(path, "Zenoh configuration")
    import zenoh
    try:
        zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        why = _one_line(exc).split(" at /")[0]      # drop the Rust source location
        raise UserError(f"{text}: not a Zenoh configuration: {why[:300]}") from None


def _frame_log(text: str) -> None:
    path = Path(text)
    _readable_file(path, "log file")
    from exhil.judging.framelog import check_log_file
    check_log_file(path)


def _mcap(text: str) -> None:
    path = Path(text)
    _readable_file(path, "recording")
    with open(path, "rb") as f:
        head = f.read(8)
    if head != b"\x89MCAP0\r\n":
        raise UserError(f"{text}: not an MCAP recording (it does not start with MCAP's magic bytes)")


profile_arg = _checked("profile", _profile)
scenario_arg = _checked("scenario", _scenario)
gains_arg = _checked("gain file", _gains)
controller_arg = _checked("controller", _controller)
bus_arg = _checked("bus", _bus)
dbc_arg = _checked("DBC file", _dbc)
zenoh_config_arg = _checked("Zenoh configuration", _zenoh_config)
frame_log_arg = _checked("frame log", _frame_log)
mcap_arg = _checked("MCAP recording", _mcap)
for _t, _kind in ((profile_arg, "profile"), (scenario_arg, "scenario"), (gains_arg, "gains"),
                  (dbc_arg, "dbc"), (zenoh_config_arg, "zenoh-config"), (frame_log_arg, "frame-log"),
                  (mcap_arg, "mcap")):
    _t.reads = _kind
controller_arg.reads = None          # names, not files
bus_arg.reads = None
controller_arg.names = "controller"
bus_arg.names = "bus"


# ---------------------------------------------------------------------------- what a command writes
def output_file(text: str) -> str:
    """A file the command writes at its end: said now if it cannot be (its folder missing, a folder in
    its place), not after a whole run."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty file name")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder: give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no folder {str(parent)!r} to write it in")
    if not os.access(parent, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: the folder {str(parent)!r} is not writable")
    return text


output_file.writes = "file"


def output_dir(text: str) -> str:
    """A folder the command writes files into (made if missing, its parent must exist)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty folder name")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder")
    if not path.exists() and not (path.parent if str(path.parent) else Path(".")).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no folder {str(path.parent)!r} to make it in")
    return text


output_dir.writes = "dir"
