"""Real-time set-up (exhil_lib/rt.py), checked for real on this machine.

Scheduling policy, affinity and locked memory change the process they run in, so those checks run in a
child process (a probe) and read back what the kernel reports there; pytest's own process stays as it
was. The garbage-collector checks run in this process and put everything back.

What is asserted:
- affinity to one CPU really applies (read back with sched_getaffinity);
- SCHED_FIFO either applies (read back with sched_getscheduler / sched_getparam) or comes back as a
  one-line warning, never an exception; later threads and child processes do not inherit it;
- as an unprivileged user (setpriv --reuid nobody, or root with every capability dropped) SCHED_FIFO
  and mlockall are refused with a warning that says what would permit them; with the limits a systemd
  unit's LimitRTPRIO= / LimitMEMLOCK= set (prlimit here) the same user gets both;
- the collector really is frozen and off inside, and back (with a collection) after `restore()`;
- the 1 kHz loop itself makes no cyclic garbage, so a disabled collector costs it no memory.
"""

from __future__ import annotations

import gc
import json
import math
import os
import shutil
import subprocess
import sys
import weakref
from pathlib import Path

import pytest

from exhil_lib.rt import RealtimeReport, add_realtime_args, apply_realtime, parse_cpu_list, parse_priority, realtime_checks

ROOT = Path(__file__).resolve().parents[1]
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the real-time set-up is Linux only")

PROBE = r"""
import json, os, sys, threading
sys.path.insert(0, sys.argv[1])
from exhil_lib.rt import apply_realtime
args = json.loads(sys.argv[2])
report = apply_realtime(**args)
reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
seen = {}
t = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0) & ~reset))
t.start(); t.join()
pid = os.fork()                       # a child process (fork: no exec, whoever we run as)
if pid == 0:
    os._exit(os.sched_getscheduler(0) & ~reset)
child_policy = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
vmlck = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck:")]
print(json.dumps({
    "applied": report.applied, "refused": report.refused, "priority": report.priority, "cpus": report.cpus,
    "locked": report.memory_locked, "policy": os.sched_getscheduler(0) & ~reset,
    "param": os.sched_getparam(0).sched_priority, "affinity": sorted(os.sched_getaffinity(0)),
    "thread_policy": seen["policy"], "child_policy": child_policy,
    "vmlck_kib": vmlck[0] if vmlck else None, "uid": os.geteuid(),
}))
"""


def probe(args: dict, prefix: list[str] | None = None) -> dict:
    """apply_realtime(**args) in a child process (optionally run through `prefix`, e.g. setpriv);
    returns what the child read back. The child must exit 0: a refusal is never an exception.

    Run as another user, the child cannot read a checkout (or a virtualenv) under root's home, which is
    mode 0700: it gets exhil_lib/rt.py (which needs only the standard library) in a directory of its own, and
    an interpreter that user can run."""
    if prefix:
        home, python = _probe_home(), _python_for(prefix)
        cmd = [*prefix, python, "-c", PROBE, str(home), json.dumps(args)]
    else:
        cmd = [sys.executable, "-c", PROBE, str(ROOT), json.dumps(args)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"probe failed ({out.returncode}):\n{out.stdout}\n{out.stderr}"
    return json.loads(out.stdout.strip().splitlines()[-1])


_PROBE_HOME: list[Path] = []


def _probe_home() -> Path:
    """exhil_lib/rt.py alone, in a world-readable directory (made once per session)."""
    if not _PROBE_HOME:
        import tempfile
        home = Path(tempfile.mkdtemp(prefix="exhil-rt-probe-"))
        (home / "exhil_lib").mkdir()
        (home / "exhil_lib" / "__init__.py").write_text("")
        shutil.copy(ROOT / "exhil_lib" / "rt.py", home / "exhil_lib" / "rt.py")
        for d in (home, home / "exhil_lib"):
            d.chmod(0o755)
        for f in (home / "exhil_lib").iterdir():
            f.chmod(0o644)
        _PROBE_HOME.append(home)
    return _PROBE_HOME[0]


def _python_for(prefix: list[str]) -> str:
    """A Python 3.11+ that the user of `prefix` can run: this one if it can, else the system's."""
    for candidate in (sys.executable, os.path.realpath(sys.executable), getattr(sys, "_base_executable", ""),
                      shutil.which("python3") or "", "/usr/bin/python3", "/usr/local/bin/python3"):
        if not candidate:
            continue
        r = subprocess.run([*prefix, candidate, "-c", "import sys; assert sys.version_info >= (3, 11)"],
                           capture_output=True, timeout=30)
        if r.returncode == 0:
            return candidate
    pytest.skip("no Python 3.11 that an unprivileged user can run on this machine (every interpreter here "
                "lies under a directory only root may read)")


def _one_line(messages: list[str]) -> None:
    for m in messages:
        assert m and "\n" not in m and "Traceback" not in m, m


# ------------------------------------------------------------------------------------------ pure
def test_cpu_lists_parse():
    assert parse_cpu_list("2") == [2]
    assert parse_cpu_list("3,1") == [1, 3]
    assert parse_cpu_list("0-2,5") == [0, 1, 2, 5]
    assert parse_cpu_list(None) is None and parse_cpu_list("") is None
    for bad in ("x", "3-1", "-1", ","):
        with pytest.raises(ValueError):
            parse_cpu_list(bad)


def test_command_line_flags():
    import argparse
    p = argparse.ArgumentParser()
    add_realtime_args(p)
    a = p.parse_args(["--rt-priority", "80", "--cpu", "2-3", "--mlockall", "--gc-freeze"])
    assert (a.rt_priority, a.cpu, a.mlockall, a.gc_freeze) == (80, [2, 3], True, True)
    a = p.parse_args([])
    assert (a.rt_priority, a.cpu, a.mlockall, a.gc_freeze) == (None, None, False, False)
    assert parse_priority("1") == 1 and parse_priority(99) == 99
    for bad in (["--rt-priority", "0"], ["--rt-priority", "100"], ["--cpu", "x"]):
        with pytest.raises(SystemExit):                # a usage error, not a traceback
            p.parse_args(bad)


def test_arguments_wrong_on_any_machine_raise():
    with pytest.raises(ValueError):
        apply_realtime(priority=0)
    with pytest.raises(ValueError):
        apply_realtime(priority=100)
    with pytest.raises(ValueError):
        apply_realtime(cpus=[])


def test_nothing_asked_nothing_done():
    r = apply_realtime()
    assert isinstance(r, RealtimeReport) and r.ok and r.applied == [] and r.refused == []


@linux_only
def test_checks_name_the_limits_and_the_budget():
    lines = realtime_checks()
    assert lines and all(line.split(" ", 1)[0] in ("[ok]", "[warn]", "[info]") for line in lines), lines
    text = "\n".join(lines)
    for what in ("RLIMIT_RTPRIO", "RLIMIT_MEMLOCK", "sched_rt_runtime_us", "governor", "isolcpus"):
        assert what in text, (what, lines)
    _one_line(lines)


# ------------------------------------------------------------------------------------------ gc
def test_gc_freeze_really_freezes_and_restore_collects():
    assert gc.isenabled()
    r = apply_realtime(freeze_gc=True)
    try:
        assert r.ok and r.gc_frozen
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 1000          # this interpreter's objects, out of the collector's sight
        collected = []

        class Node:
            pass

        a, b = Node(), Node()
        a.other, b.other = b, a                      # a reference cycle: only the collector frees it
        ref = weakref.ref(a, lambda _: collected.append(True))
        del a, b
        junk = [[i] for i in range(5 * gc.get_threshold()[0])]   # far past the gen-0 threshold
        del junk
        assert ref() is not None and not collected   # no collection ran inside
    finally:
        r.restore()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert ref() is None and collected               # restore() collected it, outside the "loop"


def test_the_loop_makes_no_cyclic_garbage():
    """2000 lockstep ticks of plant, ECU and gateway with the collector off: reference counting frees
    everything they drop, so freezing the collector in the loop leaks nothing."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    found = {}

    def on_tick(t, plant, ecu, gateway):
        k = round(t * 1000)
        if k == 500:
            gc.collect()
            gc.disable()
        elif k == 2500:
            found["cyclic"] = gc.collect()
            gc.enable()

    cfg = RunConfig(scenario="s1")
    try:
        run_embedded_lockstep(cfg, resolve_profile(cfg), max_time=2.6, on_tick=on_tick)
    finally:
        gc.enable()
    assert found["cyclic"] <= 50, f"{found['cyclic']} objects in reference cycles made by 2000 ticks"


# ------------------------------------------------------------------------------------------ scheduling
@linux_only
def test_affinity_to_one_cpu_applies_and_reads_back():
    cpu = max(os.sched_getaffinity(0))
    r = probe({"cpus": [cpu]})
    assert r["refused"] == [], r
    assert r["affinity"] == [cpu] and r["cpus"] == [cpu]
    assert any(f"CPU {cpu}" in line for line in r["applied"])


@linux_only
def test_affinity_to_a_cpu_that_does_not_exist_is_a_warning():
    r = probe({"cpus": [4095]})
    assert r["applied"] == [] and len(r["refused"]) == 1 and "CPU affinity" in r["refused"][0], r
    _one_line(r["refused"])


@linux_only
def test_sched_fifo_applies_or_warns_never_raises():
    r = probe({"priority": 10})
    if r["priority"] is not None:
        assert r["policy"] == os.SCHED_FIFO and r["param"] == 10
        assert any("SCHED_FIFO priority 10" in line for line in r["applied"])
        # reset on fork: only the loop thread is real-time, not later threads nor child processes
        assert r["thread_policy"] == os.SCHED_OTHER
        assert r["child_policy"] == os.SCHED_OTHER
    else:
        assert r["policy"] == os.SCHED_OTHER
        assert len(r["refused"]) == 1 and "SCHED_FIFO priority 10 refused" in r["refused"][0], r
        _one_line(r["refused"])


@linux_only
def test_mlockall_applies_with_the_privilege_or_warns():
    r = probe({"lock_memory": True})
    if r["locked"]:
        assert r["vmlck_kib"] and r["vmlck_kib"] > 1024, r    # the interpreter's pages really are locked
    else:
        assert len(r["refused"]) == 1 and "mlockall" in r["refused"][0], r
        _one_line(r["refused"])


def _unprivileged_prefixes():
    if not sys.platform.startswith("linux") or shutil.which("setpriv") is None or os.geteuid() != 0:
        return []
    return [
        pytest.param(["setpriv", "--reuid", "nobody", "--regid", "nogroup", "--clear-groups"], id="nobody"),
        pytest.param(["setpriv", "--bounding-set", "-all", "--inh-caps", "-all"], id="root-without-capabilities"),
    ]


@pytest.mark.skipif(not _unprivileged_prefixes(), reason="needs root and setpriv (util-linux) to become unprivileged")
@pytest.mark.parametrize("prefix", _unprivileged_prefixes())
def test_unprivileged_refusals_are_warnings(prefix):
    # pin the limits a fresh login would have, whatever this session was given
    lim = ["prlimit", "--rtprio=0:0", "--memlock=8388608:8388608"] if shutil.which("prlimit") else []
    r = probe({"priority": 50, "cpus": [min(os.sched_getaffinity(0))], "lock_memory": True, "freeze_gc": True},
              prefix=lim + prefix)
    assert r["policy"] == os.SCHED_OTHER and r["priority"] is None and not r["locked"]
    refused = "\n".join(r["refused"])
    assert len(r["refused"]) == 2, r
    assert "SCHED_FIFO priority 50 refused (EPERM)" in refused and "CAP_SYS_NICE" in refused and "LimitRTPRIO" in refused
    assert "mlockall refused" in refused and "LimitMEMLOCK" in refused
    _one_line(r["refused"])
    # what needs no privilege still applies
    assert any("pinned" in a for a in r["applied"]) and any("garbage collector" in a for a in r["applied"])


@pytest.mark.skipif(not _unprivileged_prefixes() or shutil.which("prlimit") is None,
                    reason="needs root, setpriv and prlimit (util-linux)")
def test_the_limits_of_the_systemd_unit_are_enough_without_root():
    """What LimitRTPRIO= and LimitMEMLOCK= in deploy/exhil-gateway.service do, done with prlimit: an
    ordinary user then gets SCHED_FIFO and locked memory without any capability."""
    if probe({"priority": 50})["priority"] is None:
        pytest.skip("this machine gives no RT budget even to root (a container's cgroup)")
    if subprocess.run(["prlimit", "--rtprio=60:60", "--memlock=unlimited:unlimited", "true"],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot raise the hard limits here (no CAP_SYS_RESOURCE), as systemd would")
    r = probe({"priority": 50, "lock_memory": True},
              prefix=["prlimit", "--rtprio=60:60", "--memlock=unlimited:unlimited",
                      "setpriv", "--reuid", "nobody", "--regid", "nogroup", "--clear-groups"])
    assert r["uid"] != 0
    assert r["refused"] == [], r
    assert r["policy"] == os.SCHED_FIFO and r["param"] == 50 and r["locked"]


@pytest.mark.skipif(not _unprivileged_prefixes(), reason="needs root and setpriv (util-linux) to become unprivileged")
def test_the_capabilities_of_the_systemd_unit_are_enough_without_root():
    """What User= with AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK in deploy/exhil-gateway.service
    does, done with setpriv: an ordinary user, two capabilities, SCHED_FIFO and locked memory."""
    if probe({"priority": 50})["priority"] is None:
        pytest.skip("this machine gives no RT budget even to root (a container's cgroup)")
    caps = "+sys_nice,+ipc_lock"
    r = probe({"priority": 50, "lock_memory": True},
              prefix=["prlimit", "--rtprio=0:0", "--memlock=8388608:8388608",
                      "setpriv", "--reuid", "nobody", "--regid", "nogroup", "--clear-groups",
                      "--inh-caps", caps, "--ambient-caps", caps])
    assert r["uid"] != 0
    assert r["refused"] == [], r
    assert r["policy"] == os.SCHED_FIFO and r["param"] == 50 and r["locked"]


def test_the_bench_plant_ticks_plant_lead_before_each_gateway_deadline_and_a_machine_keeps_its_phase():
    """On one host the bench's plant and gateway processes put their deadlines on one grid of
    CLOCK_MONOTONIC, the plant timing.plant_lead ahead (its positions are in when the gateway ticks);
    with plant_lead 0 (a real machine's timing) each node ticks from whenever it starts."""
    import time

    import can

    from exhil_lib.profile import MACHINE_TIMING
    from exhil.running.run import RunConfig, build_ecu, build_gateway, build_plant, make_clock, resolve_profile
    assert MACHINE_TIMING.plant_lead == 0.0
    for overrides in ({}, {"plant_lead": 0.0}):
        cfg = RunConfig(profile="bench", mode="realtime", timing_overrides=overrides)
        profile = resolve_profile(cfg)
        lead, period = profile.timing.plant_lead, profile.timing.period
        with can.Bus(interface="embedded", channel=f"phase-{len(overrides)}") as bus:
            nodes = {"plant": build_plant(bus, profile, "s1"), "gateway": build_gateway(bus, profile, cfg),
                     "ecu": build_ecu(bus, profile)}
            clocks = {}
            for name, node in nodes.items():
                clocks[name] = make_clock(node, "realtime")
                started = time.monotonic()
                clocks[name].start()
                assert started < clocks[name].t0 <= started + 2 * period + 1e-6 if clocks[name].phase is not None \
                    else abs(clocks[name].t0 - started) < 0.01
                time.sleep(0.00037)                    # started at unrelated moments, as processes are
        assert clocks["ecu"].phase is None
        if overrides:
            assert clocks["plant"].phase is None and clocks["gateway"].phase is None
        else:
            assert 0.0005 <= lead < period
            offset = (clocks["gateway"].t0 - clocks["plant"].t0) % period
            assert offset == pytest.approx(lead, abs=1e-9)
            assert math.remainder(clocks["gateway"].t0, period) == pytest.approx(0.0, abs=1e-9)


@linux_only
@pytest.mark.parametrize("runtime, verdict", [("950000", "[ok]"), ("1000000", "[warn]"), ("-1", "[warn]")])
def test_rt_throttling_off_is_a_warning_not_ok(monkeypatch, runtime, verdict):
    # docs/hardware.md: keep the throttle as a safety net; a runtime equal to the period (or -1) turns it off
    from exhil_lib import rt
    real = rt._read
    monkeypatch.setattr(rt, "_read", lambda path: {"/proc/sys/kernel/sched_rt_runtime_us": runtime,
                                                    "/proc/sys/kernel/sched_rt_period_us": "1000000"}.get(path, real(path)))
    line = next(x for x in realtime_checks() if "sched_rt_runtime_us" in x)
    assert line.startswith(verdict), line
