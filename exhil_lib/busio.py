"""Opening a python-can bus from a `BusSpec`, and the node's inbox.

A node gets a `can.BusABC` and never asks which backend it is (virtual, udp_multicast, socketcan,
a vendor adapter). The few backend differences that matter are handled here:
- kernel filters where the backend has them (socketcan), Python-side filtering elsewhere;
- `bitrate` only for adapters that set it (socketcan's bitrate belongs to `ip link`).
Only python-can's public interface is used (recv, send, fileno, the filters; hil_tests/
test_python_can_contract.py checks what is relied on): what `open_bus` knows of a bus and the bus object
does not say (the frames its node reads, receive times, echoes) it keeps beside it (`bus_traits`).
"""

from __future__ import annotations

import errno
import math
import os
import socket
import struct
import time
import weakref
from dataclasses import dataclass
from typing import Callable

import can

from exhil_lib.embedded_bus import EmbeddedBus
from exhil_lib.profile import BusSpec

# python-can backends that take the bitrate from the bus configuration, not from the kernel
_NO_BITRATE = {"virtual", "embedded", "udp_multicast", "socketcan", "socketcand"}
# buses that live in one process (the nodes of one run share them; they do not cross processes)
IN_PROCESS = frozenset({"embedded", "virtual"})
# backends that filter what a node reads themselves (the kernel for socketcan, delivery for embedded)
_FILTERING = frozenset({"socketcan", "embedded"})
# backends whose frames carry the kernel's receive time on the wall clock (SO_TIMESTAMPNS, CLOCK_REALTIME):
# a node can tell when a frame arrived, however late it reads it. A vendor adapter's timestamps are on
# its own clock (hardware time since the adapter started), so no other backend's are taken for one.
KERNEL_STAMPED = frozenset({"udp_multicast", "socketcan"})
# backends on which a node receives its own frames back (multicast loopback delivers a datagram to every
# socket of the group on this host, the sender's too; python-can does not filter them out)
ECHOES_OWN = frozenset({"udp_multicast"})

# A socket's default receive buffer (net.core.rmem_default, about 200 KB) holds a few hundred SocketCAN
# frames, some 40 ms of a full 1 Mbit/s bus, and about 13 ms of this bench's udp_multicast traffic: a
# node stalled longer than that loses frames (a counter gap, a fault) instead of reading them late. Ask
# for more; without CAP_NET_ADMIN the kernel caps the request at net.core.rmem_max (docs/hardware.md
# says how to raise it).
SOCKETCAN_RCVBUF = 1 << 20
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")


def _dup_socket(bus: can.BusABC) -> socket.socket | None:
    """The bus's socket, through a duplicate of its public `fileno()` (the same socket: an option set on
    the duplicate is set on the bus's); None where the backend has none (embedded, virtual)."""
    try:
        return socket.socket(fileno=os.dup(bus.fileno()))
    except (OSError, NotImplementedError, AttributeError, ValueError):
        return None


def grow_receive_buffer(bus: can.BusABC, size: int = SOCKETCAN_RCVBUF) -> int:
    """Enlarge the receive buffer of a SocketCAN (or udp_multicast) bus; returns what the kernel granted
    (bytes; 0: the backend has no socket to grow)."""
    sock = _dup_socket(bus)
    if sock is None:
        return 0
    try:
        for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, size)
                break
            except OSError:
                continue
        try:
            return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except OSError:
            return 0
    finally:
        sock.close()


# Linux hands a multicast datagram to every socket bound to its port that joined *any* group
# (IP_MULTICAST_ALL, on by default), and python-can binds every udp_multicast socket to one port
# (43113): two benches on two groups of one host would hear each other's frames. Off, a socket
# receives only the groups it joined itself: a group is a bench.
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)


def receive_own_group_only(bus: can.BusABC) -> bool:
    """Make a udp_multicast bus receive only the group it joined (Linux; True if set). Through the
    bus's public `fileno()`: the option is set on a duplicate of its socket, which shares it."""
    sock = _dup_socket(bus)
    if sock is None:
        return False
    try:
        if sock.family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
        else:
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        return True
    except OSError:                       # not Linux, or a kernel without the option
        return False
    finally:
        sock.close()


def drop_what_came_before(bus: can.BusABC, most: int = 100_000) -> int:
    """Empty a freshly opened bus's socket: python-can binds and joins before IP_MULTICAST_ALL can be
    turned off, and any group's datagram on the port that came in between is queued already (a listener
    opened beside a running bench on another group heard 2 of its frames). Nothing a node relies on is
    lost: it has read nothing yet. Returns how many frames were dropped."""
    n = 0
    while n < most and bus.recv(0.0) is not None:
        n += 1
    return n


_SO_MEMINFO = 55            # Linux: the socket's memory counters (struct sk_meminfo), its drops last
_SK_MEMINFO_DROPS = 8


def kernel_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped at this bus's socket because its receive buffer was full (sk_drops; a
    SocketCAN raw socket and a UDP one alike), since the socket was opened; None where the backend has
    no socket or the kernel no SO_MEMINFO. Read through a duplicate of the public `fileno()`. (python-can
    reads each frame with room for its timestamp alone, so SO_RXQ_OVFL's per-frame count would be cut.)"""
    sock = _dup_socket(bus)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * 16)
        n = len(raw) // 4
        return struct.unpack(f"{n}I", raw[:4 * n])[_SK_MEMINFO_DROPS] if n > _SK_MEMINFO_DROPS else None
    except OSError:
        return None
    finally:
        sock.close()


def kernel_stamps_on(timeout: float = 0.5) -> socket.socket | None:
    """A socket that asks the kernel for receive stamps, returned once the kernel stamps what it receives
    at arrival (None if it did not within `timeout`, or where there is no loopback to probe on). Keep it
    open while the bus's socket is made, then close it.

    Linux takes a packet's receive time only while some socket asks for it, and when the first one asks
    it turns that on through deferred work (a static key flipped from a work queue): a frame that arrives
    in between is stamped when it is read, and a frame read late then looks fresh (the Inbox's receive
    times, the stale discard). While this socket holds the stamps on, the bus's socket asks for them with
    no deferral. The probe: a datagram to itself on 127.0.0.1, read 2 ms later; stamped at arrival, its
    time is before the read's."""
    deadline = time.monotonic() + timeout
    try:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    except OSError:
        return None
    try:
        rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(timeout)
        address = rx.getsockname()
        while True:
            rx.sendto(b"?", address)
            time.sleep(0.002)
            before_read = time.time()
            _, ancillary, _, _ = rx.recvmsg(8, socket.CMSG_SPACE(_TIMESPEC.size))
            stamped = [_TIMESPEC.unpack_from(data) for level, kind, data in ancillary
                       if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS]
            if stamped and stamped[0][0] + stamped[0][1] * 1e-9 < before_read - 0.001:
                return rx
            if time.monotonic() > deadline:
                rx.close()
                return None
    except OSError:
        rx.close()
        return None


@dataclass(frozen=True)
class BusTraits:
    """What `open_bus` knows of a bus it opened and the bus object does not say: kept here, beside the
    bus (a python-can object is not ours to add attributes to)."""
    accept: frozenset | None = None     # (id, extended) the node reads, filtered by the Inbox; None: all
    kernel_stamped: bool = False        # its frames carry the kernel's receive time (KERNEL_STAMPED)
    echoes_own: bool = False            # it hands the node its own frames back (ECHOES_OWN)


_UNKNOWN = BusTraits()
_traits: "weakref.WeakKeyDictionary[can.BusABC, BusTraits]" = weakref.WeakKeyDictionary()


def bus_traits(bus: can.BusABC) -> BusTraits:
    """The traits `open_bus` recorded for `bus`; a bus opened another way: none (everything read, no
    receive times, no echoes)."""
    return _traits.get(bus, _UNKNOWN)


def open_bus(spec: BusSpec, *, can_filters: list[dict] | None = None, receive_own_messages: bool = False,
             listen_only: bool = False) -> can.BusABC:
    kwargs = dict(spec.options)
    if spec.interface not in _NO_BITRATE:
        kwargs.setdefault("bitrate", spec.bitrate)
    if spec.fd:
        kwargs["fd"] = True
    # Only SocketCAN (in the kernel) and the embedded bus (at delivery) filter themselves. python-can
    # filters every other backend in Python, and its
    # recv(timeout=0) then returns None on the first frame a filter rejects, even with more queued: a
    # filtered node would read one frame a tick and fall ever further behind. There the Inbox filters.
    accept = None
    if can_filters and spec.interface in _FILTERING:
        kwargs["can_filters"] = can_filters
    elif can_filters:
        accept = frozenset((f["can_id"], bool(f.get("extended", False))) for f in can_filters)
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    if spec.interface == "virtual":
        kwargs.setdefault("preserve_timestamps", False)
    if listen_only and spec.interface not in (*IN_PROCESS, "udp_multicast", "socketcan"):
        kwargs.setdefault("listen_only", True)   # vendor adapters: the controller itself stays silent
    # receive stamps on before the bus's socket asks for them (kernel_stamps_on), held until it has
    stamps = kernel_stamps_on() if spec.interface in KERNEL_STAMPED else None
    try:
        bus = can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
        _traits[bus] = BusTraits(accept, spec.interface in KERNEL_STAMPED, spec.interface in ECHOES_OWN)
        if spec.interface == "udp_multicast" and receive_own_group_only(bus):
            drop_what_came_before(bus)
        grow_receive_buffer(bus)           # every backend with a socket (socketcan, udp_multicast)
        return bus
    except OSError as exc:
        hint = ""
        if spec.interface == "socketcan":
            hint = (f" (is {spec.channel} up? `ip link add dev {spec.channel} type vcan && ip link set up "
                    f"{spec.channel}` on a bench; `exhil uml -- ...` where the kernel has no SocketCAN)")
        raise can.CanInitializationError(f"cannot open {spec}: {exc}{hint}") from exc
    finally:
        if stamps is not None:
            stamps.close()


# SocketCAN answers ENOBUFS when the interface's transmit queue is full (a slow reader, a busy kernel):
# python-can raises it at once, whatever the timeout, because select() said the socket was writable
_QUEUE_FULL = {errno.ENOBUFS, errno.EAGAIN}
_RETRY_SLEEP = 0.0001


def queue_full(exc: BaseException) -> bool:
    for e in (exc, exc.__cause__):
        if e is not None and (getattr(e, "error_code", None) in _QUEUE_FULL or getattr(e, "errno", None) in _QUEUE_FULL):
            return True
    return False


def send_frame(bus: can.BusABC, msg: can.Message, timeout: float) -> None:
    """`bus.send(msg, timeout)`, where a full transmit queue is waited for up to `timeout` like a socket
    that is not writable, instead of failing at once; other errors, and a queue still full, raise."""
    deadline = None                       # read the clock only once the queue is found full (1 kHz path)
    while True:
        try:
            bus.send(msg, timeout=timeout)
            return
        except (can.CanError, OSError) as exc:
            if not queue_full(exc):
                raise
            now = time.monotonic()
            deadline = now + timeout if deadline is None else deadline
            if now + _RETRY_SLEEP > deadline:
                raise
        time.sleep(_RETRY_SLEEP)


def socketcan_available(channel: str = "vcan0") -> bool:
    """True if this kernel has SocketCAN and `channel` exists."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


FINAL_SPIN = 10e-6      # s before a deadline where read_until stops polling the bus and watches the clock


class Inbox:
    """Reads frames from a bus, decodes them through the contract and hands them to a node.

    `drain()` takes what has arrived (bounded, so a flood cannot hold the loop); `wait()` blocks until
    a predicate holds (the lockstep trigger). Frames are stamped with the node's clock time `now`; in real
    time on a backend with the kernel's receive times (`use_receive_times`), with the time each frame
    arrived, on the node's clock: a frame read late is not taken for a fresh one.
    """

    def __init__(self, bus: can.BusABC, contract, on_frame: Callable, *, max_frames_per_drain: int = 256):
        self.bus = bus
        self.contract = contract
        self.on_frame = on_frame
        self.max_frames = max_frames_per_drain
        self.frames_in = 0
        self.unknown_frames = 0
        self.error_frames = 0
        self.receive_errors = 0
        self.last_error: str | None = None
        self.frame_log = None          # exhil.judging.framelog.FrameLog: every frame handled, for tools and replay
        traits = bus_traits(bus)
        self.accept = traits.accept    # the frames this node reads where the backend does not filter (open_bus)
        self.echoes_own = traits.echoes_own     # the bus hands the node its own frames back
        self.ignored = 0
        self.skipped = 0               # frames of messages the node routed to nobody
        self._routes: dict = {}        # (id, extended) -> handler(msg, now): see route()
        # the frames carry the kernel's receive time (wall clock): see open_bus and use_receive_times
        self.kernel_stamped = traits.kernel_stamped
        self.receive_times = False
        self.on_backlog_dropped: Callable[[], None] | None = None   # the node's receivers start new sequences
        # with receive times: a frame that arrived more than `stall_after` after the node's last tick
        # (`last_tick`, node time, set by its loop) came while the node was stalled: it sent nothing for that
        # long (its valves are at neutral by their own timeout), and its own socket may have dropped frames
        # meanwhile (a full buffer). Its receivers start new sequences at each such frame
        # (on_backlog_dropped), as after a silence; from the node's next tick on, frames are checked again
        self.stall_after = math.inf
        self.last_tick = -math.inf
        self.backlog_frames = 0        # frames that came during a stall
        self.discarded = 0             # frames dropped unread as stale (queued before the loop began)
        self.caught_up = 0             # frames read after a deadline had passed (a late tick's input)
        self.drops_at_start: int | None = None    # frames the kernel dropped before the loop began
        self.drops_at_end: int | None = None      # ... up to the end of the loop (NodeRuntime.run)
        self._held = None              # the first present frame a discard read: the next read returns it
        # Frames are read through python-can's public `recv()` (its software filters are never set: see
        # open_bus). The embedded bus is ours: `take()` is its recv(0) without the debug log call and the
        # clock read (it filters at delivery), the inbox's drain of an in-process bus.
        self._bus_recv = bus.recv
        self._take = bus.take if isinstance(bus, EmbeddedBus) else None

    def use_receive_times(self, on: bool) -> bool:
        """Stamp frames with their receive time (real time) where the backend's frames carry the kernel's;
        returns whether they are. Lockstep stamps with simulated time: the same frames on the same tick."""
        self.receive_times = bool(on) and self.kernel_stamped
        return self.receive_times

    def discard_pending(self, max_frames: int = 1_000_000, max_time: float = 0.5) -> int:
        """Drop every frame that arrived before now, unread: what queued while the node was being built
        (or stalled before its loop) is stale, and a receive buffer that overflowed meanwhile holds gaps.

        With the kernel's receive times (udp_multicast, SocketCAN) by those: every frame received before
        this call, however long reading them takes (a loaded host reads a backlog slowly, and the frames
        that arrive meanwhile are the present: the first of them is kept for the node's first read).
        Elsewhere whatever is queued now (the embedded bus), or until the queue is empty (bounded by
        `max_time`). The node's receivers then start new counter sequences (`on_backlog_dropped`)."""
        n = 0
        if self._take is not None:                    # in-process: what has been delivered so far
            n = self.bus.discard_received()
        elif self.kernel_stamped:
            cut = time.time()
            while n < max_frames:
                msg = self._recv(0.0)
                if msg is None:
                    break
                if msg.timestamp >= cut:
                    self._held = msg
                    break
                n += 1
        else:
            end = time.monotonic() + max_time
            while n < max_frames and self._recv(0.0) is not None:
                n += 1
                if not n % 256 and time.monotonic() > end:
                    break
        self.discarded += n
        if self.drops_at_start is None:
            self.drops_at_start = kernel_drops(self.bus)
        if n and self.on_backlog_dropped is not None:
            self.on_backlog_dropped()
        return n

    def drop_counts(self) -> dict:
        """Frames the kernel dropped at this node's socket: before its loop began, and since (None: the
        backend cannot say)."""
        now = kernel_drops(self.bus)
        if now is None:
            now = self.drops_at_end             # the bus is closed: what it said when the loop ended
        start = self.drops_at_start
        return {"at_start": start, "in_loop": None if now is None or start is None else now - start}

    def route(self, codec, handler) -> None:
        """Hand the frames of one message to `handler(msg, now)` itself, undecoded (the node decodes
        them on its fast path, dbc/fastpath.py); handler None: the node does not read them (counted)."""
        self.route_id(codec.frame_id, codec.message.is_extended_frame, handler)

    def route_id(self, frame_id: int, extended: bool, handler) -> None:
        """The same, by identifier (a frame the contract has no codec for: a CANopen SYNC)."""
        self._routes[(frame_id, bool(extended))] = handler if handler is not None else self._skip

    def _skip(self, msg: can.Message, now: float) -> None:
        self.skipped += 1

    def _handle(self, msg: can.Message, now: float) -> None:
        key = (msg.arbitration_id, msg.is_extended_id)
        accept = self.accept
        if accept is not None and key not in accept and not msg.is_error_frame:
            self.ignored += 1
            return
        self.frames_in += 1
        if self.frame_log is not None:
            self.frame_log.rx(msg, now)
        if msg.is_error_frame:
            self.error_frames += 1
            self.on_frame(None, msg, now)
            return
        handler = self._routes.get(key)
        if handler is not None:
            handler(msg, now)
            return
        frame = self.contract.decode(msg)
        if frame is None:
            self.unknown_frames += 1
        self.on_frame(frame, msg, now)

    def handle_decoded(self, msg: can.Message, now: float) -> None:
        """A routed frame its reader refused, on the path of a frame without a route: decoded by the
        contract, then the node's on_frame (it was counted and logged as it came in)."""
        frame = self.contract.decode(msg)
        if frame is None:
            self.unknown_frames += 1
        self.on_frame(frame, msg, now)

    # one frame that someone else read off the bus (a bring-up served before the loop, a replay), handled
    # as drain() handles each: the same function, no extra call on a frame's path
    handle = _handle

    # ---------------------------------------------------------------- real time, between ticks
    def read_until(self, deadline: float, clock: Callable[[], float], now: Callable[[], float],
                   poll: float = 0.0) -> int:
        """Real time: between ticks, in the loop's own thread, handle each frame as it arrives until
        `deadline` (on `clock`), blocked meanwhile in the backend's select() on its socket (a queue for
        the virtual bus). No reader thread: the tick finds every frame that arrived before it already
        decoded and handed to the node, and nothing else in the process takes the GIL from the loop.
        Frames are stamped with `now()`, the node's clock when each arrived (their receive time, with
        `use_receive_times`). The last `poll` seconds before the deadline the bus is polled instead (the
        loop does not sleep, so it does not wake late). Past the deadline (a late tick: the host stalled
        the loop) it reads on without waiting until it has what arrived before then (`catch_up`): a tick
        never decides on less than what had come, however slow the host."""
        n = 0
        stamped = self.receive_times
        offset = time.time() - now() if stamped else 0.0    # wall clock - node clock
        stalled = self.last_tick + self.stall_after         # a frame that came after this: during a stall
        while True:
            remaining = deadline - clock()
            if remaining <= 0.0:
                return n + self.catch_up(now)
            errors = self.receive_errors
            wait = remaining - poll
            msg = self._recv(wait if wait > 0.0 else 0.0)
            if msg is None:
                if self.receive_errors != errors:          # a bus that has gone down must not spin
                    time.sleep(min(max(deadline - clock(), 0.0), 0.001))
                elif wait <= 0.0 and deadline - clock() < FINAL_SPIN:
                    # the last few us on the clock alone: a poll (a syscall, ~3 us here) would end late
                    while clock() < deadline:
                        pass
                    return n
                continue
            if stamped:
                t = msg.timestamp - offset
                if t > stalled:
                    self._backlog()
                self._handle(msg, t)
            else:
                self._handle(msg, now())
            n += 1

    def _backlog(self) -> None:
        self.backlog_frames += 1
        if self.on_backlog_dropped is not None:
            self.on_backlog_dropped()

    max_catch_up = 100_000          # frames one catch-up reads at most (a guard: the receive times end it)

    def catch_up(self, now: Callable[[], float]) -> int:
        """Handle, without waiting, every frame that arrived before this call: with receive times up to
        the first frame received after it (so a flood cannot hold it), else at most `max_frames`."""
        n = 0
        if self.receive_times:
            cut = time.time()
            offset = cut - now()
            stalled = self.last_tick + self.stall_after
            limit = self.max_catch_up
            while n < limit:
                msg = self._recv(0.0)
                if msg is None:
                    break
                t = msg.timestamp
                if t - offset > stalled:
                    self._backlog()
                self._handle(msg, t - offset)
                n += 1
                if t >= cut:
                    break
        else:
            while n < self.max_frames:
                msg = self._recv(0.0)
                if msg is None:
                    break
                self._handle(msg, now())
                n += 1
        self.caught_up += n
        return n

    def _recv(self, timeout: float) -> can.Message | None:
        if self._held is not None:
            msg, self._held = self._held, None
            return msg
        try:
            return self._bus_recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:  # a broken frame or a bus going down
            self._receive_error(exc)
            return None

    def _receive_error(self, exc: BaseException) -> None:
        self.receive_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"

    def drain(self, now: float, until: Callable[[], bool] | None = None) -> int:
        """Handle the frames that have arrived (at most `max_frames`; stop early once `until()`)."""
        n = 0
        take = self._take
        if take is not None:               # the embedded bus: its frames taken without recv's bookkeeping
            handle, limit = self._handle, self.max_frames
            while n < limit:
                msg = take()
                if msg is None:
                    break
                handle(msg, now)
                n += 1
                if until is not None and until():
                    break
            return n
        stamped = self.receive_times
        offset = time.time() - now if stamped else 0.0    # receive times on the node's clock (real time)
        stalled = self.last_tick + self.stall_after
        recv, handle, limit = self._bus_recv, self._handle, self.max_frames
        while n < limit:
            msg = self._held                  # (_recv inlined: a call less per frame)
            if msg is not None:
                self._held = None
            else:
                try:
                    msg = recv(0.0)
                except (can.CanError, OSError, ValueError) as exc:
                    self._receive_error(exc)
                    break
                if msg is None:
                    break
            if stamped:
                t = msg.timestamp - offset
                if t > stalled:
                    self._backlog()
                handle(msg, t)
            else:
                handle(msg, now)
            n += 1
            if until is not None and until():
                break
        return n

    def wait(self, predicate: Callable[[], bool], now: Callable[[], float], timeout: float,
             idle: Callable[[], None] | None = None, idle_every: float = 0.1) -> bool:
        """Read until `predicate()` holds (True) or `timeout` s pass (False); `idle()` is called every
        `idle_every` s of waiting (a node that waits for its peers keeps announcing itself)."""
        start = time.monotonic()
        end = start + timeout
        next_idle = start + idle_every
        while not predicate():
            t = time.monotonic()
            remaining = end - t
            if remaining <= 0:
                return False
            if idle is not None and t >= next_idle:
                idle()
                next_idle = t + idle_every
            msg = self._recv(min(remaining, 0.05, idle_every))
            if msg is not None:
                self._handle(msg, now())
        return True
