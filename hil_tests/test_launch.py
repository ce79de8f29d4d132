"""The launcher (exhil/running/launch.py): the one place that starts node processes. A node dies with the tool
that started it however the tool dies (SIGKILL: no clean-up of its own runs), a node that ends early is
reported with its code and the last line of its log, and no other module of the shell starts one.

Cost: about 10 s (two plants and a warm launcher start, on a loaded host more).
"""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from exhil.running import launch

ROOT = Path(__file__).resolve().parent.parent
BUS = "udp_multicast:239.74.177.9:43977"

# the tool in the middle: it starts a plant fresh and one forked from a warm launcher, says their pids,
# then waits to be killed
PARENT = r"""
import sys, time
from pathlib import Path
from exhil.running import launch
work, bus = Path(sys.argv[1]), sys.argv[2]
argv = ["plant", "--bus", bus, "--mode", "realtime", "--no-telemetry"]
fresh = launch.start_node("plant", argv, work / "plant.log")
warm = launch.WarmLauncher()
forked = warm.start("plant2", argv, work / "plant2.log")
print(fresh.pid, forked.pid, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def test_a_node_dies_when_the_tool_that_started_it_is_killed(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path), BUS], stdout=subprocess.PIPE,
                              text=True, cwd=ROOT, start_new_session=True)
    pids: list[int] = []
    try:
        line = parent.stdout.readline()
        pids = [int(x) for x in line.split()]
        assert len(pids) == 2, f"the parent said {line!r}"
        time.sleep(1.0)                                   # both plants run (their loops, or their imports)
        assert all(_alive(p) for p in pids)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        end = time.monotonic() + 2.0
        while any(_alive(p) for p in pids) and time.monotonic() < end:
            time.sleep(0.02)
        left = [p for p in pids if _alive(p)]
        assert not left, f"still running 2 s after their parent was killed: {left}"
    finally:
        for p in pids:
            try:
                os.killpg(p, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_an_early_exit_is_reported_with_its_code_and_last_log_line(tmp_path):
    group = launch.Group(tmp_path)
    p = group.start("plant", ["plant", "--profile", "no-such-profile", "--bus", BUS])
    p.wait(timeout=60)
    log = tmp_path / "plant.log"
    last = [ln for ln in log.read_text().splitlines() if ln.strip()][-1].strip()
    assert "no-such-profile" in last                      # the node's own one-line error
    assert group.first_exit() == f"the plant process exited with code 2: {last} (its log: {log})"
    # a node still running is no exit, and a stop ends it with its code
    q = group.start("ecu", ["ecu", "run", "--bus", BUS, "--mode", "realtime", "--no-telemetry"])
    time.sleep(0.5)
    assert q.exit_reason() is None
    assert group.first_exit().startswith("the plant process")
    group.stop_all(timeout=10)
    assert q.returncode is not None and q.exit_reason().startswith(f"the ecu process exited with code {q.returncode}: ")


# ---------------------------------------------------------------------------- one launcher
# What may start a process without exhil/running/launch.py, and why: none of these is a node.
NOT_NODES = {
    "exhil/benchmarks/udp_send.py": "the benchmark's receivers are multiprocessing targets sharing Events with it, "
                               "measuring python-can's udp_multicast, not nodes",
    "exhil/benchmarks/estop.py": "its listener and traffic are multiprocessing targets sharing a Queue of receive "
                            "stamps with the benchmark (daemon processes), not nodes",
}
STARTERS = {("subprocess", "Popen"), ("multiprocessing", "Process"), ("mp", "Process"), ("ctx", "Process"),
            ("os", "fork"), ("os", "forkpty"), ("os", "posix_spawn"), ("os", "spawnv")}


def _starts(path: Path) -> list[str]:
    """The calls in a module that start a process: subprocess.Popen(...), X.Process(...), os.fork()..."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and (f.value.id, f.attr) in STARTERS:
                out.append(f"{path.relative_to(ROOT)}:{node.lineno}: {f.value.id}.{f.attr}")
            elif isinstance(f, ast.Name) and f.id in ("Popen", "fork"):
                out.append(f"{path.relative_to(ROOT)}:{node.lineno}: {f.id}")
    return out


def test_only_the_launcher_starts_processes():
    found = [s for p in sorted((ROOT / "exhil").rglob("*.py"))
             if str(p.relative_to(ROOT)) not in ("exhil/running/launch.py", "exhil/running/launch_warm.py", *NOT_NODES) for s in _starts(p)]
    assert found == [], "start these through exhil/running/launch.py:\n" + "\n".join(found)
    # the exceptions still are what they say (a stale one is no exception)
    for rel in NOT_NODES:
        assert _starts(ROOT / rel), f"{rel} no longer starts a process itself: drop it from NOT_NODES"
    assert _starts(ROOT / "exhil" / "running" / "launch_warm.py")          # the check finds what it looks for (its fork)
