"""Every frame a node receives and sends, in files that existing tools read.

python-can's writers, chosen by the file's suffix:
- `.log` is candump -L; can-utils, cantools decode and canplayer read it;
- `.asc` is Vector ASCII;
- `.blf` is Vector binary logging;
- `.csv`, `.trc` and `.mf4` also work where python-can has them.

Frames carry their direction (R / T, Rx / Tx). Timestamps are `base + t`, `base` a whole second of
wall time at the start:
- lockstep: t is the node's (simulated) time at the tick that handled the frame; a replay therefore
  rebuilds every tick exactly (`exhil replay`);
- real time: t is wall time after `base`: a received frame's receive time (the kernel's, on
  udp_multicast and SocketCAN), a sent frame's tick. Frames before the node's loop began are stamped
  the same way (not with its clock's zero); the sidecar's `clock_offset` is where the node's time 0
  lies, so that a replay puts each frame on the node's own clock. The sidecar `FILE.json` records what a
replay needs: profile, scenario, controller, gains, base, period, the ticks that overran.

No file is written in the loop's process. The node's loop packs each frame into a ring of fixed
records in shared memory (time, id, flags, dlc, data; exhil/telemetry/ring.py), in the order it
handled and sent them; a writer process (exhil/judging/framelog_writer.py, started here, dying with this
process) reads the ring and does the file I/O, so a slow disk never delays a tick. No frame is lost:
in lockstep (`lossless`) a full ring makes the loop wait for the writer (simulated time has no deadline
to miss); in real time the ring holds 65 536 frames (about 10 s of the gateway's traffic) and a frame
that finds it full is counted (`lost`, in the sidecar and a warning) rather than delay a tick.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import can

from exhil_lib.errors import BadValue, NotFound
from exhil.running.helper_process import Helper, HelperError
from exhil.telemetry import shm
from exhil.telemetry.ring import HEAD, TAIL, Ring

log = logging.getLogger("exhil.judging.framelog")

# one record per frame: node time (s), arbitration id, flags (below), dlc, data length, data (CAN FD: 64)
FRAME_FIELDS = [("t", "d", 1), ("id", "I", 1), ("flags", "B", 1), ("dlc", "B", 1), ("n", "B", 1), ("data", "s", 64)]
RX, EXTENDED, REMOTE, ERROR, FD, BRS, ESI = 1, 2, 4, 8, 16, 32, 64
CAPACITY = 1 << 16
LOSSLESS_WAIT = 5.0          # s: a lockstep loop waits this long for a writer that takes nothing, then counts


class FrameLog:
    def __init__(self, paths, *, base: float | None = None, channel: str = "can0", meta: dict | None = None,
                 lossless: bool = False, capacity: int = CAPACITY):
        self.paths = [Path(p) for p in paths]
        self.base = float(int(time.time())) if base is None else base
        self.channel = channel
        self.meta = dict(meta or {})
        self.lossless = lossless
        self.count = 0               # frames written (known once closed)
        self.first_t: float | None = None
        self.lost = 0                # frames that found the ring full (real time only)
        self.waits = 0               # times the loop waited for the writer (lockstep only)
        self._wall = False           # real time: stamps on the wall clock (use_wall_clock)
        self._shift: float | None = None   # node time + shift = seconds after base, once the clock started
        self.errors: list[str] = []  # files the writer could not finish (known once closed)
        self._shm, mem = shm.create(shm.RINGS_AT + Ring.size_for(FRAME_FIELDS, capacity))
        self.ring = Ring(FRAME_FIELDS, capacity, mem, shm.RINGS_AT)
        del mem
        self._buf, self._pack, self._mask = self.ring.buffer, self.ring.pack_into, self.ring.mask
        self._size, self._ctr, self._room = self.ring.record_size, self.ring.counters, capacity - 1
        self._head = 0
        self._closed = False
        self._helper = Helper.start("exhil.judging.framelog_writer")
        try:
            reply = self._helper.call({"op": "open", "paths": [str(p) for p in self.paths], "base": self.base,
                                       "channel": channel, "shm": self._shm.name,
                                       "ring": self.ring.describe(shm.RINGS_AT)}, timeout=60)
        except HelperError as exc:
            reply = {"error": f"the frame-log writer process failed to start: {exc}"}
        try:
            self._shm.unlink()
        except OSError:
            pass
        if "error" in reply:
            self._helper.stop(timeout=5)
            self._release()
            raise BadValue(f"--log: {reply['error']}")

    # --- set by the node before its loop ----------------------------------------------------
    def use_wall_clock(self) -> None:
        """Real time: stamp with wall time (a node time given to rx/tx is turned into it)."""
        self._wall = True

    def align(self, epoch: float) -> None:
        """The node's clock has started: its time 0 is wall time `epoch` (until then frames are stamped
        with the wall time at which they were logged, less their age: what the node's stamp says)."""
        self._shift = epoch - self.base

    # --- called by the node, in its loop: no I/O here ---------------------------------------
    def rx(self, msg: can.Message, now: float) -> None:
        self._add(msg, self._stamp(now) if self._wall else now, RX)

    def tx(self, msg: can.Message, now: float) -> None:
        self._add(msg, self._stamp(now) if self._wall else now, 0)

    def _stamp(self, now: float) -> float:
        shift = self._shift
        # before the node's clock starts its time reads 0 (a frame read then: minus its age)
        return now + (shift if shift is not None else time.time() - self.base)

    def _add(self, msg: can.Message, now: float, flags: int) -> None:
        h = self._head
        if h - self._ctr[TAIL] >= self._room and not self._wait_for_room(h):
            self.lost += 1
            return
        if msg.is_extended_id:
            flags |= EXTENDED
        if msg.is_remote_frame:
            flags |= REMOTE
        if msg.is_error_frame:
            flags |= ERROR
        if msg.is_fd:
            flags |= FD | (BRS if msg.bitrate_switch else 0) | (ESI if msg.error_state_indicator else 0)
        data = msg.data
        self._pack(self._buf, (h & self._mask) * self._size, now, msg.arbitration_id, flags, msg.dlc,
                   len(data), data)
        self._head = h = h + 1
        self._ctr[HEAD] = h

    def _wait_for_room(self, h: int) -> bool:
        """The ring is full. Lockstep: wait for the writer (bounded). Real time: never wait."""
        if not self.lossless:
            return False
        self.waits += 1
        end = time.monotonic() + LOSSLESS_WAIT
        while h - self._ctr[TAIL] >= self._room:
            if time.monotonic() > end or not self._helper.alive():
                self.lossless = False
                log.warning("frame log: the writer takes no frames: frames are counted as lost from now on")
                return False
            time.sleep(0.0005)
        return True

    # --- the end ------------------------------------------------------------------------------
    def close(self, **meta) -> None:
        """The writer writes what is left and closes the files; then the sidecar is written here."""
        if self._closed:
            return
        self._closed = True
        reply = {}
        try:
            reply = self._helper.call({"op": "close"}, timeout=300)
        except HelperError as exc:
            log.warning("frame log: %s", exc)
        self._helper.stop()
        self.count = int(reply.get("frames", 0))
        self.first_t = reply.get("first_t")
        self.errors = list(reply.get("errors", []))
        for e in self.errors:
            log.warning("frame log: %s", e)
        self._release()
        if self.lost:
            log.warning("frame log: %d frames found the ring full and are not in the log", self.lost)
        self.meta.update(meta)
        self.meta.update({"base": self.base, "first_t": self.first_t, "clock_offset": self._shift or 0.0,
                          "frames": self.count, "lost": self.lost,
                          "waits": self.waits, "errors": self.errors, "format": "exhil framelog 1"})
        for p in self.paths:
            Path(str(p) + ".json").write_text(json.dumps(self.meta, indent=2, default=_plain) + "\n")

    def _release(self) -> None:
        self._buf = bytearray(self.ring.nbytes)          # a late frame goes nowhere
        self._ctr = memoryview(bytearray(64)).cast("q")
        self.lossless = False
        try:
            self.ring.release()
            self._shm.close()
        except BufferError:
            pass


def _plain(o):
    try:
        import numpy as np
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(type(o).__name__)


# what python-can's LogReader reads, by suffix
READABLE_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")
SIDECAR_KEYS = ("profile", "timing", "scenario", "controller", "gains", "feedforward")


def read_sidecar(path, *, for_replay: bool = False) -> dict:
    """A log's FILE.json (what the replay needs: the gateway's settings); {} if there is none.
    for_replay: it must hold the gateway's settings (a log written by `exhil run --log`)."""
    meta_path = Path(str(path) + ".json")
    if not meta_path.exists():
        return {}
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BadValue(f"{meta_path}: not the log's sidecar (JSON): {exc}") from None
    if not isinstance(meta, dict):
        raise BadValue(f"{meta_path}: not the log's sidecar (a JSON object)")
    missing = [k for k in SIDECAR_KEYS if k not in meta] if for_replay else []
    if missing:
        raise BadValue(f"{meta_path}: not a frame log's sidecar: no {', '.join(missing)}")
    return meta


def _frames(path: Path, limit: int | None = None) -> list[can.Message]:
    if path.suffix.lower() not in READABLE_SUFFIXES:
        raise BadValue(f"{path}: python-can reads logs ending in {', '.join(READABLE_SUFFIXES)}")
    out = []
    try:
        with can.LogReader(str(path)) as reader:
            for msg in reader:
                out.append(msg)
                if limit is not None and len(out) >= limit:
                    break
    except Exception as exc:  # noqa: BLE001 - whatever python-can's reader says of a file not of its format
        raise BadValue(f"{path}: not a {path.suffix} log python-can can read: "
                       f"{' '.join(str(exc).split())[:200] or type(exc).__name__}") from None
    return out


def check_log_file(path) -> None:
    """A log `exhil replay` can use: python-can reads its first frames, and its sidecar is there."""
    path = Path(path)
    if not read_sidecar(path, for_replay=True):
        raise NotFound(f"{path}.json (the log's sidecar) is missing: replay needs the gateway's settings")
    if not _frames(path, limit=16):
        raise BadValue(f"{path}: no frame in it")


def read_log(path) -> tuple[list[can.Message], dict]:
    """The frames of a log (any format python-can reads) and its sidecar metadata."""
    path = Path(path)
    if not path.is_file():
        raise NotFound(f"no log file {str(path)!r}")
    meta = read_sidecar(path)
    return _frames(path), meta
