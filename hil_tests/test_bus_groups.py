"""A udp_multicast group is a bench: two groups on one host do not hear each other.

python-can binds every udp_multicast socket to one port, and Linux hands a datagram to every socket on
that port that joined any group (IP_MULTICAST_ALL). Every bus the project opens turns that off
(exhil_lib.busio.open_bus), so a bench on one group never reads another bench's frames.
"""

from __future__ import annotations

import os
import time

import can
import pytest

from exhil_lib.busio import open_bus
from exhil_lib.profile import BusSpec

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
