"""exhil_dev.uml (also `exhil uml`): a command runs on a real Linux kernel (user-mode-linux) with SocketCAN
vcan up.

These tests boot UML (about 1.5 s a boot). They skip, with the reason, where UML cannot be set up
(not Linux/x86_64, no network for the first download, ...); set EXHIL_REQUIRE_UML=1 to make that a
failure instead (CI does, where UML is the only way to get vcan).
"""

from __future__ import annotations

import dataclasses
import io
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from exhil_dev import uml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def kernel() -> uml.Kernel:
    if os.environ.get("EXHIL_IN_UML"):
        pytest.skip("already running inside user-mode-linux (no nested UML)")
    try:
        return uml.setup()
    except uml.UmlError as e:
        if os.environ.get("EXHIL_REQUIRE_UML"):
            pytest.fail(f"user-mode-linux is required (EXHIL_REQUIRE_UML) but not usable: {e}")
        pytest.skip(f"user-mode-linux is not usable here: {e}")


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p))
    return subprocess.run([sys.executable, "-m", "exhil_dev.uml", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _orphaned_umls() -> list[str]:
    """UML processes whose run dir is gone: a runner that did not clean up after itself."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        for a in args:
            if a.startswith(b"EXHIL_RUN=") and not Path(a[10:].decode()).exists():
                found.append(d.name)
    return found


@pytest.mark.parametrize("code", [0, 3])
def test_exit_code_is_propagated(kernel, code):
    out = io.BytesIO()
    assert uml.run_in_uml(["sh", "-c", f"exit {code}"], cwd=ROOT, timeout=30,
                          stdout=out, stderr=out) == code


PYTHON_CAN = textwrap.dedent("""
    import can
    tx = can.Bus(interface="socketcan", channel="vcan0")
    rx = can.Bus(interface="socketcan", channel="vcan0")
    other = can.Bus(interface="socketcan", channel="vcan1")
    tx.send(can.Message(arbitration_id=0x18FF50E5, data=bytes(range(8)), is_extended_id=True))
    m = rx.recv(2.0)
    assert m is not None, "no frame received on vcan0"
    assert (m.arbitration_id, bytes(m.data), m.is_extended_id) == (0x18FF50E5, bytes(range(8)), True)
    assert other.recv(0.2) is None, "vcan1 saw a frame sent on vcan0"
    for b in (tx, rx, other):
        b.shutdown()
    print("python-can over vcan0: ok")
""")


def test_python_can_socketcan_on_vcan0(kernel):
    out, err = io.BytesIO(), io.BytesIO()
    rc = uml.run_in_uml([sys.executable, "-c", PYTHON_CAN], cwd=ROOT, timeout=30, vcan=2,
                        stdout=out, stderr=err)
    assert rc == 0, err.getvalue().decode(errors="replace")
    assert b"python-can over vcan0: ok" in out.getvalue()


def test_output_cwd_and_env_reach_the_command_and_back(kernel, tmp_path):
    r = _cli("--cwd", str(tmp_path), "--env", "EXHIL_TEST_VALUE=a b'c", "--",
             "sh", "-c", 'echo "out:$(pwd):$EXHIL_TEST_VALUE"; echo err-marker >&2; '
             'echo made > made.txt')
    assert r.returncode == 0, r.stderr
    assert f"out:{tmp_path}:a b'c" in r.stdout
    assert "err-marker" in r.stderr
    assert "Linux version" not in r.stdout + r.stderr  # kernel chatter stays in its log
    assert (tmp_path / "made.txt").read_text() == "made\n"  # same filesystem as the host


def test_timeout_gives_124_and_kills_uml(kernel):
    t = time.monotonic()
    r = _cli("--timeout", "1", "--", "sh", "-c", "echo started; sleep 60; echo never")
    assert r.returncode == 124, r.stderr
    assert time.monotonic() - t < 20
    assert "started" in r.stdout and "never" not in r.stdout
    assert "timed out" in r.stderr
    assert _orphaned_umls() == []


def test_two_instances_at_once_do_not_clash(kernel):
    script = PYTHON_CAN.replace("ok", "ok {}")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-m", "exhil_dev.uml", "--vcan", "2", "--",
                               sys.executable, "-c", script.format(i)],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    results = [p.communicate(timeout=60) for p in procs]
    for i, (p, (out, err)) in enumerate(zip(procs, results)):
        assert p.returncode == 0, err
        assert f"python-can over vcan0: ok {i}" in out


def test_boot_failure_is_125_never_success(kernel, tmp_path, capsys):
    (tmp_path / "lib" / "modules").mkdir(parents=True)  # no modules: vcan cannot be loaded
    broken = dataclasses.replace(kernel, modroot=str(tmp_path))
    r = uml.run_kernel(broken, ["touch", str(tmp_path / "ran")], cwd="/", timeout=30, env=None,
                       vcan=1, mem="256M", stdout=None, stderr=None, keep_failed=False)
    assert r.code == uml.EXIT_BOOT
    assert "no modules" in r.reason
    assert "exhil-init" in r.kernel_log
    assert not (tmp_path / "ran").exists()  # the command did not run


def test_check_says_uml_or_native(kernel):
    r = _cli("--check")
    assert r.returncode in (0, 2), r.stdout + r.stderr
    assert ("uml: works" in r.stdout) == (r.returncode == 2)


def test_exhil_uml_is_the_development_package_s_runner(kernel):
    """`exhil uml` hands its arguments to the runner of the development tools (devtools/, its own
    distribution), not to code of the runtime packages."""
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "uml", "--check"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == _cli("--check").returncode and "uml: " in r.stdout
    assert not (ROOT / "exhil" / "uml.py").exists()       # hil_tests/test_imports.py: no runtime code imports it


def test_a_development_tool_that_is_not_installed_says_how_to_install_it(capsys):
    import exhil.cli.commands as cli
    assert cli.dev_command("no-such-tool", ["--check"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a development tool, not installed here: pip install -e devtools" in err
