"""The field's own tools on this project's buses (docs/field-tools.md): cantools monitor decoding a
running bench with the project's DBC, python-can's can.viewer, can.logger and can.player.

The tools are the ones a user installs (cantools and python-can's command lines), run as processes
against a bench on udp_multicast (SocketCAN vcan0: the test marked vcan, inside user-mode Linux). The
two curses tools run under a pseudo-terminal, and what they draw is read back through a terminal
emulator (pyte): the test reads the screen a user would see.

Each bench here has a group and a port of its own: the project's buses hear only their own group
(IP_MULTICAST_ALL off), but a tool outside the project hears every group of its port (one test shows it).
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
DBC = str(ROOT / "dbc" / "excavator.dbc")
PORT = 46000 + (os.getpid() + 31) % 2000


def _env(**extra) -> dict:
    return dict(os.environ, PYTHONWARNINGS="ignore", EXHIL_TELEMETRY="0", **extra)


def _node(*argv) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=_env(), start_new_session=True)


def _stop(*procs, sig=signal.SIGTERM) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, sig)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _heard(group: str, port: int, frame_id: int, timeout: float = 60.0) -> bool:
    """Wait until `frame_id` is on the bench (its nodes have started)."""
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import BusSpec
    bus = open_bus(BusSpec.parse(f"udp_multicast:{group}:{port}"))
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = bus.recv(0.2)
            if m is not None and m.arbitration_id == frame_id:
                return True
        return False
    finally:
        bus.shutdown()


def _bench(group: str, port: int, gateway: bool = False) -> list[subprocess.Popen]:
    """A bench in real time on udp_multicast GROUP:PORT: the plant and the ECU (and a gateway)."""
    bus = f"udp_multicast:{group}:{port}"
    procs = [_node("plant", "--bus", bus, "--mode", "realtime"), _node("ecu", "run", "--bus", bus, "--mode", "realtime")]
    if gateway:
        procs.append(_node("gateway", "--bus", bus, "--mode", "realtime", "--forever"))
    for frame_id in (0x101, 0x010) + ((0x180,) if gateway else ()):
        if not _heard(group, port, frame_id):
            _stop(*procs)
            pytest.fail(f"the bench never sent 0x{frame_id:03X} on {bus}")
    return procs


def _screen(cmd: list[str], seconds: float, cols: int = 150, rows: int = 50) -> tuple[list[str], int | None]:
    """Run a curses tool on a pseudo-terminal for `seconds`, press q, and return the screen it drew."""
    import pyte
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
    p = subprocess.Popen(cmd, cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, start_new_session=True,
                         env=_env(TERM="xterm", LINES=str(rows), COLUMNS=str(cols)))
    os.close(slave)
    screen = pyte.Screen(cols, rows)
    stream = pyte.ByteStream(screen)

    def pump(until: float) -> None:
        while time.monotonic() < until:
            r, _, _ = select.select([master], [], [], 0.1)
            if r:
                try:
                    stream.feed(os.read(master, 1 << 16))
                except OSError:
                    return
    try:
        pump(time.monotonic() + seconds)
        os.write(master, b"q")
        pump(time.monotonic() + 1.0)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    finally:
        os.close(master)
    return [line.rstrip() for line in screen.display], p.returncode


BENCH_GROUP = "239.74.199.91"


@pytest.fixture(scope="module")
def bench():
    """A running bench (plant, ECU, gateway in real time, each its own process) the tools watch."""
    procs = _bench(BENCH_GROUP, PORT, gateway=True)
    yield BENCH_GROUP
    _stop(*procs)


# ---------------------------------------------------------------------------- watching
@pytest.mark.slow
def test_cantools_monitor_shows_a_running_bench_decoded_with_the_project_s_dbc(bench):
    lines, code = _screen(["cantools", "monitor", DBC, "-i", "udp_multicast", "-c", bench,
                           "--bus-kwargs", f"port={PORT}"], seconds=6.0)
    text = "\n".join(lines)
    assert code == 0, text
    m = re.search(r"Received: (\d+), Discarded: (\d+), Errors: (\d+)", text)
    assert m and int(m.group(1)) > 500 and int(m.group(2)) == 0 and int(m.group(3)) == 0, text
    # decoded through the DBC: signal names, units, choice names
    position = re.findall(r"(Boom|Arm|Bucket)Position: (0\.\d+) m", text)
    assert position, text
    assert all(0.0 < float(v) < 1.0 for _, v in position), position      # within the strokes, m
    assert re.search(r"(Boom|Arm|Bucket)PosStatus: OK", text), text
    assert "EcuMode: OFF" in text or "EcuMode: MANUAL" in text, text
    # the ECU not in AUTO: the gateway keeps the valves neutral, their enable off
    assert re.search(r"(Boom|Arm|Bucket)VlvState: NEUTRAL_DISABLED", text), text


@pytest.mark.slow
def test_can_viewer_shows_the_bench_s_frames_at_their_cycle_times(bench):
    lines, code = _screen([sys.executable, "-m", "can.viewer", "-i", "udp_multicast", "-c", bench,
                           "--bus-kwargs", f"port={PORT}"], seconds=5.0)
    assert code == 0, lines
    rows = {}
    for line in lines:
        parts = line.split()
        if len(parts) >= 5 and parts[3].startswith("0x"):
            rows[int(parts[3], 16)] = float(parts[2])                     # id -> dt, s
    assert {0x101, 0x102, 0x103, 0x010, 0x201, 0x202, 0x203, 0x080, 0x180} <= set(rows), lines
    assert all(0.0005 < rows[i] < 0.005 for i in (0x101, 0x102, 0x103)), rows   # 1 ms sensors
    assert 0.005 < rows[0x010] < 0.05, rows                                      # the ECU's 10 ms heartbeat


# ---------------------------------------------------------------------------- recording
def _logger(group: str, port: int, path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", group,
                             "--bus-kwargs", f"port={port}", "-f", str(path)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=_env(), start_new_session=True)


def _decoded(path: Path) -> dict:
    """message name -> list of (time, values), every frame through the contract (DBC, E2E)."""
    import can
    from dbc.codec import BusContract
    from exhil_lib.profile import load_profile
    contract = BusContract.from_profile(load_profile("bench"))
    out: dict = {}
    for msg in can.LogReader(str(path)):
        f = contract.decode(msg)
        assert f is not None and f.valid, (hex(msg.arbitration_id), bytes(msg.data).hex())
        out.setdefault(f.message, []).append((msg.timestamp, f.values))
    return out


@pytest.mark.slow
def test_can_logger_records_a_running_bench_that_the_dbc_decodes(tmp_path, bench):
    path = tmp_path / "bench.log"
    log = _logger(bench, PORT, path)
    time.sleep(4.0)
    _stop(log, sig=signal.SIGINT)                     # can.logger ends on Ctrl-C, its file closed
    frames = _decoded(path)
    assert {"BOOM_POS", "ARM_POS", "BUCKET_POS", "ECU_STATUS", "GATEWAY_STATUS", "VALVE_CMD",
            "BOOM_VALVE_STATUS"} <= set(frames), sorted(frames)
    boom = frames["BOOM_POS"]
    assert len(boom) > 1000                           # 1 kHz for a few seconds
    dt = np.diff([t for t, _ in boom])
    assert 0.0008 < float(np.median(dt)) < 0.002, float(np.median(dt))
    assert all(0.0 < v["boom.position"] < 1.0 for _, v in boom)
    # the gateway, not enabled (no AUTO), keeps its valves at neutral with the enable off
    assert all(v["arm.valve_command"] == 0.0 for _, v in frames["VALVE_CMD"])


# ---------------------------------------------------------------------------- playing a log as a stimulus
def _valve_log(path: Path, joint: int, command: float, seconds: float, period: float = 0.001) -> None:
    """A log of valve command frames as a gateway sends them (the DBC's layout, E2E counter and CRC):
    `command` on one joint for `seconds`, then neutral; written with python-can's own log writer."""
    import can
    from dbc.codec import BusContract
    from exhil_lib.profile import load_profile
    from gateway.outputs import GatewayOutputs

    class Collect:
        def __init__(self):
            self.frames = []

        def send(self, msg):
            self.frames.append(msg)
            return True

    sink = Collect()
    outputs = GatewayOutputs(BusContract.from_profile(load_profile("bench")), period)
    u = [0.0, 0.0, 0.0]
    for k in range(int(seconds / period)):
        u[joint] = command
        for msg in outputs.valves(u):
            sink.send(msg)
    for k in range(200):
        for msg in outputs.valves([0.0, 0.0, 0.0]):
            sink.send(msg)
    with can.Logger(str(path)) as log:
        for k, msg in enumerate(sink.frames):
            msg.timestamp = 1000.0 + k * period
            log.on_message_received(msg)


def _positions(group: str, port: int, seconds: float) -> np.ndarray:
    """(n, 3) cylinder positions heard on the bench over `seconds`, m."""
    from dbc.codec import BusContract
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import BusSpec, load_profile
    profile = load_profile("bench").with_bus(BusSpec.parse(f"udp_multicast:{group}:{port}"))
    contract = BusContract.from_profile(profile)
    bus = open_bus(profile.bus)
    last = [np.nan, np.nan, np.nan]
    rows = []
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = bus.recv(0.1)
            f = contract.decode(m) if m is not None else None
            if f is not None and f.valid and f.message in ("BOOM_POS", "ARM_POS", "BUCKET_POS"):
                i = ("BOOM_POS", "ARM_POS", "BUCKET_POS").index(f.message)
                last[i] = f.values[f"{('boom', 'arm', 'bucket')[i]}.position"]
                rows.append(list(last))
    finally:
        bus.shutdown()
    return np.array(rows)


def _play_onto_a_plant(tmp_path, group: str, port: int, profile: str) -> np.ndarray:
    """The arm-out log played by can.player onto a plant alone (`profile`): how far each cylinder moved, mm."""
    log = tmp_path / "arm-out.log"
    if not log.exists():
        _valve_log(log, joint=1, command=0.3, seconds=1.0)
    plant = _node("plant", "--profile", profile, "--bus", f"udp_multicast:{group}:{port}", "--mode", "realtime")
    try:
        assert _heard(group, port, 0x102)
        before = _positions(group, port, 0.5)[-1]
        player = subprocess.run([sys.executable, "-m", "can.player", "-i", "udp_multicast", "-c", group,
                                 "--bus-kwargs", f"port={port}", "--", str(log)], cwd=ROOT, capture_output=True,
                                text=True, timeout=60, env=_env())
        after = _positions(group, port, 0.5)[-1]
    finally:
        _stop(plant)
    assert player.returncode == 0, player.stderr
    return (after - before) * 1000.0


@pytest.mark.slow
def test_can_player_plays_a_log_of_valve_commands_that_the_plant_follows(tmp_path):
    """A log of VALVE_CMD frames (+0.3 on the arm for 1 s) played onto a plant alone with can.player. On the
    bench profile its enable chain is open (no ECU in AUTO): the valves have no supply and the arm stays.
    On a profile without the chain (docs/field-tools.md) the arm valve takes each frame as a gateway's (DBC,
    E2E) and its cylinder extends; the boom and the bucket, commanded neutral, stay where they are."""
    group, port = "239.74.199.94", PORT + 2           # a bench of its own: no gateway there, no ECU
    unsupplied = _play_onto_a_plant(tmp_path, group, port, "bench")
    # the chain open: the frames move nothing; what the cylinders do is the closed valves' own leakage under
    # the load over the play's few seconds (0.1-0.5 mm, more on a slow host), the same bound as the neutral
    # joints' below, a tenth of what the frames do with supply
    assert np.all(np.abs(unsupplied) < 2.0), unsupplied
    stimulus = tmp_path / "stimulus.toml"
    stimulus.write_text('extends = "bench"\n[safety]\nenable_chain = "none"\n')
    moved = _play_onto_a_plant(tmp_path, group, port, str(stimulus))
    assert moved[1] > 20.0, moved                      # the arm extended (+0.3 for 1 s: tens of mm)
    assert abs(moved[0]) < 2.0 and abs(moved[2]) < 2.0, moved


@pytest.mark.slow
def test_a_tool_outside_the_project_hears_every_group_of_its_port(tmp_path):
    """The limit docs/field-tools.md states: the project's buses turn IP_MULTICAST_ALL off, a tool of
    python-can's does not, so can.logger on group A hears a bench on group B of the same port; on a port of
    its own it hears nothing of it."""
    bench_group, other_group, port = "239.74.199.95", "239.74.199.96", PORT + 4
    bench = _node("plant", "--bus", f"udp_multicast:{bench_group}:{port}", "--mode", "realtime")
    same_port, own_port = tmp_path / "same-port.log", tmp_path / "own-port.log"
    try:
        assert _heard(bench_group, port, 0x101)
        loggers = [_logger(other_group, port, same_port), _logger(other_group, port + 1, own_port)]
        time.sleep(3.0)
        _stop(*loggers, sig=signal.SIGINT)
    finally:
        _stop(bench)
    import can
    heard_same = [m.arbitration_id for m in can.LogReader(str(same_port))]
    heard_own = [m.arbitration_id for m in can.LogReader(str(own_port))]
    assert heard_same.count(0x101) > 500, len(heard_same)      # another group's bench, heard
    assert heard_own == []


# ---------------------------------------------------------------------------- SocketCAN
RMEM_DEFAULT = Path("/proc/sys/net/core/rmem_default")


class _socket_buffers:
    """The kernel's default socket receive buffer raised to `size` bytes while the block runs, where it may
    be (root: inside user-mode Linux, the vcan session's kernel), restored after. can.logger cannot be
    told to ask for a larger one, and the default holds some 250 SocketCAN frames, 60 ms of a recording
    played back: a logger stalled longer (a busy host) loses frames, which is not what this test is of."""

    def __init__(self, size: int):
        self.size, self.before = size, None

    def __enter__(self):
        try:
            self.before = RMEM_DEFAULT.read_text().strip()
            RMEM_DEFAULT.write_text(str(self.size))
        except OSError:
            self.before = None              # not ours to change here: the kernel's default stays
        return self

    def __exit__(self, *exc):
        if self.before is not None:
            RMEM_DEFAULT.write_text(self.before)


@pytest.mark.vcan
def test_can_logger_and_can_player_on_socketcan(tmp_path):
    with _socket_buffers(16 << 20):
        _logger_and_player_on_socketcan(tmp_path)


def _logger_and_player_on_socketcan(tmp_path):
    """vcan0 (inside user-mode Linux): can.logger records a plant's sensors and valves on SocketCAN, every
    frame decodes through the DBC; can.player plays the recording back onto vcan0, and a second
    can.logger records the same frames in the same order (at their recorded times: sent as fast as it
    can, a SocketCAN reader falls behind and the kernel drops what its buffer cannot hold)."""
    first, second = tmp_path / "run.log", tmp_path / "replayed.log"
    log = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcan", "-c", "vcan0", "-f", str(first)],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(), start_new_session=True)
    time.sleep(2.0)
    run = subprocess.run([sys.executable, "-m", "exhil.cli", "plant", "--bus", "socketcan:vcan0", "--mode", "realtime",
                          "--max-time", "1.0"], cwd=ROOT, capture_output=True, text=True, timeout=600, env=_env())
    _stop(log, sig=signal.SIGINT)
    assert run.returncode == 0, run.stdout + run.stderr
    frames = _decoded(first)
    assert {"BOOM_POS", "ARM_POS", "BUCKET_POS", "BOOM_VALVE_STATUS"} <= set(frames), sorted(frames)
    assert len(frames["BOOM_POS"]) > 200
    log = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcan", "-c", "vcan0", "-f", str(second)],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(), start_new_session=True)
    time.sleep(2.0)
    player = subprocess.run([sys.executable, "-m", "can.player", "-i", "socketcan", "-c", "vcan0",
                             "--", str(first)], cwd=ROOT, capture_output=True, text=True, timeout=600, env=_env())
    time.sleep(2.0)
    _stop(log, sig=signal.SIGINT)
    assert player.returncode == 0, player.stderr
    import can
    want = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(first))]
    got = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(second))]
    assert got == want
