"""The whole command line, tried with hostile input: every subcommand and every option of `exhil`, found
by walking its argparse parser (a command added later is covered without editing this file).

For each option, from what the option declares about itself (its `type`, its `choices`, its action):
- an unknown option and an unknown subcommand at every level;
- a choice that is not one;
- a number: not a number, NaN, infinity, an overflow, a fraction for an integer, and just out of the
  bounds its type carries (exhil_lib.errors.number / positive: below, above, negative, huge);
- a flag given a value;
- a file it reads (exhil/cli/args.py's types, or an option named like one: --profile, --scenario,
  --gains, --dbc, --zenoh-config): missing, empty, a folder, unreadable, text where a binary format is
  expected, another format's file, a truncated file, binary noise where text is expected;
- a file or folder it writes: a missing folder, a folder where a file is meant and the other way round,
  an empty name;
- KEY=VALUE items (--timing, --gain): malformed, unknown keys, NaN, out of range, and values that only the
  profile or the law can refuse (a timeout shorter than the period, a gain the law does not have).

Each must be answered with one line and exit code 2: never a traceback, never exit code 0, and the line
names what was wrong (the option, the value or the file). Most are refused while the command line is
parsed: those run in this process, through the parser `exhil.cli.main` uses. The few that only the
command itself can refuse (after its profile and law are known, before anything starts) run as
`python -m exhil.cli ...` in their own processes, in parallel.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from exhil.cli.commands import build_parser
from exhil_dev import uml          # the development tools (devtools/), which the test command installs

ROOT = Path(__file__).resolve().parent.parent
PORT = 47000 + (os.getpid() + 11) % 2000
OWN_BUS = f"udp_multicast:239.74.199.80:{PORT}"      # a group and port of this test's own (no answer)
FILE_KINDS = {"profile": ".toml", "scenario": ".toml", "gains": ".toml", "dbc": ".dbc", "zenoh-config": ".json5",
              "frame-log": ".log", "mcap": ".mcap"}
BY_DEST = {"profile": "profile", "scenario": "scenario", "gains": "gains", "dbc": "dbc", "zenoh_config": "zenoh-config"}


@dataclass
class Case:
    argv: list[str]
    names: list[str]                 # the line must contain one of these (the option, the value, the file)
    why: str
    parser: object = field(default=None, repr=False)    # parse in this process with it (None: exhil's)
    parse_argv: list[str] | None = None

    def label(self) -> str:
        return f"exhil {' '.join(a if a else repr(a) for a in self.argv)}   [{self.why}]"


# ---------------------------------------------------------------------------- hostile files
def _truncate_text(text: str) -> str:
    """Cut in the middle of a statement: at the middle line that holds a `=` (or any middle line), just
    before it, so that what remains ends in half a statement."""
    lines = text.splitlines(keepends=True)
    mid = len(lines) // 2
    for k in list(range(mid, len(lines))) + list(range(mid)):
        line = lines[k]
        for sep in ("=", ":", " "):
            at = line.find(sep, 2)
            if at > 1 and line.strip() and not line.lstrip().startswith(("#", "//")):
                return "".join(lines[:k]) + line[:at - 1]
    return text[: len(text) // 2]


class Files:
    """Hostile files of each kind, made once."""

    def __init__(self, root: Path):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.texts = {"profile": (ROOT / "profiles" / "bench.toml").read_text(),
                      "scenario": (ROOT / "scenarios" / "s1.toml").read_text(),
                      "gains": (ROOT / "gains" / "pid.toml").read_text(),
                      "dbc": (ROOT / "dbc" / "excavator.dbc").read_text(),
                      "zenoh-config": (ROOT / "zenoh" / "client.json5").read_text()}
        self.blf = self._blf()
        self.sample_log = self._log("sample.log", self._candump(), sidecar=True)
        self.sample_mcap = self._write("sample.mcap", b"\x89MCAP0\r\n" + bytes(64))

    def _write(self, name: str, data) -> Path:
        p = self.root / name
        (p.write_bytes if isinstance(data, bytes) else p.write_text)(data)
        return p

    def _candump(self) -> str:
        return "".join(f"({1000 + k * 0.001:.6f}) can0 {0x101 + k % 3:03X}#{'00' * 8}\n" for k in range(40))

    def _sidecar(self, path: Path) -> None:
        import json
        Path(str(path) + ".json").write_text(json.dumps({"profile": str(ROOT / "profiles" / "bench.toml"),
                                                         "timing": {}, "scenario": "s1", "controller": "pid",
                                                         "gains": "pid", "feedforward": "velocity"}))

    def _log(self, name: str, data, sidecar: bool) -> Path:
        p = self._write(name, data)
        if sidecar:
            self._sidecar(p)
        return p

    def _blf(self) -> bytes:
        import can
        path = self.root / "real.blf"
        with can.BLFWriter(str(path)) as w:
            for k in range(4000):
                w.on_message_received(can.Message(timestamp=1000 + k * 0.001, arbitration_id=0x100 + k % 7,
                                                  data=bytes([k & 0xFF] * 8), is_extended_id=False))
        return path.read_bytes()

    def unreadable(self, suffix: str) -> Path:
        p = self.root / f"unreadable{suffix}"
        if not p.exists() and not p.is_symlink():
            if os.geteuid() == 0:            # root reads any mode: a file whose read fails (EIO) instead
                p.symlink_to("/proc/self/mem")
            else:
                p.write_text("x = 1\n")
                p.chmod(0)
        return p

    def hostile(self, kind: str) -> dict[str, Path]:
        """name -> file, for a reader of `kind`."""
        suffix = FILE_KINDS[kind]
        out = {"missing": self.root / "no-such-folder" / f"missing{suffix}"}
        folder = self.root / f"a-folder{suffix}"
        folder.mkdir(exist_ok=True)
        out["a folder"] = folder
        out["unreadable"] = self.unreadable(suffix)
        binary = bytes(range(256)) * 8
        if kind == "frame-log":
            out["empty"] = self._log("empty.log", "", sidecar=True)
            out["no sidecar"] = self._log("nosidecar.log", self._candump(), sidecar=False)
            out["text where binary is expected"] = self._log("text.blf", self.texts["dbc"], sidecar=True)
            out["another format's file"] = self._log("dbc-as.log", self.texts["dbc"], sidecar=True)
            out["truncated"] = self._log("truncated.blf", self.blf[: len(self.blf) // 2], sidecar=True)
            out["binary noise"] = self._log("noise.log", binary, sidecar=True)
            return out
        if kind == "mcap":
            out["empty"] = self._write("empty.mcap", b"")
            out["text where binary is expected"] = self._write("text.mcap", self.texts["profile"])
            out["another format's file"] = self._write("blf-as.mcap", self.blf)
            out["truncated"] = self._write("truncated.mcap", b"\x89MCAP0\r\n" + bytes(20))
            return out
        other = {"profile": "scenario", "scenario": "profile", "gains": "scenario", "dbc": "profile",
                 "zenoh-config": "profile"}[kind]
        out["empty"] = self._write(f"empty-{kind}{suffix}", "")
        out["another format's file"] = self._write(f"{other}-as-{kind}{suffix}", self.texts[other])
        out["truncated"] = self._write(f"truncated-{kind}{suffix}", _truncate_text(self.texts[kind]))
        out["binary noise"] = self._write(f"noise-{kind}{suffix}", binary)
        if kind in ("profile", "scenario", "gains"):
            out["a DBC given as TOML"] = self._write(f"dbc-as-{kind}{suffix}", self.texts["dbc"])
        return out


# ---------------------------------------------------------------------------- walking the parser
def _subparsers(parser) -> dict:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def walk(parser, path=()):
    """(path, parser) for every parser of the tree; `exhil uml` is its own parser (devtools/exhil_dev/uml.py)."""
    yield path, parser
    for name, sub in _subparsers(parser).items():
        if path == () and name == "uml":
            yield ("uml",), uml.build_parser("exhil uml")
            continue
        yield from walk(sub, path + (name,))


def _kind(action) -> str | None:
    t = action.type
    return getattr(t, "reads", None) or (BY_DEST.get(action.dest) if t is None else None)


def _bounds(action):
    t = action.type
    if hasattr(t, "bounds"):
        return getattr(t, "kind", float), t.bounds
    if t in (int, float):
        return t, (None, None, False)
    return None, None


def _sample(action, files: Files) -> str:
    """A valid value for a required option or positional (the rest of the command line stays valid)."""
    if action.choices:
        return str(list(action.choices)[0])
    kind = _kind(action)
    if kind:
        return {"profile": "bench", "scenario": "s1", "gains": "pid", "dbc": str(ROOT / "dbc" / "excavator.dbc"),
                "zenoh-config": str(ROOT / "zenoh" / "client.json5"), "frame-log": str(files.sample_log),
                "mcap": str(files.sample_mcap)}[kind]
    writes = getattr(action.type, "writes", None)
    if writes:
        return str(files.root / ("out.json" if writes == "file" else "out-folder"))
    if getattr(action.type, "names", None) == "controller":
        return "pid"
    if getattr(action.type, "names", None) == "bus":
        return OWN_BUS
    kind_, b = _bounds(action)
    if b is not None:
        lo, hi, above = b
        if lo is not None and hi is not None:
            v = (lo + hi) / 2
        elif lo is not None:
            v = lo + 1
        else:
            v = 1 if hi is None else min(1, hi)
        return str(int(v) if kind_ is int else v)
    return "x"


def _base(path, parser, files: Files) -> tuple[list[str], dict]:
    """The command's path and its required arguments, each with a valid value (dest -> its argv slice)."""
    argv = list(path)
    where = {}
    for a in parser._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) or a.nargs == argparse.REMAINDER:
            continue
        if not a.option_strings and a.nargs not in ("?", "*"):
            where[a.dest] = (len(argv), 1)
            argv.append(_sample(a, files))
        elif a.option_strings and a.required:
            where[a.dest] = (len(argv), 2)
            argv += [a.option_strings[0], _sample(a, files)]
    return argv, where


def _with(base: list[str], where: dict, action, value: str) -> list[str]:
    """`base` with `value` for `action` (in place of its sample, or added)."""
    argv = list(base)
    if action.dest in where:
        at, n = where[action.dest]
        if n == 1:
            argv[at] = value
        else:
            argv[at + 1] = value
        return argv
    if action.option_strings:
        return argv + [action.option_strings[-1], value]
    return argv + [value]


def _number_values(kind, bounds) -> list[tuple[str, str]]:
    lo, hi, above = bounds
    out = [("abc", "not a number"), ("nan", "NaN"), ("inf", "infinity"), ("-inf", "minus infinity"),
           ("1e400", "an overflow")]
    if kind is int:
        out.append(("1.5", "a fraction for an integer"))
    if lo is not None:
        below = lo if above else (lo - 1 if kind is int else lo - max(abs(lo) * 0.01, 1e-3))
        out.append((f"{below:g}" if kind is float else str(int(below)), "just below its range"))
        if lo >= 0:
            out.append(("-1", "negative"))
    if hi is not None:
        huge = hi * 10 + 1
        out.append((f"{huge:g}" if kind is float else str(int(huge)), "above its range (huge)"))
    return out


TIMING_ITEMS = [("period", "KEY=VALUE without ="), ("bogus=1", "an unknown key"), ("period=abc", "not a number"),
                ("period=nan", "NaN"), ("period=1e-9", "a period of 1 ns"), ("period=-1", "negative"),
                ("period=1e400", "an overflow"), ("max_counter_delta=1.5", "a fraction for an integer"),
                ("max_counter_delta=99", "beyond the 4-bit counter"), ("overrun_streak=0", "zero"),
                ("sensor_timeout=1e9", "huge")]
TIMING_RELATIONAL = [("sensor_timeout=0.0005", "sensor_timeout shorter than the period"),
                     ("plant_lead=0.002", "plant_lead longer than the period")]
GAIN_ITEMS = [("lambda0", "NAME=VALUE without ="), ("stick.kp=1", "an unknown joint"), ("kp=abc", "not a number"),
              ("kp=nan", "NaN"), ("=1", "no name")]
GAIN_RELATIONAL = [("no_such_gain=1", "a gain the law does not have")]


def cases(files: Files) -> list[Case]:
    top = build_parser()
    out: list[Case] = []
    for path, parser in walk(top):
        own = path == ("uml",)
        use = parser if own else None

        def case(argv, names, why, needs_run=False):
            parse_argv = argv[1:] if own else argv
            out.append(Case(argv, names, why, parser=None if needs_run else (use or top), parse_argv=parse_argv))

        subs = _subparsers(parser)
        base, where = _base(path, parser, files)
        if subs:
            case(list(path) + ["no-such-command"], ["no-such-command"], "an unknown subcommand")
            if path:
                continue                      # a command's options are its subcommands'
        if path == ():
            for a in parser._actions:
                if a.choices and a.option_strings:
                    case([a.option_strings[0], "no-such-choice", "busload"], ["no-such-choice"], f"{a.dest}: not a choice")
            continue
        case(base + ["--no-such-option"], ["--no-such-option"], "an unknown option")
        for a in parser._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) or a.help == argparse.SUPPRESS:
                continue
            if a.nargs == argparse.REMAINDER:
                continue
            opt = a.option_strings[-1] if a.option_strings else a.dest
            names = [opt] + ([a.metavar] if isinstance(a.metavar, str) else [])
            if a.option_strings and a.nargs == 0:                            # a flag
                case(base + [f"{a.option_strings[-1]}=yes"], [a.option_strings[-1]], "a flag given a value")
                continue
            if a.choices:
                case(_with(base, where, a, "no-such-choice"), ["no-such-choice"], f"{opt}: not a choice")
                continue
            kind = _kind(a)
            if kind:
                for why, f in files.hostile(kind).items():
                    case(_with(base, where, a, str(f)), names + [f.name, str(f)], f"{opt}: {why}",
                         needs_run=getattr(a.type, "reads", None) is None)
                continue
            writes = getattr(a.type, "writes", None)
            if writes:
                wrong = [(str(files.root / "no-such-folder" / "out.json"), "a missing folder"), ("", "an empty name")]
                wrong.append((str(files.root / "a-folder.toml"), "a folder for a file") if writes == "file" else
                             (str(files.sample_log), "a file for a folder"))
                for value, why in wrong:
                    case(_with(base, where, a, value), names + ([Path(value).name] if value else []), f"{opt}: {why}")
                continue
            if getattr(a.type, "names", None) in ("controller", "bus"):
                for value, why in (("no-such-name", "an unknown name"), ("", "an empty name")):
                    case(_with(base, where, a, value), names + ([value] if value else []), f"{opt}: {why}")
                continue
            hostile = getattr(a.type, "hostile", None)      # a type that names what it refuses
            if hostile:
                for value, why in hostile:
                    case(_with(base, where, a, value), names + [value], f"{opt}: {why}")
                continue
            tkind = getattr(a.type, "kind", None)
            if tkind in ("timing", "gain"):
                items = TIMING_ITEMS if tkind == "timing" else GAIN_ITEMS
                later = TIMING_RELATIONAL if tkind == "timing" else GAIN_RELATIONAL
                for value, why in items:
                    case(_with(base, where, a, value), names + [value], f"{opt}: {why}")
                # refused once the profile (or the law) is known, before anything starts: on a bus that
                # crosses processes (a node command refuses the embedded bus first, for another reason)
                with_bus = list(base) + (["--bus", OWN_BUS] if any("--bus" in x.option_strings for x in parser._actions) else [])
                for value, why in later:
                    case(_with(with_bus, where, a, value), names + [value.split("=")[0]], f"{opt}: {why}", needs_run=True)
                continue
            kind_, bounds = _bounds(a)
            if bounds is not None:
                for value, why in _number_values(kind_, bounds):
                    case(_with(base, where, a, value), names + [value], f"{opt}: {why}")
    return out


# ---------------------------------------------------------------------------- the verdicts
def _verdict(code: int | None, text: str, case: Case) -> str | None:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if "Traceback" in text:
        return f"{case.label()}: a traceback:\n{text[-1500:]}"
    if code != 2:
        return f"{case.label()}: exit code {code} (not 2): {text[-400:]!r}"
    if len(lines) != 1:
        return f"{case.label()}: {len(lines)} lines instead of one:\n{text[-1500:]}"
    if not any(n and n in lines[0] for n in case.names):
        return f"{case.label()}: the line names none of {case.names}: {lines[0]!r}"
    return None


def _in_process(case: Case) -> tuple[bool, str | None]:
    """(answered here, verdict): parse the command line as exhil does; one the parser takes goes on to
    its own process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            case.parser.parse_args(case.parse_argv)
        except SystemExit as exc:
            return True, _verdict(exc.code, err.getvalue(), case)
    return False, None


def _in_its_own_process(case: Case) -> str | None:
    env = dict(os.environ, PYTHONWARNINGS="ignore", EXHIL_TELEMETRY="0")
    p = subprocess.Popen([sys.executable, "-m", "exhil.cli", *case.argv], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        return f"{case.label()}: no answer within 60 s (it ran instead of refusing)"
    return _verdict(p.returncode, out + err, case)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli-surface")
    yield Files(root)
    shutil.rmtree(root, ignore_errors=True)


def test_the_generator_reaches_every_command_and_its_options(files):
    """Not a hand list: every subcommand of the parser is walked, and each of its options that says what it
    takes gets cases."""
    all_cases = cases(files)
    commands = {p for p, _ in walk(build_parser())}
    tried = {tuple(c.argv[:len(p)]) for c in all_cases for p in commands if c.argv[:len(p)] == list(p)}
    assert commands <= tried | {()}, sorted(commands - tried)
    for must in (["run", "--profile"], ["run", "--timing"], ["busload", "--dbc"], ["replay"], ["report"],
                 ["compare", "--plots"], ["tune", "--seed"], ["canopen", "devices", "--positions"]):
        assert any(c.argv[:len(must)] == must or (c.argv[0] == must[0] and must[-1] in c.argv) for c in all_cases), must
    assert len(all_cases) > 500


@pytest.mark.beside_vcan          # answers, not timings: the vcan session's load beside it changes nothing
def test_every_command_refuses_hostile_input_in_one_line_with_exit_2(files):
    t0 = time.perf_counter()
    all_cases = cases(files)
    failures, later = [], []
    for case in all_cases:
        if case.parser is None:
            later.append(case)
            continue
        answered, verdict = _in_process(case)
        if not answered:
            later.append(case)
        elif verdict:
            failures.append(verdict)
    t_parse = time.perf_counter() - t0
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        failures += [v for v in pool.map(_in_its_own_process, later) if v]
    took = time.perf_counter() - t0
    print(f"\n{len(all_cases)} cases: {len(all_cases) - len(later)} refused while parsing ({t_parse:.1f} s), "
          f"{len(later)} in their own processes; {took:.1f} s in all")
    assert not failures, f"{len(failures)} of {len(all_cases)} cases:\n\n" + "\n\n".join(failures)
