"""What the project relies on python-can for, each behaviour checked against the installed python-can: a
test here fails when python-can changes one of them (and says what of the project's depends on it).

- the version range pyproject.toml declares is the one these checks were written for, and is installed;
- `BusABC.recv` with filters set filters in software where the backend did not, and `recv(0)` then gives
  up at the first frame a filter rejects: why exhil_lib/busio.py `open_bus` keeps the filters of such a
  backend to itself (the Inbox filters); without filters recv returns every frame;
- python-can calls the documented `_apply_filters` hook from the constructor and `set_filters`, and recv
  honours a backend's "already filtered" (the embedded bus filters at delivery through them);
- udp_multicast: recv's `timestamp` is the kernel's receive time on the wall clock (a frame read late is
  known for late: the Inbox's receive times, catch_up, the stale discard; open_bus waits until the kernel
  has turned its receive stamps on, which it does a moment after the first socket asks: before, a frame
  was stamped when read, 1 run in 6 here); the sender gets its own frames
  back (busio.ECHOES_OWN: the gateway's own-frame watch); `fileno()` is the bus's socket, on which
  python-can has turned SO_TIMESTAMPNS on and the project sets IP_MULTICAST_ALL, SO_RCVBUF and reads
  SO_MEMINFO (through a duplicate of that descriptor: the project reads no non-public attribute of a
  python-can bus, hil_tests/test_bus_api_boundary.py);
- buses without a socket (embedded, virtual) raise NotImplementedError from `fileno()`;
- SocketCAN (marked vcan): the kernel filters, so recv(0) returns a wanted frame queued behind an
  unwanted one, and stamps frames with its receive time.
About 2 s (the vcan one runs in user-mode Linux with the vcan tests).
"""

from __future__ import annotations

import os
import socket
import time
import tomllib
from importlib.metadata import version
from pathlib import Path

import can
import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from exhil_lib.busio import (bus_traits, grow_receive_buffer, kernel_drops, open_bus, receive_own_group_only,
                             socketcan_available)
from exhil_lib.profile import BusSpec

ROOT = Path(__file__).resolve().parent.parent
CHECKED_RANGE = ">=4.6,<5"          # the python-can versions these checks were written for
SO_TIMESTAMPNS = 35
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
GROUP = f"239.74.199.{100 + os.getpid() % 50}"
PORT = 47100 + os.getpid() % 500


def _frame(can_id: int, data: bytes = b"\x01") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_the_declared_python_can_range_is_the_checked_one_and_installed():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    req = next(Requirement(d) for d in deps if Requirement(d).name == "python-can")
    assert str(req.specifier) == str(Requirement("python-can" + CHECKED_RANGE).specifier), (
        f"pyproject.toml declares python-can{req.specifier}; these checks were written for {CHECKED_RANGE}: "
        f"run them against the new range, then update CHECKED_RANGE")
    assert Version(version("python-can")) in req.specifier, version("python-can")


def test_recv_filters_in_software_and_gives_up_at_the_first_rejected_frame():
    channel = f"contract-{os.getpid()}"
    wanted = [{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}]
    tx = can.Bus(interface="virtual", channel=channel)
    filtered = can.Bus(interface="virtual", channel=channel, can_filters=wanted)
    plain = can.Bus(interface="virtual", channel=channel)
    try:
        assert filtered.filters == wanted and plain.filters is None
        tx.send(_frame(0x100))
        tx.send(_frame(0x200))
        # the rejected frame ends recv(0) although a wanted one is queued: a filtered node reading with
        # recv(0) would read one frame a tick (why open_bus leaves such a backend unfiltered)
        assert filtered.recv(0.0) is None
        assert filtered.recv(0.0).arbitration_id == 0x200
        tx.send(_frame(0x100))
        tx.send(_frame(0x200))
        assert filtered.recv(0.5).arbitration_id == 0x200      # with time left it reads on past it
        assert [plain.recv(0.0).arbitration_id for _ in range(4)] == [0x100, 0x200, 0x100, 0x200]
        assert plain.recv(0.0) is None
    finally:
        for b in (tx, filtered, plain):
            b.shutdown()


def test_python_can_applies_filters_through_the_hook_and_honours_already_filtered():
    channel = f"contract-embedded-{os.getpid()}"
    wanted = [{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}]
    tx = can.Bus(interface="embedded", channel=channel)
    rx = can.Bus(interface="embedded", channel=channel, can_filters=wanted)   # the constructor's hook
    try:
        assert rx.filters == wanted
        tx.send(_frame(0x100))
        tx.send(_frame(0x200))
        assert rx.recv(0.0).arbitration_id == 0x200           # filtered at delivery: nothing rejected first
        assert rx.recv(0.0) is None
        rx.set_filters(None)                                   # the hook again: now every frame
        tx.send(_frame(0x100))
        tx.send(_frame(0x200))
        assert rx.recv(0.0).arbitration_id == 0x100
        assert rx.take().arbitration_id == 0x200 and rx.take() is None
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.fixture
def udp():
    spec = BusSpec.parse(f"udp_multicast:{GROUP}:{PORT}")
    tx, rx = open_bus(spec), open_bus(spec)
    yield tx, rx
    tx.shutdown()
    rx.shutdown()


def test_udp_multicast_stamps_frames_with_the_kernel_receive_time(udp):
    tx, rx = udp
    sent = time.time()
    tx.send(_frame(0x123, b"late"))
    time.sleep(0.2)                                           # read late, as a stalled node would
    read = time.time()
    msg = rx.recv(1.0)
    assert msg is not None and bytes(msg.data) == b"late"
    assert sent - 0.001 <= msg.timestamp <= sent + 0.05, (msg.timestamp - sent, read - sent)
    assert bus_traits(rx).kernel_stamped


def test_udp_multicast_hands_the_sender_its_own_frames(udp):
    tx, rx = udp
    tx.send(_frame(0x124, b"own"))
    back = tx.recv(1.0)
    assert back is not None and bytes(back.data) == b"own"   # python-can does not filter them out
    assert rx.recv(1.0) is not None
    assert bus_traits(tx).echoes_own


def test_udp_multicast_fileno_is_the_socket_the_project_tunes(udp):
    tx, rx = udp
    sock = socket.socket(fileno=os.dup(rx.fileno()))
    try:
        assert sock.type == socket.SOCK_DGRAM and sock.family in (socket.AF_INET, socket.AF_INET6)
        # python-can turned the kernel's receive stamps on, on this very socket
        assert sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS) == 1
        assert receive_own_group_only(rx)
        assert sock.getsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL) == 0    # set through another dup
        granted = grow_receive_buffer(rx, 1 << 20)
        assert granted == sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) and granted > 200_000
    finally:
        sock.close()
    assert isinstance(kernel_drops(rx), int)                 # SO_MEMINFO's sk_drops


@pytest.mark.parametrize("interface", ["embedded", "virtual"])
def test_buses_without_a_socket_say_so(interface):
    bus = can.Bus(interface=interface, channel=f"contract-nofd-{os.getpid()}")
    try:
        with pytest.raises(NotImplementedError):
            bus.fileno()
        assert kernel_drops(bus) is None and grow_receive_buffer(bus) == 0
        assert not bus_traits(bus).kernel_stamped
    finally:
        bus.shutdown()


@pytest.mark.vcan
def test_socketcan_filters_in_the_kernel_and_stamps_frames():
    assert socketcan_available("vcan0")
    wanted = [{"can_id": 0x321, "can_mask": 0x7FF, "extended": False}]
    spec = BusSpec.parse("socketcan:vcan0")
    tx, rx = open_bus(spec), open_bus(spec, can_filters=wanted)
    try:
        assert bus_traits(rx).accept is None                  # the kernel filters, the Inbox need not
        while rx.recv(0.0) is not None:
            pass
        sent = time.time()
        tx.send(_frame(0x320))
        tx.send(_frame(0x321, b"kept"))
        time.sleep(0.2)
        msg = rx.recv(0.0)                                    # nothing rejected before it: the kernel
        assert msg is not None and bytes(msg.data) == b"kept"
        assert sent - 0.001 <= msg.timestamp <= sent + 0.05, msg.timestamp - sent
        assert isinstance(kernel_drops(rx), int) and grow_receive_buffer(rx) > 0
        assert tx.recv(0.05) is None                          # no echo of its own frames
    finally:
        tx.shutdown()
        rx.shutdown()
