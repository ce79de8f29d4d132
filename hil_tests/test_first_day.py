"""What a newcomer meets on the first day (issue 21): the first run, what the output says, figures that
say when they cannot be trusted, and commands that end in a clear sentence.

Each test runs the command a user runs, in its own process, on a bus of its own.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PORT = 47000 + (os.getpid() + 23) % 2000
RELAXED = ["--timing", "sensor_timeout=5", "--timing", "valve_timeout=5", "--timing", "heartbeat_timeout=5",
           "--timing", "overrun_streak=1000000", "--timing", "max_counter_delta=15"]


def _env(**extra) -> dict:
    return dict(os.environ, PYTHONWARNINGS="ignore", EXHIL_TELEMETRY="0", **extra)


def _exhil(*argv, timeout=300, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=_env(**env))


def _spawn(log: Path, *argv) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, stdout=open(log, "w"),
                            stderr=subprocess.STDOUT, env=_env(), start_new_session=True)


def _stop(*procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture(scope="module")
def short_s1(tmp_path_factory) -> str:
    from exhil.studies.tune import short_scenario
    return short_scenario("s1", 2.6, tmp_path_factory.mktemp("scenario"))


# ---------------------------------------------------------------------------- the first run
@pytest.mark.slow
@pytest.mark.beside_vcan          # lockstep, judged by what it prints: the vcan session's load changes nothing
def test_the_first_run_says_it_compiles_and_names_its_profile_and_bus(tmp_path, short_s1):
    """An empty numba cache: the first `exhil run` says it compiles (it printed nothing for 30-96 s), and
    how long it took; the next run, on the same cache, says nothing of it. The header names the profile
    and the bus it really uses; the lockstep summary says there is no deadline (no "overruns")."""
    cache = tmp_path / "numba-cache"
    first = _exhil("run", "--scenario", short_s1, NUMBA_CACHE_DIR=str(cache))
    assert first.returncode == 0, first.stderr[-2000:]
    lines = first.stdout.splitlines()
    assert lines[0] == ("exhil run: scenario " + short_s1 + ", controller fo-astsmc, lockstep, profile bench, "
                        "bus embedded:exhil (the profile's)"), lines[0]
    assert lines[1].startswith("compiling the plant model (first run only"), lines[:3]
    took = next(ln for ln in lines if ln.startswith("compiled in "))
    assert re.match(r"compiled in \d+ s; later runs load it from numba's cache", took), took
    loop = next(ln for ln in lines if ln.startswith("loop: "))
    assert "lockstep: no deadline" in loop and "overruns" not in loop, loop
    second = _exhil("run", "--scenario", short_s1, NUMBA_CACHE_DIR=str(cache))
    assert second.returncode == 0 and "compiling" not in second.stdout, second.stdout


def test_the_help_names_the_bus_the_run_really_uses():
    r = _exhil("run", "--help")
    assert "embedded:exhil" in " ".join(r.stdout.split()) and "python-can virtual" not in r.stdout


def test_the_readme_quick_start_installs_the_tests_in_a_virtual_environment():
    """The pytest examples need the test dependencies: the quick start says `.[test]` and a venv, and its
    first-run figure is the measured one (docs say where numba caches)."""
    readme = (ROOT / "README.md").read_text()
    quick = readme[readme.index("## Quick start"):readme.index("## Running it")]
    assert "python3 -m venv" in quick and "pip install -e '.[test]'" in quick
    assert "compiling the plant model" in quick and "about 10 s" not in quick
    assert "`virtual:NAME`: the default" not in readme
    dev = (ROOT / "DEVELOPERS.md").read_text()
    assert "python3 -m venv" in dev and "pip install -e '.[test]'" in dev



def test_the_docs_point_to_nothing_outside_the_repository():
    """A user's clone has only the repository: a doc that names a file of the developers' machine (the
    paper's notes under /work/shared) or links a path above the repository is a dead end."""
    outside = re.compile(r"/work/|\]\(\.\./\.\./|\]\(/(?!/)")
    found = []
    for doc in [ROOT / "README.md", ROOT / "DEVELOPERS.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            if outside.search(line):
                found.append(f"{doc.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not found, "\n".join(found)

# ---------------------------------------------------------------------------- figures that cannot be trusted
def test_the_validity_rule():
    from exhil.running.run_result import validity
    loop = {"ticks": 17471, "overruns": 4436, "skipped_deadlines": 4600}
    ok, why = validity({"mode": "realtime", "loop": loop, "speed_x_realtime": 0.6}, 0.001)
    assert not ok and "4436 of 17471 ticks overran their deadline (25.4 %)" in why[0]
    assert any("0.60x real time" in w for w in why) and why[-1] == "limit 1 % of the ticks"
    good = {"ticks": 22101, "overruns": 6, "skipped_deadlines": 6}
    assert validity({"mode": "realtime", "loop": good, "speed_x_realtime": 1.0}, 0.001) == (True, [])
    # lockstep has no deadline: whatever its counters, its figures are the controller's
    assert validity({"mode": "lockstep", "loop": loop, "speed_x_realtime": 0.6}, 0.001) == (True, [])


@pytest.mark.slow
def test_a_real_time_run_that_falls_behind_is_marked_not_valid(tmp_path, short_s1):
    """A real-time run whose process was stopped for 1.5 s of a 2.7 s cycle (what a loaded computer does
    to it, made certain): its table says NOT VALID and why, its JSON `valid: false` with the reasons, and
    --strict makes the exit status 1. (Figures that pass the rule: test_the_validity_rule.)"""
    out = tmp_path / "rt.json"
    p = subprocess.Popen([sys.executable, "-m", "exhil.cli", "run", "--mode", "realtime", "--scenario", short_s1,
                          *RELAXED, "--json", str(out), "--strict"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=_env())
    header = p.stdout.readline()
    assert header.startswith("exhil run: scenario"), header
    time.sleep(1.5)                           # the nodes built, the loop running (its cycle: 2.7 s)
    p.send_signal(signal.SIGSTOP)
    time.sleep(1.5)
    p.send_signal(signal.SIGCONT)
    rest, err = p.communicate(timeout=120)
    assert p.returncode == 1, (rest, err)
    assert "--strict: the result is not valid" in err, err
    assert "NOT VALID: " in rest and "deadlines were skipped" in rest, rest
    result = json.loads(out.read_text())
    assert result["completed"] is True and result["valid"] is False
    assert any("deadlines were skipped" in w for w in result["invalid_because"]), result["invalid_because"]


@pytest.mark.slow
def test_preflight_warns_on_a_sensor_rate_and_an_ecu_age_out_of_the_profile_s_bounds(tmp_path):
    """Sensors every 1.7 ms against the DBC's 1 ms and an ECU heard every 90 ms against its 10 ms passed
    every check: now each is a WARN (the pre-flight still passes: nothing is missing)."""
    bus = f"udp_multicast:239.74.199.81:{PORT}"
    plant = _spawn(tmp_path / "plant.log", "plant", "--bus", bus, "--mode", "realtime", "--timing", "period=0.0017",
                   "--timing", "plant_lead=0", "--timing", "sensor_timeout=1", "--timing", "valve_timeout=1")
    ecu = _spawn(tmp_path / "ecu.log", "ecu", "run", "--bus", bus, "--mode", "realtime", "--timing", "period=0.09",
                 "--timing", "heartbeat_timeout=1", "--timing", "sensor_timeout=1", "--timing", "valve_timeout=1",
                 "--timing", "plant_lead=0", "--timing", "wake_early=0")
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            r = _exhil("preflight", "--bus", bus, "--duration", "1.5", timeout=120)
            if "no valid position frame" not in r.stdout and "no ECU heartbeat" not in r.stdout:
                break
            time.sleep(1.0)                   # the nodes still starting
    finally:
        _stop(plant, ecu)
    lines = r.stdout.splitlines()
    assert r.returncode == 0, r.stdout + r.stderr
    for joint in ("boom", "arm", "bucket"):
        line = next(ln for ln in lines if ln.split()[1:3] == [joint, "sensor"])
        assert line.startswith("WARN") and "slower than the profile's cycle of 1 ms" in line, line
    ecu_line = next(ln for ln in lines if ln.split()[1:2] == ["ECU"])
    assert ecu_line.startswith("WARN") and "against its cycle of 10 ms" in ecu_line, ecu_line
    assert lines[-1].startswith("pre-flight: all checks passed, 4 warnings"), lines[-1]


# ---------------------------------------------------------------------------- clear endings
def _children(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of the processes whose command line holds `marker`."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd and int(d.name) != os.getpid() and "-m exhil.cli benchmark" not in cmd:
                out.append((int(d.name), cmd))
    return out


@pytest.mark.slow
def test_a_bench_repetition_that_cannot_finish_is_reported_and_the_others_still_are(tmp_path, short_s1):
    """Issue 21: `exhil benchmark` ended in a TypeError after a fault latched in a repetition, and in a
    FileNotFoundError when its listener left no .npz. Here the listener of repetition 1 is killed (its
    latency is not measured, the rest is), and the plant of repetition 2 (the gateway latches
    SENSOR_TIMEOUT: that repetition did not finish); both are reported, the figures come from what was
    measured, tracking is a table. (Its real-time figures on a loaded host are marked NOT VALID, and
    that is said, not hidden.)"""
    bus = f"udp_multicast:239.74.199.82:{PORT}"
    out = tmp_path / "bench.json"
    p = subprocess.Popen([sys.executable, "-m", "exhil.cli", "benchmark", "--repeat", "2", "--duration", "2", "--bus", bus,
                          "--scenario", short_s1, "--json", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=_env())
    seen, killed = [], []

    def reader():
        for line in p.stdout:
            seen.append(line)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        end = time.monotonic() + 400
        while p.poll() is None and time.monotonic() < end:
            text = "".join(seen)
            if "repetition 1/2" in text and "listener" not in killed:
                found = [pid for pid, cmd in _children("--listen " + bus)]
                if found:
                    time.sleep(2.0)
                    for pid in found:
                        os.kill(pid, signal.SIGKILL)
                    killed.append("listener")
            if "repetition 2/2" in text and "plant" not in killed:
                found = [pid for pid, cmd in _children(bus) if " plant " in cmd]
                if found:
                    time.sleep(5.0)           # the floor (1 s), the least tick (3 s), then the gateway's run
                    for pid in found:
                        os.kill(pid, signal.SIGKILL)
                    killed.append("plant")
            time.sleep(0.2)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    th.join(10)
    text = "".join(seen)
    assert killed == ["listener", "plant"], (killed, text[-3000:])
    assert "Traceback" not in text, text[-3000:]
    assert p.returncode == 0, text[-3000:]
    assert "sensor to valve on the bus: not measured: the listener process ended" in text, text
    # the plant gone: the gateway latches SENSOR_TIMEOUT, or the run finds its peer process dead first
    assert re.search(r"repetition 2/2 did not finish: .*(SENSOR_TIMEOUT|the plant process exited)", text), text
    assert "tracking in real time:" in text and "cylinder     RMSE (mm)   MAXE (mm)" in text, text
    assert "{'rmse_mm'" not in text
    data = json.loads(out.read_text())
    assert [r["completed"] for r in data["repetitions"]] == [True, False]
    assert data["unfinished_repetitions"] == [2] and data["repetitions"][0]["latency_us"] is None


def _jog_bench(tmp_path, bus: str, plant: bool = True) -> list:
    relaxed = ["--mode", "realtime", "--timing", "sensor_timeout=0.25", "--timing", "valve_timeout=0.1",
               "--timing", "heartbeat_timeout=0.3", "--timing", "overrun_streak=1000", "--timing", "max_counter_delta=15"]
    procs = [_spawn(tmp_path / "ecu.log", "ecu", "run", "--bus", bus, *relaxed)]
    if plant:
        procs.append(_spawn(tmp_path / "plant.log", "plant", "--bus", bus, *relaxed))
    return procs, relaxed


@pytest.mark.slow
def test_a_jog_waits_for_auto_with_a_prompt_then_says_what_moved(tmp_path):
    """docs/hardware.md and the jog agree: the jog starts, says it waits for AUTO and how to give it; the
    ECU switched to AUTO from a second terminal, it jogs, then prints how far the cylinder moved and why
    the command on the bus is not the one asked for (the dead-band compensation)."""
    bus = f"udp_multicast:239.74.199.83:{PORT}"
    procs, relaxed = _jog_bench(tmp_path, bus)
    try:
        jog = subprocess.Popen([sys.executable, "-m", "exhil.cli", "jog", "--bus", bus, *relaxed, "--joint", "arm",
                                "--command", "0.05", "--duration", "0.5"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env=_env())
        prompt = jog.stdout.readline()
        assert "waiting up to 30 s for the ECU's enable (AUTO)" in prompt and f"exhil ecu auto --bus {bus}" in prompt
        for _ in range(40):                   # the ECU accepts AUTO once it hears this gateway
            auto = _exhil("ecu", "auto", "--bus", bus, "--timeout", "1")
            if auto.returncode == 0:
                break
            time.sleep(0.5)
        out, _ = jog.communicate(timeout=120)
    finally:
        _stop(*procs)
    assert auto.returncode == 0, auto.stdout
    assert jog.returncode == 0 and "Traceback" not in out, out
    summary = re.search(r"jog arm at \+0\.050 stopped: 0\.50 s elapsed; it drove 0\.\d+ s and the arm cylinder "
                        r"moved ([+-]\d+\.\d+) mm", out)
    assert summary and float(summary.group(1)) > 0.3, out            # +command extends
    assert "on the bus the command was +0.060, not +0.050: the valve stage adds its dead-band compensation" in out


@pytest.mark.slow
def test_a_fault_latched_while_a_jog_waits_ends_it_at_once_with_a_hint(tmp_path):
    """Issue 21: a fault that latched made the jog wait its whole 30 s, then say 'no ECU enable (AUTO), or
    a fault'. Here the plant stops (SIGSTOP) while the jog waits: SENSOR_TIMEOUT latches, and the jog ends
    within seconds, naming the fault and what to do."""
    bus = f"udp_multicast:239.74.199.84:{PORT}"
    procs, relaxed = _jog_bench(tmp_path, bus)
    try:
        jog = subprocess.Popen([sys.executable, "-m", "exhil.cli", "jog", "--bus", bus, *relaxed, "--joint", "boom",
                                "--command", "0.05"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, env=_env())
        jog.stdout.readline()                 # the prompt: the gateway is running
        time.sleep(3.0)                       # it hears the sensors
        os.killpg(procs[1].pid, signal.SIGSTOP)
        t0 = time.monotonic()
        out, _ = jog.communicate(timeout=120)
        took = time.monotonic() - t0
        os.killpg(procs[1].pid, signal.SIGCONT)
    finally:
        _stop(*procs)
    assert jog.returncode == 1 and "Traceback" not in out, out
    assert took < 10.0, (took, out)
    assert "jog stopped: fault SENSOR_TIMEOUT latched" in out and "exhil ecu reset --bus" in out, out
    assert "no ECU enable" not in out


@pytest.mark.slow
def test_monitor_shows_the_gateway_s_end_and_its_events_in_time_order(tmp_path, short_s1):
    """Issue 21: after a run the monitor still showed "ACTIVE ... valves DRIVEN" beside "gateway ended",
    and its events out of order. Its last snapshot, after the run ended, says ENDED with the valves
    neutral, and lists the events by their time."""
    from exhil.telemetry.config import free_tcp_port
    rendezvous = f"tcp/127.0.0.1:{free_tcp_port()}"
    mon = subprocess.Popen([sys.executable, "-m", "exhil.cli", "monitor", "--zenoh-rendezvous", rendezvous,
                            "--frames", "80", "--rate", "10", "--timeout", "120"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=_env())
    time.sleep(2.0)
    run = _exhil("run", "--scenario", short_s1, "--telemetry", "--zenoh-rendezvous", rendezvous)
    out, err = mon.communicate(timeout=180)
    assert run.returncode == 0, run.stderr[-2000:]
    assert mon.returncode == 0, err[-2000:]
    last = out.split("-" * 40)[-1]
    gateway = next(ln for ln in last.splitlines() if ln.startswith("gateway:"))
    assert gateway.startswith("gateway: ENDED") and "cycle done" in gateway and gateway.endswith("valves neutral"), gateway
    assert "DRIVEN" not in last
    events = last[last.index("events:"):].splitlines()[1:]
    times = [float(ln.split()[0]) for ln in events if ln.split() and ln.split()[0] != "-"]
    assert len(times) >= 3 and times == sorted(times), events


def _guide_commands(section: str) -> list[list[str]]:
    """The `exhil ...` lines of the first bash block under `section` of docs/bench-in-three-terminals.md."""
    import shlex
    text = (ROOT / "docs" / "bench-in-three-terminals.md").read_text()
    block = text[text.index(section):].split("```bash", 1)[1].split("```", 1)[0]
    return [shlex.split(ln)[1:] for ln in block.splitlines() if ln.startswith("exhil ")]


@pytest.mark.slow
@pytest.mark.beside_vcan          # lockstep: the same numbers however loaded the host
def test_the_three_terminal_guide_runs_as_written_and_gives_exhil_run_s_numbers(tmp_path, short_s1):
    """docs/bench-in-three-terminals.md, lockstep: its three commands (plant, ECU, gateway), in its order,
    on a bus of this test's own and a short cycle, give the gateway's table, equal to the embedded run's
    to the last digit."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    commands = _guide_commands("## In lockstep")
    assert [c[0] for c in commands] == ["plant", "ecu", "gateway"], commands
    bus = f"udp_multicast:239.74.199.85:{PORT}"
    result = tmp_path / "gateway.json"
    procs = []
    try:
        for argv in commands:
            argv = [bus if a == "udp_multicast:239.74.163.2" else a for a in argv]
            assert bus in argv, argv
            if argv[0] in ("plant", "gateway"):
                argv += ["--scenario", short_s1]
            if argv[0] == "gateway":
                gw = subprocess.run([sys.executable, "-m", "exhil.cli", *argv, "--json", str(result)], cwd=ROOT,
                                    capture_output=True, text=True, timeout=600, env=_env())
            else:
                procs.append(_spawn(tmp_path / f"{argv[0]}.log", *argv))
                time.sleep(0.5)
    finally:
        _stop(*procs)
    assert gw.returncode == 0, gw.stdout + gw.stderr
    assert "average" in gw.stdout and "RMSE (mm)" in gw.stdout
    got = json.loads(result.read_text())
    cfg = RunConfig(scenario=short_s1)
    gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg))
    assert got["joints"] == gateway.metrics()["joints"]
