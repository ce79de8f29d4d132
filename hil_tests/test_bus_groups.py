"""A udp_multicast group is a bench: two groups on one host do not hear each other.

python-can binds every udp_multicast socket to one port, and Linux hands a datagram to every socket on
that port that joined any group (IP_MULTICAST_ALL). Every bus the project opens turns that off
(exhil_lib.busio.open_bus), so a bench on one group never reads another bench's frames.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from exhil_lib.busio import open_bus
from exhil_lib.profile import BusSpec

ROOT = Path(__file__).resolve().parent.parent
PORT = 46000 + os.getpid() % 2000        # this run's own port: another run's benches stay out of it


def _heard(rx: can.BusABC, seconds: float = 0.3) -> list[can.Message]:
    got, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        msg = rx.recv(0.02)
        if msg is not None:
            got.append(msg)
    return got


def test_two_groups_on_one_port_hear_only_their_own():
    a_tx = open_bus(BusSpec.parse(f"udp_multicast:239.74.163.98:{PORT}"))
    a_rx = open_bus(BusSpec.parse(f"udp_multicast:239.74.163.98:{PORT}"))
    b_rx = open_bus(BusSpec.parse(f"udp_multicast:239.74.163.99:{PORT}"))
    try:
        for i in range(20):
            a_tx.send(can.Message(arbitration_id=0x080, data=bytes([i] * 8), is_extended_id=False))
        on_a, on_b = _heard(a_rx), _heard(b_rx)
        assert len(on_a) == 20, "the group's own listener must hear every frame"
        assert on_b == [], f"a bench on another group heard {len(on_b)} of this group's frames"
    finally:
        for bus in (a_tx, a_rx, b_rx):
            bus.shutdown()


def test_without_isolation_linux_delivers_across_groups():
    """What open_bus guards against: plain python-can buses on two groups of one port share frames
    (if this ever stops being so, the guard is no longer needed, and this test says it)."""
    tx = can.Bus(interface="udp_multicast", channel="239.74.163.96", port=PORT + 1)
    rx = can.Bus(interface="udp_multicast", channel="239.74.163.97", port=PORT + 1)
    try:
        tx.send(can.Message(arbitration_id=0x101, data=b"\0" * 8, is_extended_id=False))
        if not _heard(rx):
            pytest.fail("Linux no longer delivers a group's datagram to another group's socket on its port")
    finally:
        tx.shutdown()
        rx.shutdown()


def _bench(group: str, port: int, out: Path) -> subprocess.Popen:
    """`exhil run` in real time on udp_multicast GROUP:PORT: the gateway here, plant and ECU as its children."""
    return subprocess.Popen([sys.executable, "-m", "exhil.cli", "run", "--mode", "realtime",
                             "--bus", f"udp_multicast:{group}:{port}", "--json", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONWARNINGS="ignore", EXHIL_TELEMETRY="0"))


def _result(proc: subprocess.Popen, out: Path) -> dict:
    said, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, said[-2000:]
    result = json.loads(out.read_text())
    assert result["completed"], said[-2000:]
    return result


@pytest.mark.slow
def test_two_benches_on_two_groups_of_one_port_run_S1_in_real_time_at_once(tmp_path):
    """Two benches (gateway, plant, ECU each) on two groups of one port, S1 in real time at the same time:
    each completes its dig cycle with no fault and an RMSE within what two benches' CPU load allows of the
    same run alone; a listener on a third group of that port hears nothing, and one on the first group hears
    that bench's position frames at its own rate, not at two benches' (two senders' frames interleaved
    would also latch the gateway's E2E_SEQUENCE fault, so "no fault" is the first check of isolation)."""
    port = PORT + 7
    alone = _result(_bench("239.74.180.1", port, tmp_path / "alone.json"), tmp_path / "alone.json")
    # the second bench starts 3 s after the first: both run their cycles side by side for some 19 s, and
    # the two start-ups (six processes loading their code at once on two cores) do not coincide. Once in
    # CI a bench latched E2E_SEQUENCE at t=0.006 s (a position counter that jumped: a frame lost at the
    # start, not reproduced in three runs here); the likeliest cause is that load, and a frame lost to
    # it says nothing about isolation (another bench's frames would latch faults all through the cycle)
    benches = []
    for g in ("239.74.180.1", "239.74.180.2"):
        benches.append((_bench(g, port, tmp_path / f"{g}.json"), tmp_path / f"{g}.json"))
        time.sleep(3.0)
    time.sleep(4.0)                                      # both benches up and in their cycle
    # the listeners open now: a socket left unread for seconds overflows and its backlog has gaps
    quiet = open_bus(BusSpec.parse(f"udp_multicast:239.74.180.3:{port}"))
    first = open_bus(BusSpec.parse(f"udp_multicast:239.74.180.1:{port}"))
    try:
        on_quiet = _heard(quiet, 0.5)
        boom_pos = [m.timestamp for m in _heard(first, 2.0) if m.arbitration_id == 0x101]
    finally:
        quiet.shutdown()
        first.shutdown()
    together = [_result(p, out) for p, out in benches]
    assert on_quiet == [], f"a listener on a group with no bench heard {len(on_quiet)} frames"
    # the boom sensor sends at 1 kHz on the bench; the rate by the frames' receive times (a backlog read at once
    # still counts at the rate it arrived). Two benches' frames would come at 2 kHz; a loaded host's listener
    # may lose some of one bench's (377 a second once, in the test command at full load), never add any
    rate = (len(boom_pos) - 1) / (boom_pos[-1] - boom_pos[0])
    assert 100.0 < rate < 1200.0, f"{rate:.0f} BOOM_POS frames/s on the first group: not one bench's 1 kHz"
    for result in together:
        faults = result["loop"]["faults"]
        assert faults["latched"] == "NONE" and not faults["events"], faults
        # the two benches' six real-time processes share this host's two cores: each loop overruns more than
        # alone, which costs tracking (2.6-6.5x alone's RMSE in a busy hour, on the code before 2026-12-24's
        # changes as after); the isolation is the checks above. A bench that heard the other's frames, or
        # tracked nothing, is far outside this
        ratio = result["average"]["rmse_mm"] / alone["average"]["rmse_mm"]
        assert 0.5 < ratio < 10.0 and result["average"]["maxe_mm"] < 10.0, (
            f"RMSE {result['average']['rmse_mm']:.3f} mm beside another bench, {alone['average']['rmse_mm']:.3f} mm alone")


def test_a_bus_opened_while_another_group_floods_its_port_hears_none_of_it():
    """python-can binds and joins before IP_MULTICAST_ALL can be turned off: another group's datagrams that
    came in between were queued in the new socket (a listener opened beside a running bench heard 2 of its
    frames in a test command). open_bus empties the socket once isolated; 40 buses opened during a flood
    on another group of the port hear none of it."""
    import threading
    port = PORT + 9
    tx = open_bus(BusSpec.parse(f"udp_multicast:239.74.163.90:{port}"))
    stop = threading.Event()

    def flood():
        m = can.Message(arbitration_id=0x101, data=b"\1" * 8, is_extended_id=False)
        while not stop.is_set():
            tx.send(m)
    sender = threading.Thread(target=flood, daemon=True)
    sender.start()
    heard = 0
    try:
        for _ in range(100):
            rx = open_bus(BusSpec.parse(f"udp_multicast:239.74.163.91:{port}"))
            try:
                heard += len(_heard(rx, 0.01))
            finally:
                rx.shutdown()
    finally:
        stop.set()
        sender.join(2.0)
        tx.shutdown()
    assert heard == 0, f"{heard} frames of another group heard by buses opened during its flood"
