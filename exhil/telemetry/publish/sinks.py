"""The loop's side of the telemetry: one sink per node, writing into shared memory, nothing else.

A node's tick calls its sink (`GatewaySink.offer`, `PlantSink.offer`, `EcuSink.on_step`): one row of
fixed layout packed into the node's row ring (`struct.pack_into` into shared memory), the ring's head
published last. No lock, no Zenoh, no logging, no file, nothing kept from one call to the next but
the row itself, and it never raises into the loop (a failure is counted). The publisher process
(pubproc.py) reads the rings and does everything else.

The row is laid out from the schema's per-tick columns (schema.py), in their order: those that change
every tick, the float64 arrays handed over as their bytes (`tobytes()`, one copy; ring.py's code D),
the f4 columns stored as f8 and u4 as i8 (the publisher casts them, as the batch always did). Not in
the row: what the publisher computes exactly from the rest (`error` = reference - position, the
float64 subtraction the gateway made; `compute`: measured after the tick, so row k carries tick
k - 1's, `compute_prev`, and the publisher holds each row back until the next one completes it; at the
end the sink hands over the last one), and the state columns that change rarely (STATE_COLUMNS, and
the ECU enable), noted when they change and filled in by the publisher for every row from that tick
on. The loop statistics' frame and error counters are sampled every COUNTERS_EVERY ticks.

What is rare goes through a second ring of fixed-size notes, written only when it happens: the state,
the node's `status()` (JSON) when what decides it changes (the state; valve states and the cycle
offset; ECU events and the gateway's liveness), and the events that carry text (a fault and its
reason, an ECU mode change and why, a valve state change). The nodes' static `config()` is handed over
once, when the sink binds. The sinks read the nodes' public accessors, never their private fields.

The ECU's operator requests (`--zenoh-commands`) come the other way through a mailbox in the same
shared memory: the ECU's tick compares one integer (the publisher's request count against its own),
and hands a new request to the ECU's operator rules as a bench request frame would be
(`EcuNode.operator_request`: the same spacing, the same refusals, echoed on the bus), then writes the
answer.

Lockstep: simulated time has no deadline to miss, so a producer whose ring is full waits for the
publisher instead of overwriting (every row of a run reaches it, even on a loaded machine; bounded: a
publisher that stops taking is given up after 2 s, and then rows are overwritten and counted). Real
time: never waits; the oldest rows are overwritten and counted (`dropped`).
"""

from __future__ import annotations

import logging
import math
import struct
import time

import numpy as np

from exhil.telemetry import schema, shm
from exhil.telemetry.ring import HEAD, TAIL, Ring

log = logging.getLogger("exhil.telemetry")

NAN = math.nan
ECU_ACTIONS = {"off": "MODE_OFF", "manual": "MODE_MANUAL", "auto": "MODE_AUTO", "estop": "ESTOP",
               "reset": "RESET", "start": "START_CYCLE", "stop": "STOP_CYCLE"}
ACTION_NAMES = list(ECU_ACTIONS.values())           # REQUEST_ACTION is an index in this list
# what the ECU did with a request (the names of role ecu.request_result's values); ANSWER_RESULT is an index here
REQUEST_RESULTS = ["DONE", "REFUSED_ESTOP_LATCHED", "REFUSED_NO_GATEWAY", "REFUSED_NOT_AUTO", "UNKNOWN_REQUEST",
                   "REFUSED_TOO_SOON", "REFUSED_CYCLE_RUNNING", "FAILED"]

# the notes: fixed-size records; a text longer than one record continues in the next (more = 1)
NOTE_TEXT = 1000
NOTE_FIELDS = [("tick", "q", 1), ("t", "d", 1), ("kind", "B", 1), ("first", "B", 1), ("more", "B", 1),
               ("n", "H", 1), ("text", "s", NOTE_TEXT)]
NOTE_STATUS, NOTE_EVENT, NOTE_STATE = 1, 2, 3
NOTE_CAPACITY = 1024
COUNTERS_EVERY = 16         # ticks: the frame and error counters are sampled this often (loop statistics)


def write_note(ring: Ring, kind: int, tick: int, t: float, payload: bytes) -> None:
    """(the loop) One note, in as many records as it needs; the head is published once, at the end."""
    h = ring.counters[HEAD]
    pack, buf, mask, size = ring.pack_into, ring.buffer, ring.mask, ring.record_size
    for i in range(0, max(len(payload), 1), NOTE_TEXT):
        chunk = payload[i:i + NOTE_TEXT]
        pack(buf, (h & mask) * size, tick, t, kind, int(i == 0), int(i + NOTE_TEXT < len(payload)), len(chunk),
             chunk)
        h += 1
    ring.counters[HEAD] = h


def read_notes(ring: Ring, partial: bytes | None = None) -> tuple[list[tuple[int, int, float, bytes]], bytes | None]:
    """(the publisher) The notes written since the last call, reassembled: [(kind, tick, t, payload)],
    and the start of a note whose last chunk is not in yet (pass it back next time; None: none). A
    note whose start the ring overwrote (real time, a publisher stalled) is skipped, not misread."""
    rec, _ = ring.take()
    out = []
    for r in rec:
        if r["first"]:
            partial = b""
        elif partial is None:
            continue                                 # the rest of a note whose start was lost
        n = int(r["n"])
        partial += bytes(r["text"])[:n].ljust(n, b"\0")      # numpy strips the trailing NULs of an S field
        if not r["more"]:
            out.append((int(r["kind"]), int(r["tick"]), float(r["t"]), partial))
            partial = None
    return out, partial


_STRUCT_CODE = {"<i8": "q", "<f8": "d", "<f4": "d", "<u1": "B", "<i1": "b", "<i2": "h", "<u4": "q"}


def stored_fields(stream: schema.Stream, derived=(), raw=()) -> list[tuple[str, str, int]]:
    """The row fields of a stream's columns, in the schema's order (f4 stored as f8, u4 as i8: a row
    of 8-byte fields packs fastest, ring.py); `raw`: the columns the loop hands over as the bytes of
    a float64 array (code D)."""
    return [(c.name, "D" if c.name in raw else _STRUCT_CODE[c.dtype], c.width)
            for c in stream.columns if c.name not in derived]


def is_raw_ok(a) -> bool:
    """Can `a.tobytes()` stand for three float64 values?"""
    return type(a) is np.ndarray and a.dtype == np.float64 and a.shape == (3,) and a.flags.c_contiguous


def as_raw(a) -> np.ndarray:
    return a if is_raw_ok(a) else np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(3))


# per tick, the gateway's row holds what changes every tick; the columns that change rarely (the state,
# STATE_COLUMNS) go through the notes when they change, and the publisher fills them in for every row
STATE_COLUMNS = ("phase", "drive", "fault", "ecu_mode", "cycle_seq")
STATE_STRUCT = struct.Struct("<BBBbhB")          # the STATE_COLUMNS, then the ECU enable
GATEWAY_DERIVED = ("compute", "error")
# the gateway's float64 arrays go in as bytes; the reference velocity and the feedforward are lists
GATEWAY_RAW = ("reference", "position", "error_rate", "error_accel", "sliding", "gain", "feedback", "command")
GATEWAY_ROW = stored_fields(schema.GATEWAY_JOINTS, GATEWAY_DERIVED + STATE_COLUMNS, GATEWAY_RAW) + [
    ("compute_prev", "d", 1)]       # the previous tick's compute (s): this tick's is measured after it
PLANT_RAW = ("position", "velocity", "joint_angle", "cap_pressure", "rod_pressure", "spool", "spool_command", "load")
PLANT_ROW = stored_fields(schema.PLANT_STATE, raw=PLANT_RAW)
ECU_ROW = [("tick", "q", 1), ("t", "d", 1)]


class _Sink:
    node_name = "?"
    ROW: list = []
    ROOM_WAIT = 2.0                 # s: a lockstep producer gives the publisher this long to make room

    def __init__(self, hub, node, capacity: int):
        self.hub = hub
        self.node = node
        self.machine = hub.machine
        rows = Ring.size_for(self.ROW, capacity)
        notes = Ring.size_for(NOTE_FIELDS, NOTE_CAPACITY)
        self._shm, mem = shm.create(shm.RINGS_AT + rows + notes)
        self.ints, self.floats = shm.views(mem)
        self.ring = Ring(self.ROW, capacity, mem, shm.RINGS_AT)
        self.notes = Ring(NOTE_FIELDS, NOTE_CAPACITY, mem, shm.RINGS_AT + rows)
        self._layout = {"shm": self._shm.name, "size": self._shm.size,
                        "rows": self.ring.describe(shm.RINGS_AT), "notes": self.notes.describe(shm.RINGS_AT + rows)}
        del mem
        # the hot path's names, bound once
        self._buf, self._pack = self.ring.buffer, self.ring.pack_into
        self._mask, self._size, self._ctr = self.ring.mask, self.ring.record_size, self.ring.counters
        self._room = capacity - 1
        self._head = 0
        self._clock = False            # not a clock: the first offer adopts the node's
        self._realtime = False
        self._blocking = False
        self.offer_errors = 0
        self.waits = 0                 # times a lockstep producer waited for the publisher to make room
        self._finished = False
        self._final: dict | None = None

    # ---------------------------------------------------------------- set-up (not in the loop)
    def layout(self) -> dict:
        return self._layout

    def config(self) -> dict:
        """The node's static configuration, as `info` shows it."""
        return {**self.node.config(), "ring_capacity": self.ring.capacity}

    def unlink(self) -> None:
        """The publisher has the segment mapped: its name can go (nothing is left behind in /dev/shm)."""
        try:
            self._shm.unlink()
        except OSError:
            pass

    def _adopt_clock(self, clock) -> None:
        """The node runs on a (new) clock: say which to the publisher, decide whether to wait for room."""
        self._clock = clock
        kind = getattr(clock, "kind", None)
        self._realtime = kind == "realtime"
        self._blocking = kind == "lockstep"
        self.floats[shm.F_PERIOD] = getattr(clock, "period", NAN) or NAN
        t0 = getattr(clock, "t0", None) if self._realtime else None
        self.floats[shm.F_T0] = NAN if t0 is None else t0
        self.ints[shm.CLOCK_KIND] = 1 if self._realtime else 2 if self._blocking else 0

    def _wait_for_room(self, h: int) -> None:
        """Lockstep, the ring full: wait for the publisher (bounded; then overwrite and count)."""
        self.waits += 1
        self.ints[shm.WAITS] = self.waits
        end = time.monotonic() + self.ROOM_WAIT
        while h - self._ctr[TAIL] >= self._room:
            if time.monotonic() > end or not self.hub.helper_alive():
                self._blocking = False          # it has stopped taking: never wait for it again
                log.warning("telemetry: the publisher takes no rows of %s: the ring overwrites from now on",
                            self.node_name)
                return
            time.sleep(0.0005)

    def _offer_failed(self) -> None:
        self.offer_errors += 1
        self.ints[shm.OFFER_ERRORS] = self.offer_errors

    # ---------------------------------------------------------------- notes (rare)
    def note(self, kind: int, tick: int, t: float, obj) -> None:
        """A status or an event (JSON), or a state (bytes), into the note ring."""
        write_note(self.notes, kind, tick, t, obj if isinstance(obj, bytes) else schema.encode_json(obj))

    def event(self, tick: int, t: float, kind: str, **data) -> None:
        self.note(NOTE_EVENT, tick, t, {"kind": kind, "t": t, **data})

    # ---------------------------------------------------------------- counters
    def counters(self) -> dict:
        """Offered by the loop, and what the publisher did with them (read from the shared memory)."""
        if self._final is not None:
            return dict(self._final)
        i = self.ints
        return {"batches": i[shm.BATCHES], "rows": i[shm.ROWS], "unwatched": i[shm.UNWATCHED],
                "put_errors": i[shm.PUT_ERRORS], "errors": i[shm.ERRORS], "offered": self._head,
                "dropped": self.ring.dropped, "pending": self._head - self.ring.tail,
                "offer_errors": self.offer_errors, "waits": self.waits}

    @property
    def put_errors(self) -> int:
        return self.counters()["put_errors"]

    @property
    def unwatched_rows(self) -> int:
        return self.counters()["unwatched"]

    # ---------------------------------------------------------------- the end of the stream
    def final(self) -> dict:
        """What the `end` event says of the node (computed here, outside the loop)."""
        return {}

    def last_status(self):
        return self.node.status()

    def finish(self) -> None:
        """The node's stream ends: a last status, then the publisher drains the rings, publishes the
        `end` event and withdraws the node; the shared memory is released."""
        if self._finished:
            return
        self._finished = True
        final = {}
        try:
            self.note(NOTE_STATUS, self._head - 1, NAN, self.last_status())
            final = self.final()
        except Exception:  # noqa: BLE001 - a node that never finished building
            log.debug("telemetry: final status of %s", self.node_name, exc_info=True)
        reply = self.hub._finish_sink(self, final)
        counters = self.counters()
        if reply and isinstance(reply.get("counters"), dict):
            counters.update(reply["counters"])
        counters["waits"], counters["offer_errors"] = self.waits, self.offer_errors
        self._final = counters
        self._detach()

    def _detach(self) -> None:
        """Later offers (a node still ticking after its stream ended) go to private memory."""
        self._buf = bytearray(self.ring.nbytes)
        self._ctr = memoryview(bytearray(64)).cast("q")
        self._blocking = False
        self.ints = memoryview(bytearray(shm.INTS * 8)).cast("q")
        self.floats = memoryview(bytearray(shm.FLOATS * 8)).cast("d")
        self.notes = Ring(NOTE_FIELDS, 1)
        try:
            self.ring.release()
            self._shm.close()
        except BufferError:                # an offer in another thread holds the memory: leave it to GC
            pass
        self.ring = Ring(self.ROW, 1)


# ---------------------------------------------------------------------------- gateway
class GatewaySink(_Sink):
    node_name = "gateway"
    ROW = GATEWAY_ROW

    def __init__(self, hub, node):
        super().__init__(hub, node, hub.ring_capacity)
        self._phase = dict(schema.PHASE_CODE)
        self._state = None          # (fault, phase, drive, ECU mode, ECU enable, cycle seq) as last noted
        self._nhist = 0
        self._feedback = None       # the controller's feedback array, once checked (float64, 3)

    def offer(self, gw, t, t_begin, cycle_time, ref, ref_velocity, command, drive) -> None:
        """One tick of the gateway: its numbers into the ring. Never blocks (but see the module
        docstring for lockstep), never raises."""
        h = self._head
        try:
            if self._blocking and h - self._ctr[TAIL] >= self._room:
                self._wait_for_room(h)
            clock = gw.clock
            if clock is not self._clock:
                self._adopt_clock(clock)
            tick = gw.tick
            meas = gw.measurements
            state = (gw.supervisor.fault, gw.command.phase, drive, meas.ecu_mode, meas.ecu_enable,
                     gw.interlock.cycle_seq)
            if state != self._state:
                self._changed(gw, tick, t, state)
            if not tick & 15:                              # COUNTERS_EVERY
                self._counters(gw)
            d = gw.controller.diagnostics
            core = gw.core
            feedback = core.feedback
            if feedback is not self._feedback:     # a law may return a new array each tick (or a list)
                feedback = self._checked_feedback(feedback)
            self._pack(self._buf, (h & self._mask) * self._size,
                       tick, t, clock.last_wake[1] if self._realtime else t_begin, cycle_time, gw.overruns,
                       ref.tobytes(), *ref_velocity, meas.tick_position.tobytes(), d.error_rate.tobytes(),
                       d.error_accel.tobytes(), d.sliding.tobytes(), d.gain.tobytes(), feedback.tobytes(),
                       *(core.feedforward_command if drive else core.feedforward.command(ref_velocity)),
                       command.tobytes(), gw.stats.last)
        except Exception:  # noqa: BLE001 - the loop never pays for telemetry
            self._offer_failed()
            return
        self._head = h = h + 1
        self._ctr[HEAD] = h

    def _checked_feedback(self, feedback):
        if is_raw_ok(feedback):
            self._feedback = feedback             # the same array next tick: no check
            return feedback
        return as_raw(feedback)

    def _adopt_clock(self, clock) -> None:
        super()._adopt_clock(clock)
        # the arrays whose bytes go in the row are float64 (3,) by construction: checked once
        gw = self.node
        d = gw.controller.diagnostics
        for name, a in (("positions", gw.measurements.tick_position), ("diagnostics.error_rate", d.error_rate),
                        ("diagnostics.error_accel", d.error_accel), ("diagnostics.sliding", d.sliding),
                        ("diagnostics.gain", d.gain), ("command", gw.command.command)):
            if not is_raw_ok(a):
                self._clock = False                 # every offer fails (counted) until it is
                raise TypeError(f"telemetry: the gateway's {name} is not a float64 array of 3")

    def _counters(self, gw) -> None:
        i = self.ints
        i[shm.FRAMES_IN] = gw.inbox.frames_in
        i[shm.FRAMES_OUT] = gw.frames_out
        i[shm.SEND_ERRORS] = gw.send_errors
        i[shm.NEUTRAL_TICKS] = gw.stats.neutral_ticks

    def _changed(self, gw, tick, t, state) -> None:
        """The state changed (rare): noted for the rows from this tick on, the new faults as events,
        and the node's status."""
        fault, phase, drive, mode, enable, seq = state
        self._state = state
        self.note(NOTE_STATE, tick, t, STATE_STRUCT.pack(self._phase.get(phase, 255), drive, fault,
                                                         -1 if mode is None else mode, -1 if seq is None else seq,
                                                         enable))
        hist = gw.supervisor.history
        while self._nhist < len(hist):
            ft, name, joint, reason = hist[self._nhist]
            self._nhist += 1
            self.event(tick, float(ft), "fault", fault=name, joint=int(joint),
                       joint_name=schema.JOINT_ORDER[joint - 1] if joint else "machine", reason=reason)
        self.note(NOTE_STATUS, tick, t, gw.status())

    def final(self) -> dict:
        gw = self.node
        st = gw.stats
        self._counters(gw)
        out = {"ticks": int(st.ticks), "last_compute": float(st.last)}
        if gw.clock is not None:
            out["loop"] = gw.loop_summary(gw.clock)
        out["faults"] = gw.supervisor.history_summary()
        return out

    def config(self) -> dict:
        return {**super().config(), "batch_period_s": self.hub.batch_period}


# ---------------------------------------------------------------------------- plant
class PlantSink(_Sink):
    node_name = "plant"
    ROW = PLANT_ROW

    def __init__(self, hub, node):
        super().__init__(hub, node, hub.ring_capacity)
        self._valve_states: list | None = None
        self._s_offset = False                  # not a cycle offset: the first offer notes the status
        self._spools = None                     # the valves' spool array, once checked

    def offer(self, plant, t) -> None:
        """The plant's true state at t (the one its sensors just sent) and what the valves apply next."""
        h = self._head
        try:
            if self._blocking and h - self._ctr[TAIL] >= self._room:
                self._wait_for_room(h)
            clock = plant.clock
            if clock is not self._clock:
                self._adopt_clock(clock)
            v = plant.valves
            vs = self._valve_states
            if (vs is None or v[0].state != vs[0] or v[1].state != vs[1] or v[2].state != vs[2]
                    or plant.cycle_offset != self._s_offset):
                self._changed(plant, t)
            tick = plant.ticks
            if not tick & 15:                              # COUNTERS_EVERY
                self._counters(plant)
            st = plant.state
            spools = plant.spools
            if spools is not self._spools:         # fault injection may hand over another array
                spools = self._checked_spools(spools)
            self._pack(self._buf, (h & self._mask) * self._size, tick, t,
                       st.positions.tobytes(), st.velocities.tobytes(), st.joint_angles.tobytes(),
                       st.cap_pressures.tobytes(), st.rod_pressures.tobytes(), st.spools.tobytes(),
                       spools.tobytes(), as_raw(plant.loads).tobytes(),      # the loads: a new array each tick
                       st.supply_pressure, st.pump_flow, st.relief_flow)
        except Exception:  # noqa: BLE001
            self._offer_failed()
            return
        self._head = h = h + 1
        self._ctr[HEAD] = h

    def _adopt_clock(self, clock) -> None:
        super()._adopt_clock(clock)
        # the arrays whose bytes go in the row: the model's state, float64 (3,) by construction, checked
        # once (the spools when they change array, the loads every tick)
        p = self.node
        st = p.state
        for name, a in (("state.positions", st.positions), ("state.velocities", st.velocities),
                        ("state.joint_angles", st.joint_angles), ("state.cap_pressures", st.cap_pressures),
                        ("state.rod_pressures", st.rod_pressures), ("state.spools", st.spools)):
            if not is_raw_ok(a):
                self._clock = False
                raise TypeError(f"telemetry: the plant's {name} is not a float64 array of 3")

    def _checked_spools(self, spools):
        if is_raw_ok(spools):
            self._spools = spools
            return spools
        return as_raw(spools)

    def _counters(self, plant) -> None:
        self.ints[shm.FRAMES_OUT] = plant.frames_out
        self.ints[shm.SEND_ERRORS] = plant.send_errors

    def _changed(self, plant, t) -> None:
        states = [v.state for v in plant.valves]
        if self._valve_states is not None:
            for j, (a, b) in enumerate(zip(self._valve_states, states)):
                if a != b:
                    self.event(plant.ticks, t, "valve", joint=schema.JOINT_ORDER[j], **{"from": a, "to": b})
        self._valve_states = states
        self._s_offset = plant.cycle_offset
        self.note(NOTE_STATUS, plant.ticks, t, plant.status())

    def final(self) -> dict:
        self._counters(self.node)
        return {"ticks": int(self.node.ticks)}


# ---------------------------------------------------------------------------- ECU
class EcuSink(_Sink):
    """The ECU's status and its events (mode changes and why); optionally operator requests.

    Requests (`excavator/<machine>/ecu/request?action=estop`, only with `commands=True`) reach the
    ECU's tick through the mailbox and go through its operator rules there, as a bench request frame
    would; the publisher replies with the answer. Who may send them is the Zenoh access control's
    business (zenoh/router-acl.json5), and the publisher answers only a query for exactly the request
    key (docs/telemetry.md)."""

    node_name = "ecu"
    ROW = ECU_ROW

    def __init__(self, hub, node):
        super().__init__(hub, node, 1024)
        self.commands = bool(hub.commands)
        self._nevents = 0
        self._s_alive = None
        self._answered = 0

    def config(self) -> dict:
        modes = getattr(self.node, "modes", {}) or {}
        return {**super().config(), "commands": self.commands,
                "actions": sorted(ECU_ACTIONS) if self.commands else [], "modes": dict(modes)}

    def on_step(self, ecu, t) -> None:
        """At the end of every ECU tick: its time, what changed (rare), a request to carry out."""
        h = self._head
        try:
            self._pack(self._buf, (h & self._mask) * self._size, ecu.ticks, t)
            self._head = h + 1
            self._ctr[HEAD] = h + 1
            if len(ecu.events) != self._nevents or ecu.gateway_alive != self._s_alive:
                self._changed(ecu, t)
            if self.commands and self.ints[shm.REQUEST_SEQ] != self._answered:
                self._carry_out(ecu, t)
        except Exception:  # noqa: BLE001
            self._offer_failed()

    def _changed(self, ecu, t) -> None:
        events = ecu.events
        while self._nevents < len(events):
            et, text = events[self._nevents]
            self._nevents += 1
            self.note(NOTE_EVENT, ecu.ticks, float(et), {"kind": "text", "t": float(et), "text": text})
        self._s_alive = ecu.gateway_alive
        self.note(NOTE_STATUS, ecu.ticks, t, ecu.status())

    def _carry_out(self, ecu, t) -> None:
        seq = self.ints[shm.REQUEST_SEQ]
        action = self.ints[shm.REQUEST_ACTION]
        result = "FAILED"
        if 0 <= action < len(ACTION_NAMES):          # < 0: withdrawn by the publisher (it timed out)
            try:
                result = ecu.operator_request(ACTION_NAMES[action], t)
            except Exception:  # noqa: BLE001
                result = "FAILED"
        self.ints[shm.ANSWER_OK] = int(result == "DONE")
        self.ints[shm.ANSWER_RESULT] = REQUEST_RESULTS.index(result) if result in REQUEST_RESULTS else len(REQUEST_RESULTS) - 1
        self.ints[shm.ANSWER_MODE] = int(getattr(ecu, "modes", {}).get(ecu.mode, -1))
        self.ints[shm.ANSWER_SEQ] = seq
        self._answered = seq
        self._changed(ecu, t)

    def final(self) -> dict:
        return {"ticks": int(self.node.ticks), "mode": self.node.mode}

    def counters(self) -> dict:
        c = super().counters()
        return {k: c[k] for k in ("batches", "rows", "unwatched", "put_errors", "errors", "offer_errors")}
