"""The frame-log writer process: `python -m exhil.judging.framelog_writer PARENT_PID` (started by
exhil/judging/framelog.py's FrameLog; never by hand).

It maps the FrameLog's ring (shared memory), opens python-can's writers for the log files, and every
10 ms writes the frames the loop has packed since, in their order, as `can.Message`s stamped
`base + node time`. On `close` (or when its parent goes: the end of its stdin) it writes what is left,
closes the files and says how many frames it wrote.
"""

from __future__ import annotations

import sys

import can

from exhil.judging.framelog import BRS, ERROR, ESI, EXTENDED, FD, REMOTE, RX
from exhil.running.helper_process import ParentLink, child_setup, leave_parent_cpus
from exhil.telemetry import shm
from exhil.telemetry.ring import Ring

PERIOD = 0.01


class Writer:
    def __init__(self, msg: dict):
        self.base = float(msg["base"])
        self.channel = msg["channel"]
        self._mm, mem = shm.attach(msg["shm"])
        self.ring = Ring.attach(mem, msg["ring"])
        del mem
        self.writers = []
        self.paths = list(msg["paths"])
        self.errors: list[str] = []
        for p in msg["paths"]:
            try:
                self.writers.append(can.Logger(p))
            except Exception as exc:
                self.stop()
                raise ValueError(f"{p}: {exc}") from None
        self.frames = 0
        self.first_t: float | None = None

    def drain(self) -> int:
        n = 0
        while True:
            rec, _ = self.ring.take(limit=self.ring.tail + 4096)
            if not len(rec):
                return n
            n += len(rec)
            if self.first_t is None:
                self.first_t = float(rec["t"][0])
            stamps = (self.base + rec["t"]).tolist()
            ids, flags, dlcs, sizes = (rec[k].tolist() for k in ("id", "flags", "dlc", "n"))
            data = rec["data"].tolist()                 # bytes, trailing NULs stripped: padded back below
            channel, writers = self.channel, self.writers
            for ts, ident, fl, dlc, size, d in zip(stamps, ids, flags, dlcs, sizes, data):
                msg = can.Message(timestamp=ts, arbitration_id=ident, is_extended_id=bool(fl & EXTENDED),
                                  is_remote_frame=bool(fl & REMOTE), is_error_frame=bool(fl & ERROR),
                                  is_fd=bool(fl & FD), bitrate_switch=bool(fl & BRS),
                                  error_state_indicator=bool(fl & ESI), dlc=dlc,
                                  data=d.ljust(size, b"\0")[:size], is_rx=bool(fl & RX), channel=channel)
                for w in tuple(writers):          # (a file that fails leaves the list)
                    try:
                        w.on_message_received(msg)
                    except Exception as exc:  # noqa: BLE001 - one file that cannot take a frame: the others go on
                        self._fail(w, exc)
            self.frames += len(rec)

    def _fail(self, writer, exc: Exception) -> None:
        """A file that cannot take a frame is closed and named in the reply; the others go on."""
        i = self.writers.index(writer)
        self.errors.append(f"{self.paths[i]}: {type(exc).__name__}: {exc}; the file ends before that frame")
        del self.writers[i], self.paths[i]
        try:
            writer.stop()
        except Exception:  # noqa: BLE001 - it failed already; what it wrote so far is what it has
            pass

    def stop(self) -> None:
        for w in self.writers:
            w.stop()
        self.writers = []


def main() -> int:
    parent = child_setup()
    link = ParentLink()
    writer = None
    wakes = 0
    while True:
        wakes += 1
        if wakes % 200 == 0:                        # a few seconds: has the loop pinned itself since?
            leave_parent_cpus(parent)
        for msg in link.poll(PERIOD):
            op = msg.get("op")
            if op == "open":
                try:
                    writer = Writer(msg)
                except Exception as exc:  # noqa: BLE001 - a file that cannot be written: say so, in one line
                    link.reply({"error": str(exc)})
                    return 1
                link.reply({"ok": True})
            elif op == "close":
                if writer is not None:
                    writer.drain()
                    writer.stop()
                link.reply({"ok": True, "frames": writer.frames if writer else 0,
                            "first_t": writer.first_t if writer else None, "errors": writer.errors if writer else []})
                return 0
        if writer is not None:
            writer.drain()
        if link.closed:                      # the parent is gone: keep what it logged
            if writer is not None:
                writer.drain()
                writer.stop()
            return 0


if __name__ == "__main__":
    sys.exit(main())
