"""The subscriber side, shared by `exhil monitor` and `exhil record` (and usable from any script).

    with TelemetryClient("bench", ZenohSettings()) as c:
        while True:
            m = c.get(timeout=1.0)           # Message: node, leaf, kind, decoded data, receive time
            ...
        c.request("estop")                   # an operator request to the ECU (an operator's identity)

Zenoh callbacks only put the raw sample on a queue (they run on Zenoh's threads with the GIL held);
decoding happens in the caller's thread. Per-tick streams are checked for order and loss: every batch
carries its sequence number and the tick of its first row (`StreamCheck`).
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

from exhil.telemetry import schema
from exhil.telemetry.config import ZenohSettings, open_session


@dataclass
class Message:
    key: str
    node: str
    leaf: str
    kind: str                 # batch | json | alive | gone | raw
    data: object              # schema.Batch, a dict, or bytes
    recv_ns: int
    encoding: str = ""


@dataclass
class StreamCheck:
    """Order and loss of one per-tick stream, as this subscriber saw it."""

    batches: int = 0
    rows: int = 0
    next_seq: int | None = None
    next_tick: int | None = None
    lost_batches: int = 0
    lost_rows: int = 0
    out_of_order: int = 0
    source_dropped: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    gaps: list = field(default_factory=list)

    def add(self, b: schema.Batch) -> None:
        if self.next_seq is not None:
            if b.seq > self.next_seq:
                self.lost_batches += b.seq - self.next_seq
            elif b.seq < self.next_seq:
                self.out_of_order += 1
        if self.next_tick is not None and b.n:
            if b.first_tick > self.next_tick:
                self.lost_rows += b.first_tick - self.next_tick
                if len(self.gaps) < 100:
                    self.gaps.append((self.next_tick, b.first_tick))
            elif b.first_tick < self.next_tick:
                self.out_of_order += 1
        self.next_seq = b.seq + 1
        if b.n:
            if self.first_tick is None:
                self.first_tick = b.first_tick
            self.last_tick = b.first_tick + b.n - 1
            self.next_tick = self.last_tick + 1
        self.batches += 1
        self.rows += b.n
        self.source_dropped = b.dropped

    def summary(self) -> dict:
        return {"batches": self.batches, "rows": self.rows, "first_tick": self.first_tick,
                "last_tick": self.last_tick, "lost_batches": self.lost_batches, "lost_rows": self.lost_rows,
                "out_of_order": self.out_of_order, "source_dropped": self.source_dropped, "gaps": self.gaps[:10]}


class TelemetryClient:
    def __init__(self, machine: str = "bench", settings: ZenohSettings | None = None, *, retry_for: float = 30.0,
                 on_wait=None, queue_size: int = 0):
        self.machine = schema.valid_machine(machine)
        self.settings = settings or ZenohSettings()
        self.retry_for = retry_for
        self.on_wait = on_wait
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.session = None
        self._subs = []
        self.checks: dict[str, StreamCheck] = {}
        self.alive: set[str] = set()
        self.decode_errors = 0

    def open(self) -> "TelemetryClient":
        import zenoh
        self.session = open_session(self.settings, retry_for=self.retry_for, on_wait=self.on_wait)
        prefix = schema.machine_prefix(self.machine)
        put = self.q.put
        zen_delete = zenoh.SampleKind.DELETE

        def on_sample(s):
            put(("s", str(s.key_expr), str(s.encoding), s.payload.to_bytes(), time.time_ns()))

        def on_alive(s):
            put(("l", str(s.key_expr), "gone" if s.kind == zen_delete else "alive", b"", time.time_ns()))

        self._subs.append(self.session.declare_subscriber(f"{prefix}/**", on_sample))
        self._subs.append(self.session.liveliness().declare_subscriber(f"{prefix}/*/alive", on_alive, history=True))
        return self

    def __enter__(self) -> "TelemetryClient":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def _split(self, key: str) -> tuple[str, str]:
        parts = key.split("/")
        return (parts[2], "/".join(parts[3:])) if len(parts) >= 4 else ("?", key)

    def get(self, timeout: float | None = None) -> Message | None:
        try:
            typ, key, enc, payload, ns = self.q.get(timeout=timeout)
        except queue.Empty:
            return None
        node, leaf = self._split(key)
        if typ == "l":
            (self.alive.add if enc == "alive" else self.alive.discard)(node)
            return Message(key, node, leaf, enc, None, ns)
        try:
            if enc.startswith("application/x-exhil-telemetry"):
                b = schema.decode_batch(payload)
                name = f"{node}/{leaf}"
                if b.seq == 0 or name not in self.checks:
                    self.checks[name] = StreamCheck()       # a new stream (a new run of that node)
                self.checks[name].add(b)
                return Message(key, node, leaf, "batch", b, ns, enc)
            if enc.startswith("application/json"):
                return Message(key, node, leaf, "json", schema.decode_json(payload), ns, enc)
        except Exception:  # noqa: BLE001 - a sample we cannot read: count it, keep going
            self.decode_errors += 1
        return Message(key, node, leaf, "raw", payload, ns, enc)

    def request(self, action: str, timeout: float = 3.0) -> dict:
        """One operator request to the ECU over Zenoh (`--zenoh-commands` on the ECU): a query for exactly
        excavator/<machine>/ecu/request?action=ACTION (estop, reset, auto, manual, off, start, stop). The
        ECU takes it through the same rules as a bench request frame (an E-stop always; others at least
        100 ms apart; no START while one is under way). Returns its answer, {"accepted": bool, "action",
        "mode", "result"} (result: DONE, REFUSED_TOO_SOON, REFUSED_CYCLE_RUNNING, ...), or {"accepted":
        False, "error": why} when it was refused before the ECU (an unknown action), not taken in time
        ("ECU not running"), or not answered at all: no ECU takes commands on that key, or the router's
        access control does not let this identity send them (a denied query gets no reply)."""
        replies = self.query("ecu", "request", timeout=timeout, params=f"action={action}")
        for r in replies:
            if "accepted" in r:
                return r
            err = r.get("error")
            if isinstance(err, dict):
                return {"accepted": False, **err}
            if err is not None:
                return {"accepted": False, "error": str(err)}
        return {"accepted": False, "action": action,
                "error": f"no answer within {timeout} s: no ECU takes commands on "
                         f"{schema.key(self.machine, 'ecu', 'request')}, or this identity may not send them"}

    def query(self, node: str, leaf: str = "info", timeout: float = 2.0, params: str = "") -> list:
        """Replies of a node's queryable (decoded JSON; errors as {"error": ...})."""
        sel = schema.key(self.machine, node, leaf) + (f"?{params}" if params else "")
        out = []
        for rep in self.session.get(sel, timeout=timeout):
            if rep.ok is not None:
                try:
                    out.append(schema.decode_json(rep.ok.payload))
                except Exception:  # noqa: BLE001
                    out.append({"raw": rep.ok.payload.to_bytes()})
            else:
                try:
                    out.append({"error": schema.decode_json(rep.err.payload)})
                except Exception:  # noqa: BLE001
                    out.append({"error": rep.err.payload.to_string()})
        return out
