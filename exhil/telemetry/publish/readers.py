"""What the publisher process (pubproc.py) makes of one node's shared memory: a reader per node, which
takes the node's rows and notes, builds and puts its batches, status and events, and answers its `info`
query. The gateway's and the plant's are here; the ECU's, which also relays the operator's requests, is
in ecu_reader.py.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import socket
import time

import numpy as np

from exhil.telemetry import schema, shm
from exhil.telemetry.publish.sinks import (GATEWAY_DERIVED, NOTE_EVENT, NOTE_STATE, NOTE_STATUS, STATE_COLUMNS,
                                           STATE_STRUCT, read_notes)
from exhil.telemetry.ring import Ring

log = logging.getLogger("exhil.telemetry")


def _pct(a: np.ndarray, scale: float = 1e6) -> dict:
    """p50, p99, max (numpy's linear interpolation; one sort instead of np.percentile's overhead)."""
    a = np.sort(a[np.isfinite(a)])
    n = a.size
    if n == 0:
        return {"p50": None, "p99": None, "max": None}

    def q(p):
        x = p * (n - 1)
        i = int(x)
        j = min(i + 1, n - 1)
        return float((a[i] + (a[j] - a[i]) * (x - i)) * scale)
    return {"p50": q(0.5), "p99": q(0.99), "max": float(a[-1] * scale)}


# ============================================================================ readers
class Reader:
    """One node's stream: its shared memory, its Zenoh entities, what it has published."""

    node_name = "?"

    def __init__(self, hub, msg: dict):          # hub: pubproc.Publisher
        import zenoh
        self._zenoh = zenoh
        self.hub = hub
        self.machine = hub.machine
        self.session = hub.session
        self.node_pid = int(msg.get("pid") or 0)
        self.static_config = dict(msg.get("config") or {})
        lay = msg["layout"]
        self._mm, mem = shm.attach(lay["shm"])
        self.ints, self.floats = shm.views(mem)
        self.ring = Ring.attach(mem, lay["rows"])
        self.notes = Ring.attach(mem, lay["notes"])
        del mem
        self.errors = 0
        self.put_errors = 0
        self.batches = 0
        self.published_rows = 0
        self.unwatched_rows = 0
        self.event_seq = 0
        self.epoch_ns: int | None = None
        self._finished = False
        self._last_status = -math.inf
        self._status: dict | None = None        # the node's status() as last noted
        self._status_log: list = []             # (tick, status) of the notes taken in this pump
        self._status_new = False
        self._partial = None                    # a note read in part (read_notes)
        self._events_out: collections.deque = collections.deque()
        self._matching: dict[int, bool] = {}
        self._listeners: list = []
        self.started_wall = time.time()
        k = lambda leaf: schema.key(self.machine, self.node_name, leaf)  # noqa: E731
        enc = zenoh.Encoding(schema.JSON_ENCODING)
        drop = zenoh.CongestionControl.DROP
        self.pub_status = self.session.declare_publisher(k("status"), encoding=enc, congestion_control=drop)
        self.pub_events = self.session.declare_publisher(k("events"), encoding=enc, congestion_control=drop)
        # replies go out under the node's own key, not the query's: a query for excavator/bench/*/info
        # then gets one reply per node (Zenoh's default consolidation keeps one reply per key)
        self._info_key = k("info")
        self.queryable = self.session.declare_queryable(self._info_key, self._on_info)
        self._alive_key = k("alive")
        self.token = None               # declared with the node's first status (its first tick)

    # ---------------------------------------------------------------- helpers
    def _watch(self, pub):
        """Follow whether any subscriber matches `pub` (a matching listener: no polling)."""
        key = id(pub)
        try:
            self._matching[key] = bool(pub.matching_status.matching)

            def changed(status, key=key):
                self._matching[key] = bool(status.matching)
            self._listeners.append(pub.declare_matching_listener(changed))
        except Exception:  # noqa: BLE001 - no matching status in this zenoh: always build
            self._matching[key] = True
        return pub

    def _watched(self, pub) -> bool:
        return self._matching.get(id(pub), True)

    def _batch_publisher(self, key: str):
        z = self._zenoh
        return self._watch(self.session.declare_publisher(key, encoding=z.Encoding(schema.BATCH_ENCODING),
                                                          congestion_control=z.CongestionControl.DROP))

    def _put(self, pub, payload: bytes) -> bool:
        try:
            pub.put(payload)
            return True
        except Exception:  # noqa: BLE001 - a closed session, a router gone: count, never raise
            self.put_errors += 1
            return False

    def _set_epoch(self, t: float) -> None:
        if self.epoch_ns is None:
            self.epoch_ns = time.time_ns() - int(round(t * 1e9))

    def event(self, kind: str, t: float | None, **data) -> None:
        self._events_out.append((kind, t, data))

    def _flush_events(self) -> None:
        while self._events_out:
            kind, t, data = self._events_out.popleft()
            msg = {"seq": self.event_seq, "node": self.node_name, "machine": self.machine, "kind": kind,
                   "t": t, "epoch_ns": self.epoch_ns, "wall": time.time(), **data}
            self.event_seq += 1
            self._put(self.pub_events, schema.encode_json(msg))

    def counters(self) -> dict:
        return {"batches": self.batches, "rows": self.published_rows, "unwatched": self.unwatched_rows,
                "put_errors": self.put_errors, "errors": self.errors}

    def _write_counters(self) -> None:
        i = self.ints
        i[shm.BATCHES], i[shm.ROWS], i[shm.UNWATCHED] = self.batches, self.published_rows, self.unwatched_rows
        i[shm.PUT_ERRORS], i[shm.ERRORS] = self.put_errors, self.errors

    # ---------------------------------------------------------------- notes
    def _take_notes(self) -> None:
        """The notes the loop wrote since the last pump: statuses, states and events."""
        notes, self._partial = read_notes(self.notes, self._partial)
        self._status_log = []
        for kind, tick, _, payload in notes:
            if kind == NOTE_STATE:
                self.on_state_note(tick, payload)
                continue
            try:
                obj = schema.decode_json(payload)
            except ValueError:
                self.errors += 1
                continue
            if kind == NOTE_STATUS:
                if self.token is None:
                    self.token = self.session.liveliness().declare_token(self._alive_key)
                self._status = obj
                self._status_new = True
                self._status_log.append((tick, obj))
            elif kind == NOTE_EVENT:
                self.on_event_note(obj)
        self.ints[shm.NOTES_DROPPED] = self.notes.dropped

    def on_state_note(self, tick: int, data: bytes) -> None:
        pass

    def on_event_note(self, obj: dict) -> None:
        kind = obj.pop("kind")
        t = obj.pop("t", None)
        self._set_epoch(float(t) if t is not None and math.isfinite(t) else 0.0)
        self.event(kind, t, **obj)

    def status_at(self, tick: int) -> dict | None:
        """The status noted at or before `tick` (this pump's notes, else the last one)."""
        best = None
        for k, st in self._status_log:
            if k <= tick:
                best = st
        return best if best is not None else self._status

    # ---------------------------------------------------------------- status and info
    def live(self) -> dict:
        """The status fields that change every tick (from the newest row)."""
        return {}

    def status(self) -> dict:
        return {**(self._status or {}), **self.live()}

    def _publish_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not (force or self._status_new or now - self._last_status >= self.hub.status_period):
            return
        if self._status is None and not force:
            return                              # the node has not ticked yet
        self._status_new = False
        self._last_status = now
        msg = {"node": self.node_name, "machine": self.machine, "schema": schema.SCHEMA_VERSION,
               "epoch_ns": self.epoch_ns, "wall": time.time(), **self.status(), "telemetry": self.counters()}
        self._put(self.pub_status, schema.encode_json(msg))

    def _on_info(self, query) -> None:
        try:
            with self.hub.lock:
                reply = self.info() if self._status is not None else {"error": "not ready", "node": self.node_name}
        except Exception as exc:  # noqa: BLE001
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        try:
            query.reply(self._info_key, schema.encode_json(reply),
                        encoding=self._zenoh.Encoding(schema.JSON_ENCODING))
        except Exception:  # noqa: BLE001
            self.put_errors += 1

    def info(self) -> dict:
        return {"schema": schema.SCHEMA_VERSION, "node": self.node_name, "machine": self.machine,
                "host": socket.gethostname(), "pid": self.node_pid, "publisher_pid": os.getpid(),
                "started": self.started_wall, "epoch_ns": self.epoch_ns, "run": dict(self.hub.run_info),
                "config": self.config(), "status": self.status(), "telemetry": self.counters(),
                "streams": [s.describe() for s in schema.STREAMS.values() if s.node == self.node_name],
                "keys": {leaf: schema.key(self.machine, self.node_name, leaf) for leaf in self.leaves()}}

    def config(self) -> dict:
        return dict(self.static_config)

    def leaves(self) -> list[str]:
        return ["alive", "info", "status", "events"]

    # ---------------------------------------------------------------- every wake-up
    def pump(self, final: bool = False) -> None:
        with self.hub.lock:
            # the rows up to the head read first, then the notes: the loop writes a tick's notes before
            # it publishes the tick's row, so every note of those rows is in
            limit = self.ring.head
            self._take_notes()
            self._pump(final, limit)
            self._flush_events()
            self._publish_status(force=final)
            self._write_counters()

    def _pump(self, final: bool, limit: int) -> None:
        pass

    # ECU requests (only the ECU's reader has any)
    def waiting(self) -> bool:
        return False

    def serve_requests(self) -> None:
        pass

    # ---------------------------------------------------------------- the end
    def final(self, given: dict) -> dict:
        return dict(given)

    def finish(self, given: dict) -> dict:
        """The node's stream ends: everything left is published, then an `end` event, then the token goes."""
        if self._finished:
            return self.counters()
        self._finished = True
        try:
            self._given_final = given
            self.pump(final=True)
            fin = self.final(given)
            with self.hub.lock:
                try:
                    info = self.info()
                    info.pop("status", None)
                except Exception:  # noqa: BLE001
                    info = None
                self.event("end", fin.pop("t", None), **fin, info=info, telemetry=self.counters())
                self._flush_events()
        except Exception:  # noqa: BLE001
            log.exception("telemetry: finishing %s", self.node_name)
        for obj in (*self._listeners, self.token, self.queryable, self.pub_status, self.pub_events,
                    *self._extra_entities()):
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._write_counters()
        return self.counters()

    _given_final: dict = {}

    def _extra_entities(self):
        return ()




# ---------------------------------------------------------------------------- gateway
class GatewayReader(Reader):
    node_name = "gateway"

    def __init__(self, hub, msg):
        super().__init__(hub, msg)
        self.pub_joints = self._batch_publisher(schema.GATEWAY_JOINTS.key(self.machine))
        self.pub_loop = self._watch(self.session.declare_publisher(
            schema.key(self.machine, "gateway", "loop"), encoding=self._zenoh.Encoding(schema.JSON_ENCODING),
            congestion_control=self._zenoh.CongestionControl.DROP))
        self.seq = 0
        self._last_phase = None
        self._last_fault = 0
        self._window: list = []
        self._last_loop = time.monotonic()
        self._last_wake = math.nan
        self._last_t = None
        self._last_row = None
        self._columns_stored = [c.name for c in schema.GATEWAY_JOINTS.columns
                                if c.name not in GATEWAY_DERIVED + STATE_COLUMNS]
        self._state_ticks: list[int] = []          # the ticks where the state changed ...
        self._state_values: list[tuple] = []       # ... and what it became (STATE_STRUCT)
        self._state = None                         # the newest

    def leaves(self):
        return super().leaves() + ["joints", "loop"]

    def on_state_note(self, tick: int, data: bytes) -> None:
        if len(data) != STATE_STRUCT.size:
            self.errors += 1
            return
        self._state_ticks.append(tick)
        self._state_values.append(STATE_STRUCT.unpack(data))
        self._state = self._state_values[-1]

    def _state_columns(self, ticks: np.ndarray) -> dict:
        """The state columns of these rows: what the loop noted last at or before each row's tick."""
        if not self._state_ticks:
            values = np.array([[255, 0, 0, -1, -1, 0]] * len(ticks))
        else:
            at = np.searchsorted(np.array(self._state_ticks), ticks, side="right") - 1
            values = np.array(self._state_values)[np.maximum(at, 0)]
            # what the rows after these still need: the state in effect at the next tick, and later ones
            keep = max(int(at[-1]), 0)
            del self._state_ticks[:keep], self._state_values[:keep]
        cols = {name: values[:, k] for k, name in enumerate(STATE_COLUMNS)}
        cols["ecu_enable"] = values[:, len(STATE_COLUMNS)]
        return cols

    def _extra_entities(self):
        return (self.pub_joints, self.pub_loop)

    def _pump(self, final: bool, limit: int) -> None:
        rec, first = self.ring.take(limit, keep_last=not final)
        if len(rec):
            # row k carries tick k - 1's compute time: each row's own is in the next row (the last
            # one's, at the end, in the node's final account)
            compute = np.empty(len(rec))
            compute[:-1] = rec["compute_prev"][1:]
            last = self._given_final.get("last_compute") if final else None
            compute[-1] = last if last is not None else math.nan
            if not final:
                rec, compute = rec[:-1], compute[:-1]
        n = len(rec)
        if n:
            self._last_row = rec[-1]
            self._set_epoch(float(rec["t"][0]))
            state = self._state_columns(rec["tick"])
            if self._watched(self.pub_joints):
                cols = self._columns(rec, compute, state)
                payload = schema.encode_batch(schema.GATEWAY_JOINTS, self.seq, self.ring.dropped, self.epoch_ns, cols)
                self.seq += 1
                if self._put(self.pub_joints, payload):
                    self.batches += 1
                    self.published_rows += n
            else:                               # nobody subscribed: no batch to build (the loop stats still)
                self.unwatched_rows += n
                cols = {k: rec[k] for k in ("tick", "t", "wake")}
                cols.update(state)
                cols["compute"] = compute
            self._window.append((cols["wake"], cols["compute"]))
            self._events_from_rows(cols)
        now = time.monotonic()
        if now - self._last_loop >= self.hub.loop_period or final:
            self._last_loop = now
            self._publish_loop()

    def _columns(self, rec: np.ndarray, compute: np.ndarray, state: dict) -> dict:
        cols = {name: rec[name] for name in self._columns_stored}
        cols.update(state)
        cols["compute"] = compute
        cols["error"] = rec["reference"] - rec["position"]
        nodrive = state["drive"] == 0
        masking = bool(nodrive.any())
        for name in ("error_rate", "error_accel", "sliding", "gain", "feedback"):
            a = rec[name].astype(np.float32)
            if masking:
                a[nodrive] = np.nan
            cols[name] = a
        return cols

    def _events_from_rows(self, cols: dict) -> None:
        phase, fault, t, tick = cols["phase"], cols["fault"], cols["t"], cols["tick"]
        self._last_t = float(t[-1])
        if not (phase[0] == phase[-1] == self._last_phase and (phase == phase[0]).all()):
            ph = phase.astype(np.int16)
            prevs = np.concatenate(([-1 if self._last_phase is None else self._last_phase], ph[:-1]))
            names = schema.PHASES
            for r in np.flatnonzero(ph != prevs):
                to = names[ph[r]] if 0 <= ph[r] < len(names) else str(int(ph[r]))
                frm = names[prevs[r]] if 0 <= prevs[r] < len(names) else None
                kind = {"cycle": "cycle_started", "done": "cycle_finished", "hold": "cycle_aborted"}.get(to, "phase")
                data = {"phase": to, "from": frm, "tick": int(tick[r]), "cycle_seq": int(cols["cycle_seq"][r])}
                if kind == "cycle_aborted":
                    st = self.status_at(int(tick[r])) or {}
                    data["reason"] = (st.get("cycle") or {}).get("aborted")
                self.event(kind, float(t[r]), **data)
            self._last_phase = int(phase[-1])
        if fault[-1] != self._last_fault or fault.any():
            prev = np.concatenate(([self._last_fault], fault[:-1]))
            for r in np.flatnonzero((fault == 0) & (prev != 0)):
                self.event("fault_cleared", float(t[r]), tick=int(tick[r]))
            self._last_fault = int(fault[-1])

    def _clock_kind(self) -> str | None:
        return {1: "realtime", 2: "lockstep"}.get(self.ints[shm.CLOCK_KIND])

    def _publish_loop(self) -> None:
        if self._window:
            wake = np.concatenate([w for w, _ in self._window])
            compute = np.concatenate([c for _, c in self._window])
        else:
            wake = compute = np.zeros(0)
        self._window = []
        period = self.static_config.get("period_s")
        clock = self._clock_kind()
        row = self._last_row
        out = {"node": "gateway", "machine": self.machine, "epoch_ns": self.epoch_ns, "clock": clock,
               "period_s": period, "ticks": int(row["tick"]) + 1 if row is not None else 0, "t": self._last_t,
               "window_ticks": int(wake.size), "compute_us": _pct(compute)}
        if wake.size:
            if clock == "realtime" and period:
                w = np.concatenate(([self._last_wake], wake)) if math.isfinite(self._last_wake) else wake
                if w.size > 1:
                    out["jitter_us"] = _pct(np.abs(np.diff(w) - period))
            self._last_wake = float(wake[-1])
        i = self.ints
        out.update({"overruns": int(row["overruns"]) if row is not None else 0, "frames_in": int(i[shm.FRAMES_IN]),
                    "frames_out": int(i[shm.FRAMES_OUT]), "send_errors": int(i[shm.SEND_ERRORS]),
                    "neutral_ticks": int(i[shm.NEUTRAL_TICKS])})
        out["telemetry"] = self.counters()
        if self._watched(self.pub_loop):
            self._put(self.pub_loop, schema.encode_json(out))

    def counters(self) -> dict:
        head = self.ring.head
        return {**super().counters(), "offered": head, "dropped": self.ring.dropped,
                "pending": head - self.ring.tail, "offer_errors": self.ints[shm.OFFER_ERRORS]}

    def status(self) -> dict:
        st = super().status()
        if "ecu_mode" in st:
            st["ecu_mode"] = schema.ECU_MODES.get(st["ecu_mode"], st["ecu_mode"])
        return st

    def live(self) -> dict:
        row = self._last_row
        if row is None:
            return {}
        return {"tick": int(row["tick"]), "overruns": int(row["overruns"])}

    def final(self, given: dict) -> dict:
        out = {k: v for k, v in given.items() if k != "last_compute"}
        row = self._last_row
        return {"t": self._last_t, "last_tick": int(row["tick"]) if row is not None else -1, **out}



# ---------------------------------------------------------------------------- plant
class PlantReader(Reader):
    node_name = "plant"

    def __init__(self, hub, msg):
        super().__init__(hub, msg)
        self.pub_state = self._batch_publisher(schema.PLANT_STATE.key(self.machine))
        self.seq = 0
        self._last_row = None
        self._names = [c.name for c in schema.PLANT_STATE.columns]

    def leaves(self):
        return super().leaves() + ["state"]

    def _extra_entities(self):
        return (self.pub_state,)

    def _pump(self, final: bool, limit: int) -> None:
        rec, first = self.ring.take(limit)
        if len(rec):
            self._last_row = rec[-1]
            self._set_epoch(float(rec["t"][0]))
            if self._watched(self.pub_state):
                cols = {name: rec[name] for name in self._names}
                payload = schema.encode_batch(schema.PLANT_STATE, self.seq, self.ring.dropped, self.epoch_ns, cols)
                self.seq += 1
                if self._put(self.pub_state, payload):
                    self.batches += 1
                    self.published_rows += len(rec)
            else:
                self.unwatched_rows += len(rec)

    def counters(self) -> dict:
        head = self.ring.head
        return {**super().counters(), "offered": head, "dropped": self.ring.dropped,
                "pending": head - self.ring.tail, "offer_errors": self.ints[shm.OFFER_ERRORS]}

    def live(self) -> dict:
        row = self._last_row
        if row is None:
            return {"t": None}
        return {"ticks": int(row["tick"]) + 1, "t": float(row["t"]), "frames_out": int(self.ints[shm.FRAMES_OUT]),
                "send_errors": int(self.ints[shm.SEND_ERRORS])}

    def final(self, given: dict) -> dict:
        row = self._last_row
        return {"t": float(row["t"]) if row is not None else None,
                "last_tick": int(row["tick"]) if row is not None else -1, **given}
