"""The embedded bus: an in-process CAN bus offered to python-can as an interface plugin.

    bus = can.Bus(interface="embedded", channel="bench")    # the `can.interface` entry point "embedded"

Buses opened on the same channel in one process see each other's frames, as python-can's `virtual`
bus does, in send order, never lost. It exists because the embedded lockstep run spends its time on the
bus: `virtual` deep-copies every frame for every receiver and takes a lock per queue operation (28 % of a
lockstep run, measured). Here a frame is delivered as the one object to every receiver (frames are not
changed once sent; the nodes build a new one each time), into a deque (its appends and pops are atomic),
and a receiver's filters (python-can's `can_filters` format, set through python-can's `_apply_filters`
hook, so `set_filters` works as on any bus) are applied at delivery, so a node never reads a frame it
would drop: `recv()` (python-can's) reads them as already filtered, and `take()` is recv(0) without its
bookkeeping, for the node's inbox (exhil_lib/busio.py). A receiver blocked in `recv(timeout)` waits on a condition that a sender
signals only when someone waits.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

from can import BusABC, CanOperationError
from can.typechecking import CanFilters

_channels: dict[Any, list["EmbeddedBus"]] = {}
_routes: dict[Any, dict] = {}      # channel -> {(sender, id, extended): the queues that take that frame}
_lock = threading.Lock()


class EmbeddedBus(BusABC):
    _routes: dict | None = None       # the channel's, once this bus has joined it

    def __init__(self, channel: Any = "embedded", can_filters: CanFilters | None = None,
                 receive_own_messages: bool = False, **kwargs: Any) -> None:
        self._accept = None
        # python-can's set_filters hands the filters to _apply_filters (below): applied at delivery
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_id = channel
        self.channel_info = f"embedded bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self._queue: collections.deque = collections.deque()     # what has arrived, oldest first
        self._waiters = 0
        self._wake = threading.Condition(threading.Lock())
        self._open = True
        with _lock:
            self._peers = _channels.setdefault(channel, [])
            self._peers.append(self)
            self._routes = _routes.setdefault(channel, {})
            self._routes.clear()                 # a new receiver: every route is decided again

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """python-can's hook for filters a backend applies itself: here at delivery (routes decided again)."""
        self._accept = self._accept_set(filters)
        if self._routes is not None:
            with _lock:
                self._routes.clear()

    @staticmethod
    def _accept_set(filters: CanFilters | None):
        """Exact-match filters as a set of (id, extended); anything else: a list of (id, mask, ext)."""
        if not filters:
            return None
        exact, masked = set(), []
        for f in filters:
            ext = f.get("extended")
            full = 0x1FFFFFFF if ext else 0x7FF
            if f["can_mask"] == full and ext is not None:
                exact.add((f["can_id"], bool(ext)))
            else:
                masked.append((f["can_id"], f["can_mask"], ext))
        return (exact, masked)

    def _wants(self, msg) -> bool:
        exact, masked = self._accept
        key = (msg.arbitration_id, msg.is_extended_id)
        if key in exact:
            return True
        for can_id, mask, ext in masked:
            if (ext is None or ext == msg.is_extended_id) and (msg.arbitration_id & mask) == (can_id & mask):
                return True
        return msg.is_error_frame

    def send(self, msg, timeout: float | None = None) -> None:
        if not self._open:
            raise CanOperationError("cannot send on a closed embedded bus")
        key = (id(self), msg.arbitration_id, msg.is_extended_id, msg.is_error_frame)
        receivers = self._routes.get(key)
        if receivers is None:                    # decided once per sender and frame ID
            receivers = tuple(peer for peer in self._peers
                              if (peer is not self or self.receive_own_messages)
                              and (peer._accept is None or peer._wants(msg)))
            self._routes[key] = receivers
        for peer in receivers:
            peer._queue.append(msg)
            if peer._waiters:
                with peer._wake:
                    peer._wake.notify()

    def take(self):
        """The oldest frame delivered to this bus and not read yet, or None at once: what `recv(0)` returns,
        without its debug log call and clock read (its filters were applied at delivery). One reader."""
        queue = self._queue
        return queue.popleft() if queue else None

    def discard_received(self) -> int:
        """Drop, unread, every frame delivered so far; returns how many."""
        queue = self._queue
        n = len(queue)
        for _ in range(n):
            queue.popleft()
        return n

    def _recv_internal(self, timeout: float | None):
        # python-can's hook behind recv(): the frames are filtered already (at delivery)
        queue = self._queue
        if queue:
            return queue.popleft(), True
        if not self._open:
            raise CanOperationError("cannot receive on a closed embedded bus")
        if timeout == 0.0:
            return None, False
        end = None if timeout is None else time.monotonic() + timeout
        with self._wake:
            self._waiters += 1
            try:
                while not queue:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return None, False
                    self._wake.wait(left)
            finally:
                self._waiters -= 1
        return queue.popleft(), True

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        with _lock:
            if self in self._peers:
                self._peers.remove(self)
            self._routes.clear()
            if not self._peers:
                _channels.pop(self.channel_id, None)
                _routes.pop(self.channel_id, None)
        super().shutdown()
