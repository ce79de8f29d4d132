"""Every command of the README, given bad arguments, answers in one line with a non-zero exit code.

Unknown names, missing files, malformed values, a bus that is not there: each is the user's mistake,
and the answer is one line that says what is wrong (exhil/cli/commands.py turns the project's UserError and the
errors of python-can, cantools and TOML into it), never a traceback. Each case runs `exhil` as a user
would, in its own process.
"""

from __future__ import annotations

import concurrent.futures
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from exhil_lib.busio import socketcan_available

ROOT = Path(__file__).resolve().parent.parent
# a multicast group nobody speaks on. Its port is this run's own: Linux delivers a datagram to every
# socket bound to its port that joined any group (IP_MULTICAST_ALL), so a port that another run's ECU
# uses on another group would answer
ABSENT_GROUP = f"udp_multicast:239.74.199.77:{47000 + os.getpid() % 2000}"

# (command line, text the one line must contain)
CASES = [
    (["run", "--scenario", "s9"], "no scenario 's9'"),
    (["run", "--scenario", "/nonexistent/s1.toml"], "no scenario file"),
    (["run", "--controller", "foo"], "unknown controller 'foo'"),
    (["run", "--gains", "nonexist"], "no gain set 'nonexist'"),
    (["run", "--profile", "nope"], "no profile 'nope'"),
    (["run", "--bus", "nonsense:x"], "nonsense"),
    (["run", "--timing", "bogus=1"], "--timing 'bogus=1'"),
    (["run", "--timing", "sensor_timeout=abc"], "is not a number"),
    (["run", "--timing", "sensor_timeout=-1"], "must be positive"),
    (["run", "--gain", "lambda0=abc"], "is not a number"),
    (["run", "--gain", "lambda0"], "--gain 'lambda0'"),
    (["run", "--mode", "fast"], "invalid choice"),
    (["run", "--feedforward", "model"], "invalid choice"),
    (["plant", "--scenario", "s9"], "no scenario 's9'"),
    # issue 21: a period that would allocate a whole cycle of 1 ns ticks, a timeout no sensor can meet,
    # a preflight (or any node) alone on the embedded bus, which lives inside one process
    (["run", "--timing", "period=1e-9"], "period=1e-9: must be within 0.0001 .. 1"),
    (["run", "--timing", "sensor_timeout=0.0005"], "sensor_timeout = 0.0005 s is shorter than the period"),
    (["run", "--timing", "max_counter_delta=1.5"], "is not an integer"),
    (["run", "--gain", "no_such_gain=1"], "unknown gain(s) ['no_such_gain']"),
    (["preflight"], "lives inside one process"),
    (["gateway", "--listen-only"], "lives inside one process"),
    (["ecu", "status"], "lives inside one process"),
    (["jog", "--joint", "arm", "--command", "0.05"], "lives inside one process"),
    (["run", "--json", "/nonexistent-dir/r.json"], "no folder '/nonexistent-dir'"),
    (["compare", "--controllers", "fo-astsmc,nope"], "unknown controller 'nope'"),
    (["plant", "--fault", "bogus:arm@1"], "unknown fault kind 'bogus'"),
    (["plant", "--fault", "frozen:stick@1"], "unknown joint 'stick'"),
    (["plant", "--bus", "nonsense:x"], "nonsense"),
    (["ecu", "run", "--profile", "nope"], "no profile 'nope'"),
    (["ecu", "run", "--mute", "soon"], "--mute"),
    (["ecu", "frobnicate"], "invalid choice"),
    (["ecu", "estop", "--bus", ABSENT_GROUP, "--timeout", "0.3"], "no answer to ESTOP"),
    (["ecu", "status", "--bus", ABSENT_GROUP, "--timeout", "0.3"], "no ECU_STATUS"),
    (["gateway", "--controller", "foo"], "unknown controller 'foo'"),
    (["gateway", "--profile", "nope"], "no profile 'nope'"),
    (["gateway", "--bus", "nonsense:x"], "nonsense"),
    (["busload", "--bitrate", "0"], "'0' must be above zero"),
    (["busload", "--bitrate", "fast"], "'fast' is not an integer"),
    (["busload", "--dbc", "/nonexistent.dbc"], "no DBC file"),
    (["busload", "--profile", "nope"], "no profile 'nope'"),
    (["benchmark", "--profile", "nope"], "no profile 'nope'"),
    (["benchmark", "--bus", "nonsense:x"], "nonsense"),
    (["compare", "--profile", "nope"], "no profile 'nope'"),
    (["compare", "--workers", "0"], "'0' must be above zero"),
    (["tune", "--controller", "foo"], "unknown controller 'foo'"),
    (["tune", "--controller", "pid", "--budget", "0"], "budget"),
    (["faults", "--profile", "nope"], "no profile 'nope'"),
    (["faults", "--only", "no such fault"], "no fault case matches"),
    (["replay", "/nonexistent.log"], "no log file"),
    (["preflight", "--profile", "nope"], "no profile 'nope'"),
    (["preflight", "--bus", "nonsense:x"], "nonsense"),
    (["jog", "--joint", "stick", "--command", "0.05"], "invalid choice"),
    (["jog", "--joint", "arm", "--command", "much"], "is not a number"),
    (["jog", "--joint", "arm", "--command", "0.05", "--profile", "nope"], "no profile 'nope'"),
    (["report", "/nonexistent.mcap"], "/nonexistent.mcap"),
    (["record", "/nonexistent-dir/x.mcap", "--max-time", "0.1"], "/nonexistent-dir"),
    (["monitor", "--rate", "0"], "'0' must be above zero"),
    (["nosuchcommand"], "invalid choice"),
]
if not socketcan_available("vcan0"):
    CASES.append((["run", "--bus", "socketcan:vcan0"], "exhil uml"))


def _exhil(argv: list[str]) -> subprocess.CompletedProcess:
    """`exhil ARGV` in its own process group: a command that runs instead of refusing is stopped, with
    whatever it started."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    p = subprocess.Popen([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _verdict(argv, expect) -> str | None:
    try:
        r = _exhil(argv)
    except subprocess.TimeoutExpired as exc:
        return f"exhil {' '.join(argv)}: no answer within {exc.timeout} s (it ran instead of refusing)"
    out = (r.stdout + r.stderr).strip()
    lines = [ln for ln in out.splitlines() if ln.strip()]
    cmd = "exhil " + " ".join(argv)
    if "Traceback" in out:
        return f"{cmd}: a traceback:\n{out[-1500:]}"
    if r.returncode == 0:
        return f"{cmd}: exit code 0 ({out[-300:]!r})"
    if len(lines) != 1:
        return f"{cmd}: {len(lines)} lines instead of one:\n{out[-1500:]}"
    if expect not in lines[0]:
        return f"{cmd}: the line does not say {expect!r}: {lines[0]!r}"
    return None


def test_every_command_answers_bad_arguments_in_one_line_without_a_traceback():
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        verdicts = list(pool.map(lambda case: _verdict(*case), CASES))
    failures = [v for v in verdicts if v is not None]
    assert not failures, f"{len(failures)} of {len(CASES)} cases:\n\n" + "\n\n".join(failures)


def test_a_real_bug_still_shows_its_traceback():
    """The one-line answer is for the user's mistakes only: an error that is not one keeps its traceback
    (here a TypeError from inside a command, which no user input can cause)."""
    code = ("import sys, exhil.cli.commands as c; c.cmd_busload = lambda args: (_ for _ in ()).throw(TypeError('a bug')); "
            "sys.exit(c.main(['busload']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" in r.stderr and "TypeError: a bug" in r.stderr


@pytest.mark.parametrize("argv", [["run", "--help"], ["ecu", "--help"]])
def test_help_still_prints_the_usage(argv):
    r = _exhil(argv)
    assert r.returncode == 0 and "usage: exhil" in r.stdout


def test_busload_says_when_a_layout_cannot_run_at_the_bitrate():
    """The J1939 example needs 151 % of a 500 kbit/s bus: the table, then the verdict, and a failure."""
    r = _exhil(["busload", "--profile", "foreign-j1939", "--bitrate", "500000"])
    last = r.stdout.strip().splitlines()[-1]
    assert r.returncode == 1 and "cannot run at 500000 bit/s" in last and "151.4 %" in last
    ok = _exhil(["busload", "--profile", "foreign-j1939", "--bitrate", "1000000"])
    assert ok.returncode == 0 and "cannot run" not in ok.stdout and ok.stdout.strip().endswith("%")


def test_a_sigterm_that_lands_in_a_finalizer_stops_the_node_without_a_traceback():
    """A node stopped while it starts: the SIGTERM may land in a finalizer (llvmlite's, once in CI), where
    Python swallows the KeyboardInterrupt (and printed it, with a traceback). The stop flag is set, and
    nothing is printed; an error that is not the stop still is."""
    code = ("import os, signal\n"
            "from exhil.cli.common import _stop_flag\n"
            "flag = _stop_flag()\n"
            "class Finalized:\n"
            "    def __del__(self):\n"
            "        os.kill(os.getpid(), signal.SIGTERM)   # handled in here, at the next bytecode\n"
            "        for _ in range(10000):\n"
            "            pass\n"
            "f = Finalized()\n"
            "del f\n"
            "print('stop flag', flag[0])\n"
            "class Broken:\n"
            "    def __del__(self):\n"
            "        raise ValueError('a bug in a finalizer')\n"
            "b = Broken()\n"
            "del b\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "stop flag True"
    assert "KeyboardInterrupt" not in r.stderr
    assert "ValueError: a bug in a finalizer" in r.stderr


@pytest.mark.parametrize("table, said", [
    ("[calibration.arm]\nsign = 3", "[calibration.arm]: sign = 3 must be 1 or -1"),
    ("[valves.boom]\nsign = 0", "[valves.boom]: sign = 0 must be 1 or -1"),
    ("[timing]\nmax_counter_delta = 1.5", "[timing]: max_counter_delta = 1.5 must be a whole number from 1 to 15"),
    ("[timing]\nsensor_timeout = 0.0005", "sensor_timeout = 0.0005 s is shorter than the period"),
    ("[timing]\nperiod = 1e-9", "period = 1e-09 s must be within 0.0001 .. 1 s"),
    ("[timing]\nsensor_timout = 0.01", "[timing]: unknown key 'sensor_timout'"),
    ("[valves.arm]\ndeadband = 0.7", "deadband = 0.7 must be within 0 .. 0.5"),
])
def test_a_profile_value_out_of_its_bounds_is_one_line(tmp_path, table, said):
    """Issue 21: a profile's `sign = 3` or `max_counter_delta = 1.5` was taken silently (the command line
    refused 1.5). The profile's own values are checked as --timing's are: one line, exit 2."""
    import contextlib
    import io
    from exhil.cli.commands import build_parser
    path = tmp_path / "bad.toml"
    path.write_text(f'extends = "bench"\nname = "bad"\n{table}\n')
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_:   # refused while parsing
        build_parser().parse_args(["run", "--profile", str(path)])
    out = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert exit_.value.code == 2 and len(out) == 1 and said in out[0], out


@pytest.mark.parametrize("content, said", [
    ('{ mode: "peer", bogus', "not a Zenoh configuration"),
    ('{ mode: "nonsense" }', "unknown variant `nonsense`"),
])
def test_a_broken_zenoh_configuration_is_one_line_before_the_run(tmp_path, content, said):
    """Issue 21: a broken --zenoh-config printed a traceback, then the run went on without telemetry and
    exited 0. Now: one line, exit 2, and no run (no header)."""
    path = tmp_path / "broken.json5"
    path.write_text(content)
    r = _exhil(["run", "--telemetry", "--zenoh-config", str(path)])
    out = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(out) == 1 and said in out[0] and "exhil run: scenario" not in r.stdout, out


def test_a_zenoh_endpoint_zenoh_refuses_is_one_line_before_the_run():
    r = _exhil(["run", "--telemetry", "--connect", "garbage"])
    out = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(out) == 1 and "Endpoints must be of the form" in out[0], out


def test_tune_on_a_law_without_a_search_space_is_one_line():
    """Issue 21: a law added without SEARCH_SPACE (docs/controllers.md) ended `exhil tune` in a traceback,
    exit 1. The law here is registered the way a new module registers one."""
    code = ("import sys, numpy as np\n"
            "from gateway.controllers.base import Controller, register\n"
            "@register('no-search-space')\n"
            "class NoSearch(Controller):\n"
            "    def reset(self, error0): pass\n"
            "    def update(self, error): return np.zeros(3)\n"
            "import exhil.cli\n"
            "sys.exit(exhil.cli.main(['tune', '--controller', 'no-search-space', '--budget', '4']))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(out) == 1 and "declares no SEARCH_SPACE" in out[0], out


def test_a_lone_plant_that_stalls_in_lockstep_ends_with_one_line():
    """Issue 21: `exhil plant` alone in lockstep waited for a gateway, then ended in LockstepStalled."""
    r = _exhil(["plant", "--bus", ABSENT_GROUP, "--stall-timeout", "1"])
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr
    assert lines[0].startswith("plant on ") and len(lines) == 2, lines
    assert "lockstep stalled: no valve command from the gateway" in lines[1] and "is `exhil gateway`" in lines[1]


def test_a_ctrl_c_that_lands_in_a_finalizer_still_stops_the_node_as_ctrl_c():
    """A Ctrl-C swallowed by a finalizer (what made a gateway stopped with Ctrl-C on a loaded host run its
    whole cycle and exit 0): the stop flag is set and says it was Ctrl-C, and nothing is printed."""
    code = ("import os, signal\n"
            "from exhil.cli.common import _stop_flag\n"
            "flag = _stop_flag()\n"
            "class Finalized:\n"
            "    def __del__(self):\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "        for _ in range(10000):\n"
            "            pass\n"
            "f = Finalized()\n"
            "del f\n"
            "print('stop', flag[0], 'ctrl-c', flag[1])\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "stop True ctrl-c True", (r.stdout, r.stderr)
    assert "KeyboardInterrupt" not in r.stderr
