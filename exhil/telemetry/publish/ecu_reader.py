"""The ECU's reader in the publisher process: its stream, and the operator's requests relayed from the
ECU's request queryable through the ECU sink's mailbox (pubproc.py declares the queryable only on a
session that keeps strangers out: access.py).
"""

from __future__ import annotations

import collections
import logging
import time

from exhil.telemetry import schema, shm
from exhil.telemetry.publish.readers import Reader
from exhil.telemetry.publish.sinks import ACTION_NAMES, ECU_ACTIONS, REQUEST_RESULTS

log = logging.getLogger("exhil.telemetry")

REQUEST_TIMEOUT = 2.0        # s: a request the ECU has not carried out by then is refused ("ECU not running")



# ---------------------------------------------------------------------------- ECU
class EcuReader(Reader):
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
