"""The telemetry publisher process: `python -m exhil.telemetry.pubproc PARENT_PID` (started by
`Telemetry`, publisher.py; never by hand).

It owns the Zenoh session. It maps each node sink's shared memory (sinks.py), wakes every 10 ms in
real time (half a period away from the loop's deadlines, so that its work falls in the loop's idle
time on a shared core) or every 50 ms of wall time in lockstep, takes the new rows, builds the columns,
encodes one batch per stream (schema.py) and puts it with congestion control DROP; it publishes the
loop statistics (10 Hz), the status (1 Hz and on every change the loop notes), the events, and answers
the `info` queries. No batch is built for nobody: while no subscriber matches a stream (a matching
listener says so), its rows are taken and counted (`unwatched`). With `commands`, it declares the
ECU's request queryable, answers only a query for exactly its key (a wildcard or overlapping key
expression is refused in one line), and relays each request through the ECU sink's mailbox; on a
client of a router it first checks that the router does not forward this identity's command queries
(`probe_router_access`), and refuses to open otherwise.

It reads commands from its parent on stdin (helper_process.py): open, bind, run, finish, flood,
close; the end of stdin (the parent closed it or died) ends every stream still open, from what the
shared memory holds, and the process.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import socket
import sys
import threading
import time

import numpy as np

from exhil.helper_process import ParentLink, child_setup, leave_parent_cpus
from exhil.telemetry import schema, shm
from exhil.telemetry.ring import Ring
from exhil.telemetry.sinks import (ACTION_NAMES, ECU_ACTIONS, GATEWAY_DERIVED, NOTE_EVENT, NOTE_STATE, NOTE_STATUS,
                                   REQUEST_RESULTS, STATE_COLUMNS, STATE_STRUCT, read_notes)

log = logging.getLogger("exhil.telemetry")

REQUEST_TIMEOUT = 2.0        # s: a request the ECU has not carried out by then is refused ("ECU not running")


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


# ============================================================================ the process
class Publisher:
    def __init__(self, link: ParentLink, parent: int):
        self.link = link
        self.parent = parent
        self.session = None
        self.readers: dict[str, "_Reader"] = {}
        self.lock = threading.RLock()          # Zenoh's threads (queries) against this one
        self.run_info: dict = {}
        self.access: str | None = None         # who may command, as the parent checked it (access.py)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.wakes = 0

    # ---------------------------------------------------------------- commands from the parent
    def handle(self, msg: dict) -> bool:
        """One command; False: the process ends."""
        op = msg.get("op")
        try:
            if op == "open":
                self._open(msg)
            elif op == "bind":
                self._bind(msg)
            elif op == "run":
                with self.lock:
                    self.run_info = dict(msg.get("info") or {})
                self.link.reply({"ok": True})
            elif op == "finish":
                r = self.readers.pop(msg["node"], None)
                counters = r.finish(msg.get("final") or {}) if r is not None else None
                self.link.reply({"ok": True, "counters": counters})
            elif op == "flood":
                self.link.reply(self._flood(msg["key"], int(msg["count"]), int(msg["size"])))
            elif op == "close":
                self.close()
                self.link.reply({"ok": True})
                return False
            else:
                self.link.reply({"error": f"unknown op {op!r}"})
        except Exception as exc:  # noqa: BLE001 - say it to the parent, stay up
            log.exception("telemetry publisher: %s", op)
            self.link.reply({"error": f"{type(exc).__name__}: {exc}"})
        return True

    def _open(self, msg: dict) -> None:
        from exhil.telemetry.config import ZenohSettings, open_session
        self.machine = msg["machine"]
        self.batch_period = float(msg["batch_period"])
        self.lockstep_batch_period = float(msg["lockstep_batch_period"])
        self.status_period = float(msg["status_period"])
        self.loop_period = float(msg["loop_period"])
        self.commands = bool(msg.get("commands"))
        self.access = msg.get("access")
        settings = ZenohSettings(**msg["settings"])
        try:
            self.session = open_session(settings, retry_for=0.0)
        except ConnectionError as exc:
            self.link.reply({"error": str(exc)})
            return
        if self.commands and msg.get("probe"):
            why = probe_router_access(self.session, settings, self.machine)
            if why is not None:
                self.session.close()
                self.session = None
                self.link.reply({"error": why, "commands_refused": True})
                return
            self.access = f"{self.access}, probed: the router does not forward this machine's own command queries"
        self.link.reply({"ok": True, "pid": os.getpid()})

    def _bind(self, msg: dict) -> None:
        cls = {"gateway": _GatewayReader, "plant": _PlantReader, "ecu": _EcuReader}[msg["node"]]
        with self.lock:
            if msg.get("run") is not None:
                self.run_info = dict(msg["run"])
            old = self.readers.pop(msg["node"], None)
        if old is not None:
            old.finish({})
        r = cls(self, msg)
        with self.lock:
            self.readers[r.node_name] = r
        self.link.reply({"ok": True})

    def _flood(self, key: str, count: int, size: int) -> dict:
        import zenoh
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        payload = b"x" * size
        t0 = time.perf_counter()
        slow = 0
        for _ in range(count):
            a = time.perf_counter()
            pub.put(payload)
            slow += time.perf_counter() - a > 0.0005
        pub.undeclare()
        return {"ok": True, "s": time.perf_counter() - t0, "slow_puts": slow}

    def wake(self) -> None:
        """From a Zenoh thread: get the main loop to look now (an ECU request arrived)."""
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for r in list(self.readers.values()):
            r.finish({})
        self.readers.clear()
        if self.session is not None:
            time.sleep(0.05)                # let the last samples leave before the links close
            self.session.close()
            self.session = None

    # ---------------------------------------------------------------- the loop
    def _clock(self):
        """(kind, period, t0) of the gateway's clock (else the plant's): 1 real time, 2 lockstep."""
        for name in ("gateway", "plant"):
            r = self.readers.get(name)
            if r is not None and r.ints[shm.CLOCK_KIND]:
                return r.ints[shm.CLOCK_KIND], r.floats[shm.F_PERIOD], r.floats[shm.F_T0]
        return 0, math.nan, math.nan

    def _next_wake(self, now: float) -> float:
        kind, period, t0 = self._clock()
        if kind == 2:
            return now + self.lockstep_batch_period
        target = now + self.batch_period
        if kind == 1 and period > 0 and math.isfinite(t0):
            # half a period away from the loop's deadlines: never work just as the loop wakes
            target = t0 + (math.ceil((target - t0) / period) + 0.5) * period
        return target

    def run(self) -> None:
        link = self.link
        next_t = time.monotonic() + self.batch_period if self.session is not None else math.inf
        while True:
            now = time.monotonic()
            pending = any(r.waiting() for r in self.readers.values())
            timeout = max(0.0, next_t - now)
            if pending:
                timeout = min(timeout, 0.001)
            if link.closed:
                break
            import select
            r, _, _ = select.select([link.fd, self._wake_r], [], [], min(timeout, 1.0))
            if self._wake_r in r:
                os.read(self._wake_r, 4096)
            if link.fd in r:
                for msg in link.poll(0.0):
                    if not self.handle(msg):
                        return
                if link.closed:
                    break
            for rd in list(self.readers.values()):
                rd.serve_requests()
            now = time.monotonic()
            if now >= next_t:
                self._pump_all()
                now = time.monotonic()
                next_t = self._next_wake(now if now > next_t + self.batch_period else next_t)
        # the parent is gone (or closed the pipe without a word): end every stream from what is there
        self.close()

    def _pump_all(self) -> None:
        self.wakes += 1
        if self.wakes % 200 == 0:                   # a few seconds: has the loop pinned itself since?
            leave_parent_cpus(self.parent)
        cpu = time.process_time_ns()
        with self.lock:
            readers = sorted(self.readers.values(), key=lambda s: s.node_name != "gateway")
        for r in readers:
            try:
                r.pump()
            except Exception:  # noqa: BLE001 - the publisher must survive anything
                r.errors += 1
                r.ints[shm.ERRORS] = r.errors
                if r.errors <= 3:
                    log.exception("telemetry: %s", r.node_name)
            r.ints[shm.HELPER_CPU_NS] = cpu
            r.ints[shm.HELPER_WAKES] = self.wakes


# ============================================================================ readers
class _Reader:
    """One node's stream: its shared memory, its Zenoh entities, what it has published."""

    node_name = "?"

    def __init__(self, hub: Publisher, msg: dict):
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
class _GatewayReader(_Reader):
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
class _PlantReader(_Reader):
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


# ---------------------------------------------------------------------------- ECU
class _EcuReader(_Reader):
    node_name = "ecu"

    def __init__(self, hub, msg):
        super().__init__(hub, msg)
        self._t = None
        self._ticks = None
        self._modes = {int(v): k for k, v in (self.static_config.get("modes") or {}).items()}
        self._requests: collections.deque = collections.deque()      # (query, action index, action, since)
        self._in_flight = None                                       # (query, action, seq, since)
        self.requests_accepted = 0
        self.requests_refused = 0
        self.requests_not_exact = 0          # queries for another key expression than the request key: refused
        self.q_request = None
        self._request_key = schema.key(self.machine, "ecu", "request")
        if self.static_config.get("commands"):
            # complete: this ECU answers the whole of its request key (Zenoh routes ALL_COMPLETE queries to
            # it); what it answers is decided in _on_request, by the query's own key expression
            self.q_request = self.session.declare_queryable(self._request_key, self._on_request, complete=True)

    def leaves(self):
        return super().leaves() + (["request"] if self.q_request is not None else [])

    def _extra_entities(self):
        return (self.q_request,) if self.q_request is not None else ()

    def on_event_note(self, obj: dict) -> None:
        text = obj.get("text", "")
        t = float(obj.get("t", 0.0))
        self._set_epoch(t)
        data = {"text": text}
        if "->" in text:
            modes, _, why = text.partition(":")
            frm, _, to = modes.partition("->")
            self.event("mode", t, **{"from": frm.strip(), "to": to.strip(), "why": why.strip(), **data})
        else:
            self.event("ecu", t, **data)

    def _pump(self, final: bool, limit: int) -> None:
        rec, _ = self.ring.take(limit)
        if len(rec):
            self._ticks = int(rec["tick"][-1])
            self._t = float(rec["t"][-1])
        self.serve_requests()

    def live(self) -> dict:
        out = {"t": self._t, "commands": self.q_request is not None,
               "requests": {"accepted": self.requests_accepted, "refused": self.requests_refused,
                            "not_exact": self.requests_not_exact}}
        if self.q_request is not None:
            out["commands_access"] = self.hub.access
        if self._ticks is not None:
            out["ticks"] = self._ticks
        return out

    def final(self, given: dict) -> dict:
        return {"t": self._t, **given}

    # ---------------------------------------------------------------- requests
    def _on_request(self, query) -> None:          # a Zenoh thread
        asked = str(query.key_expr)
        if asked != self._request_key:
            # Zenoh hands a queryable every query whose key expression intersects its key: a wildcard or
            # an overlapping expression (excavator/*/*/request, excavator/**, .../req$*) is not a request
            # to this ECU, whoever sent it and whatever the access control let through
            self.requests_not_exact += 1
            self._refuse(query, f"refused: only a query for exactly {self._request_key} is carried out, "
                                f"not {asked}")
            return
        action = (query.parameters.get("action") or "").strip().lower()
        if not action and query.payload is not None:
            action = query.payload.to_string().strip().lower()
        name = ECU_ACTIONS.get(action)
        if name is None:
            self._refuse(query, f"unknown action {action!r}", actions=sorted(ECU_ACTIONS))
            return
        with self.hub.lock:
            self._requests.append((query, ACTION_NAMES.index(name), action, time.monotonic()))
        self.hub.wake()

    def waiting(self) -> bool:
        return bool(self._requests) or self._in_flight is not None

    def serve_requests(self) -> None:
        """Post the next request in the mailbox; reply to the one the ECU has carried out."""
        with self.hub.lock:
            i = self.ints
            now = time.monotonic()
            if self._in_flight is not None:
                query, action, seq, since = self._in_flight
                if i[shm.ANSWER_SEQ] == seq:
                    self._in_flight = None
                    ok = bool(i[shm.ANSWER_OK])
                    if ok:
                        self.requests_accepted += 1
                    else:
                        self.requests_refused += 1
                    mode = self._modes.get(int(i[shm.ANSWER_MODE]))
                    r = int(i[shm.ANSWER_RESULT])
                    result = REQUEST_RESULTS[r] if 0 <= r < len(REQUEST_RESULTS) else "FAILED"
                    try:
                        query.reply(query.key_expr, schema.encode_json({"accepted": ok, "action": action, "mode": mode,
                                                                        "result": result}),
                                    encoding=self._zenoh.Encoding(schema.JSON_ENCODING))
                        query.drop()
                    except Exception:  # noqa: BLE001
                        self.put_errors += 1
                elif now - since > REQUEST_TIMEOUT:
                    # withdrawn: an ECU that reads the mailbox later finds no action to carry out
                    i[shm.REQUEST_ACTION] = -1
                    self._in_flight = None
                    self._reply_not_running(query, action)
            while self._requests and now - self._requests[0][3] > REQUEST_TIMEOUT:
                query, _, action, _ = self._requests.popleft()
                self._reply_not_running(query, action)
            if self._in_flight is None and self._requests and i[shm.ANSWER_SEQ] == i[shm.REQUEST_SEQ]:
                query, index, action, since = self._requests.popleft()
                seq = i[shm.REQUEST_SEQ] + 1
                i[shm.REQUEST_ACTION] = index
                i[shm.REQUEST_SEQ] = seq                      # last: the ECU sees a complete request
                self._in_flight = (query, action, seq, since)

    def _refuse(self, query, error: str, **extra) -> None:
        """A one-line error reply; nothing reaches the ECU."""
        self.requests_refused += 1
        try:
            query.reply_err(schema.encode_json({"accepted": False, "error": error, **extra}))
            query.drop()
        except Exception:  # noqa: BLE001
            pass

    def _reply_not_running(self, query, action) -> None:
        try:
            query.reply_err(schema.encode_json({"accepted": False, "action": action, "error": "ECU not running"}))
            query.drop()
        except Exception:  # noqa: BLE001
            pass

    def finish(self, given: dict) -> dict:
        with self.hub.lock:
            pending = list(self._requests)
            self._requests.clear()
            if self._in_flight is not None:
                pending.append((self._in_flight[0], None, self._in_flight[1], None))
                self._in_flight = None
        for query, _, action, _ in pending:
            self._reply_not_running(query, action)
        return super().finish(given)


# ============================================================================ the router's access control
PROBE_FOR = 1.5             # s: how long a probe of the router's access control is repeated
PROBE_EVERY = 0.1


def probe_router_access(session, settings, machine: str) -> str | None:
    """Does the router keep the ECU's command queries from identities other than the operators'? Asked
    of the one such identity at hand, this session's own: a second session with the same settings sends
    command queries with a nonce, for this ECU's key and for wildcard expressions that overlap it,
    repeated for PROBE_FOR s (declarations take a moment to reach the router), while a queryable of this
    session listens. A router with the shipped access control (zenoh/router-acl.json5) forwards none of
    them; one without access control, or whose rules let the machine identity reach a request key by any
    expression, does. None if none arrived; else why --zenoh-commands is refused (also when the second
    session cannot open: nothing was checked, so nothing is allowed). It checks the one identity at hand,
    not the viewers': what they may do is the router's file."""
    import secrets

    from exhil.telemetry.config import open_session
    key = schema.key(machine, "ecu", "request")
    nonce = secrets.token_hex(8)
    reached = threading.Event()

    def on_query(query):
        if query.parameters.get("probe") == nonce:
            reached.set()
        try:
            query.reply_err(b"probe")
            query.drop()
        except Exception:  # noqa: BLE001
            pass

    listener = session.declare_queryable(key, on_query)
    try:
        try:
            other = open_session(settings, retry_for=2.0)
        except ConnectionError as exc:
            return f"--zenoh-commands refused: the router's access control could not be checked (a second " \
                   f"session with this identity did not open: {exc})"
        try:
            end = time.monotonic() + PROBE_FOR
            selectors = [key, "excavator/*/ecu/request", "excavator/*/*/request", "excavator/**", f"{key[:-4]}$*"]
            while not reached.is_set() and time.monotonic() < end:
                for sel in selectors:
                    other.get(f"{sel}?probe={nonce}", lambda reply: None, timeout=PROBE_EVERY * 5)
                reached.wait(PROBE_EVERY)
        finally:
            other.close()
    finally:
        listener.undeclare()
    if reached.is_set():
        return (f"--zenoh-commands refused: the router ({settings.describe()}) forwarded a command query for "
                f"{key} from this machine's own identity: it does not keep command queries from identities "
                f"other than the operators' (zenoh/router-acl.json5 denies them; docs/telemetry.md)")
    return None


# ============================================================================ entry point
def main() -> int:
    parent = child_setup()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    link = ParentLink()
    pub = Publisher(link, parent)
    while pub.session is None:                 # the first command opens the session (or says why not)
        msgs = link.poll(1.0)
        if link.closed and not msgs:
            return 0
        for m in msgs:
            pub.handle(m)
            if m.get("op") == "open" and pub.session is None:
                return 1
    pub.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
