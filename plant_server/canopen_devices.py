"""The CANopen devices of a CANopen machine, emulated on the plant side: per cylinder one CiA 408
proportional valve and one CiA 406 position sensor (plant_server/emulated_devices.py, each built from its
EDS file in dbc/eds/), as one device set behind one receive / tick interface.

The CANopen responder stack is `durand` (CiA 301 responder nodes on python-can): NMT slave, SDO server,
heartbeat producer, EMCY producer, SYNC consumer, TPDO (synchronous, or on change) and RPDO, with PDO
mapping configured over SDO. `canopen`'s LocalNode was the other candidate; it is not used because it
sends its heartbeat through python-can periodic tasks (threads: no lockstep), has no SYNC-driven TPDO,
and does not apply a received RPDO or a remapping to its own object dictionary. durand is adapted in one
module, plant_server/durand_adapter.py (its PDOs, its scheduler, its link to the bus); the device set
installs that scheduler when it is built.

Two ways to drive it, the same objects either way:
- lockstep, no threads: the plant hands every received frame to `receive(msg)` and once a tick calls
  `frames = tick(now, positions, spool_feedback)`; it sends `frames` and applies `spool_commands`;
- a background thread: `start_thread(bus, state)` (real time, or while the gateway brings the devices up
  and nothing else drives them), `stop_thread()`.
Timers (heartbeats, event timers, inhibit times, deadlines) run on the time the caller gives: simulated
time in lockstep, the monotonic clock in the thread. `set_clock(now)` moves to another clock without a
jump in the devices' own time.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import contextmanager

import can

from dbc.canopen_map import NMT_ID, CanopenConfig
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from plant_server.durand_adapter import TickScheduler, install_scheduler, running
from plant_server.emulated_devices import EmulatedDevice, EmulatedSensor, EmulatedValve

log = logging.getLogger("exhil.plant.canopen")


class CanopenDevices:
    """All devices of a CANopen profile, behind one receive / tick interface (see the module doc)."""

    def __init__(self, cfg: CanopenConfig):
        self.cfg = cfg
        self._outbox: list[can.Message] = []
        self._wanted: dict[int, int] = {}
        self._queue: list[can.Message] = []
        install_scheduler()                     # durand's timers on each device set's own time
        self._sched = TickScheduler()
        self._offset = 0.0                      # device time = caller's time + offset
        self._last = 0.0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_in = 0
        self.frames_out = 0
        self.oversized = 0                      # frames over 8 bytes a device would have sent (none: see post)
        with self._context():
            self.devices: dict[str, EmulatedDevice] = {}
            for spec in cfg.nodes:
                cls = EmulatedValve if spec.device == "valve" else EmulatedSensor
                self.devices[spec.name] = cls(self, spec)
        self.valves = [self.devices[cfg.for_joint(j, "valve").name] for j in JOINTS]
        self.sensors = [self.devices[cfg.for_joint(j, "sensor").name] for j in JOINTS]
        self._by_id = {d.node_id: d for d in self.devices.values()}

    @contextmanager
    def _context(self):
        with self._lock, running(self._sched):
            yield

    # ---------------------------------------------------------- the devices' links (durand_adapter.Link)
    def listen(self, cob_id: int) -> None:
        self._wanted[cob_id] = self._wanted.get(cob_id, 0) + 1

    def unlisten(self, cob_id: int) -> None:
        left = self._wanted.get(cob_id, 1) - 1
        if left:
            self._wanted[cob_id] = left
        else:
            self._wanted.pop(cob_id, None)

    def post(self, node_id: int, cob_id: int, msg: bytes) -> None:
        """A device's frame, sent at the end of the tick."""
        if len(msg) > 8:                     # never a classical frame over 8 bytes (the mapping checks prevent it)
            self.oversized += 1
            log.error("node 0x%02X: a %d-byte frame for 0x%03X not sent (a classical CAN frame has 8 at most)",
                      node_id, len(msg), cob_id)
            return
        self._outbox.append(CanFrame.build(cob_id, bytearray(msg), cob_id > 0x7FF))

    def __getitem__(self, name: str) -> EmulatedDevice:
        return self.devices[name]

    # ---------------------------------------------------------- time
    def set_clock(self, now: float) -> None:
        """From now on the caller's time is `now`: the devices' own time goes on without a jump."""
        with self._lock:
            self._offset = self._last - now

    def _device_time(self, now: float) -> float:
        t = now + self._offset
        if t < self._last - 1e-6:              # the caller's clock was replaced without set_clock
            self._offset += self._last - t
            t = self._last
        return t

    # ---------------------------------------------------------- lockstep interface
    def wants(self, msg: can.Message) -> bool:
        return (not msg.is_error_frame and not msg.is_remote_frame and not msg.is_extended_id
                and msg.arbitration_id in self._wanted)

    def receive(self, msg: can.Message) -> bool:
        """Queue a frame for the devices (handled at the next tick); False if no device listens to its ID."""
        if not self.wants(msg):
            return False
        with self._lock:
            self._queue.append(msg)
        return True

    def tick(self, now: float, positions=None, spool_feedback=None) -> list[can.Message]:
        """Handle the queued frames and the timers at `now`, with the cylinder positions (m) and the spool
        positions (normalised) of this instant; returns the frames the devices send."""
        with self._context():
            t = self._device_time(now)
            self._last = t
            for i, d in enumerate(self.sensors):
                d.update_inputs(t, None if positions is None else float(positions[i]))
            for i, d in enumerate(self.valves):
                d.update_inputs(t, None if spool_feedback is None else float(spool_feedback[i]))
            queue, self._queue = self._queue, []
            for msg in queue:
                self._dispatch(msg, t)
            self._sched.run_until(t)
            for d in self.devices.values():
                d.on_tick(t)
            out, self._outbox = self._outbox, []
        self.frames_out += len(out)
        return out

    def _dispatch(self, msg: can.Message, t: float) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        self.frames_in += 1
        for d in self.devices.values():
            d._now = t
            cb = d.link.subs.get(cob)
            if cb is None:
                continue
            d.on_frame(cob, data, t)
            try:
                cb(cob, data)
            except Exception:                   # noqa: BLE001 - a bad frame must not stop the machine
                log.exception("%s: frame 0x%03X %s", d.name, cob, data.hex())
            if cob == NMT_ID:
                d.on_nmt_command(data)

    @property
    def spool_commands(self) -> list[float]:
        """What each valve's spool is commanded to, boom, arm, bucket (normalised; 0 = neutral)."""
        with self._lock:
            return [v.spool_command for v in self.valves]

    # ---------------------------------------------------------- thread interface
    def serve(self, bus: can.BusABC, state=None, *, until=None, period: float = 0.001, other=None) -> None:
        """Run the devices on `bus` in this thread until `until()` or `stop_thread()`: answer each frame
        at once, tick the timers every `period`. `state()` gives (positions, spool feedback); `other(msg)`
        gets every frame no device listens to."""
        t0 = time.monotonic()
        self.set_clock(0.0)
        next_tick = t0
        while not self._stop.is_set() and (until is None or not until()):
            msg = bus.recv(max(0.0, min(next_tick - time.monotonic(), 0.05)))
            mine = False
            while msg is not None:
                if self.receive(msg):
                    mine = True
                elif other is not None:
                    other(msg)
                msg = bus.recv(0.0)
            now = time.monotonic()
            if mine or now >= next_tick:
                pos, fb = state() if state is not None else (None, None)
                for frame in self.tick(now - t0, pos, fb):
                    try:
                        bus.send(frame, timeout=0.01)
                    except (can.CanError, OSError) as exc:
                        log.warning("canopen devices: could not send 0x%03X: %s", frame.arbitration_id, exc)
                if now >= next_tick:
                    next_tick = next_tick + period if now - next_tick < period else now + period

    def start_thread(self, bus: can.BusABC, state=None, *, period: float = 0.001, other=None) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, args=(bus, state), daemon=True,
                                        kwargs={"period": period, "other": other}, name="exhil-canopen-devices")
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        self._stop.clear()

    # ---------------------------------------------------------- fault injection (any thread)
    def inject(self, node: str, action: str, **kw) -> None:
        """Fault injection by name (the fault matrix): stop_heartbeat, resume_heartbeat, emcy (code=),
        enter_pre_operational, leave_active (to=), abort_sdo (index=, sub=, code=), wrong_identity
        (vendor=, product=, revision=), go_silent."""
        with self._context():
            getattr(self.devices[node], action)(**kw)

    def describe(self) -> list[dict]:
        with self._lock:
            return [d.describe() for d in self.devices.values()]



__all__ = ["CanopenDevices", "EmulatedDevice", "EmulatedSensor", "EmulatedValve"]
