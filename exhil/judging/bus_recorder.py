"""A second listener on the bus (the fault matrix, the lifecycle model test): every frame, in arrival order,
with its arrival time, read in a thread of its own (it is no part of any node's loop)."""

from __future__ import annotations

import threading
import time

from exhil_lib.busio import grow_receive_buffer, kernel_drops, open_bus
from exhil_lib.profile import BusSpec

RECORDER_RCVBUF = 64 << 20   # the listener is no part of the lockstep: it must hold what a stall of this
                             # machine leaves unread (the default buffer holds ~13 ms of the bus; this ~15 s
                             # of udp_multicast, as root: else the kernel caps it at net.core.rmem_max)


class Recorder:
    """A second listener on the bus: every frame, in arrival order, with its arrival time."""

    def __init__(self, spec: BusSpec):
        self.bus = open_bus(spec)
        grow_receive_buffer(self.bus, RECORDER_RCVBUF)
        self._dropped_at_open = kernel_drops(self.bus) or 0
        self.frames: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - the bus may go down in the bus-down case
                time.sleep(0.01)
                continue
            if msg is not None:
                self.frames.append((time.monotonic(), msg))

    def close(self) -> None:
        """Stop recording, once everything the socket still holds is in `frames`: a listener that fell
        behind (a loaded host, user-mode Linux) has the end of the run in its buffer, not yet read, and a
        recording cut there misses it (a recovery, a gateway's last status)."""
        self._stop.set()
        self._thread.join(timeout=2)
        self.drain()
        self._dropped_at_close = kernel_drops(self.bus)
        self.bus.shutdown()

    _dropped_at_close = None

    def dropped(self) -> int | None:
        """Frames the kernel dropped at the listener's socket (its buffer full: it fell behind) since it
        opened; after `close`, as it closed; None where the backend cannot say."""
        if self._dropped_at_close is not None:
            return self._dropped_at_close - self._dropped_at_open
        now = kernel_drops(self.bus)
        return None if now is None else now - self._dropped_at_open

    def drain(self, limit: int = 10_000_000) -> int:
        """Read what the socket holds now, without waiting (the reading thread must have stopped)."""
        n = 0
        while n < limit:
            try:
                msg = self.bus.recv(0.0)
            except Exception:  # noqa: BLE001 - a bus gone down holds nothing more
                break
            if msg is None:
                break
            self.frames.append((time.monotonic(), msg))
            n += 1
        return n
