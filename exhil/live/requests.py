"""The one way the panel acts on the machine: an operator request to the ECU over Zenoh.

It goes where `exhil ecu ...` requests go when the ECU runs with `--zenoh-commands`: the ECU's request
queryable (exhil/telemetry/publish/pubproc.py), which hands it to the ECU's own tick through shared memory; the
ECU carries it out as it would a BENCH_REQUEST frame and says what it did. Nothing here touches the bus
or the gateway. The request is sent on the exact key `excavator/<machine>/ecu/request` (no wildcard),
from the panel's own session, under the identity its Zenoh configuration gives (the router's access
control decides whether that identity may: zenoh/router-acl.json5 allows it to `operator` only).
"""

from __future__ import annotations

from exhil.telemetry import schema
from exhil.telemetry.publish.sinks import ECU_ACTIONS

ACTIONS = ("manual", "auto", "start", "stop", "estop", "reset")


def request_key(machine: str) -> str:
    """The ECU's request key of `machine`: exact, one chunk per level, no wildcard."""
    return schema.key(schema.valid_machine(machine), "ecu", "request")


def _answer(rep, action: str) -> dict:
    if rep.ok is not None:
        return schema.decode_json(rep.ok.payload)
    try:
        err = schema.decode_json(rep.err.payload)
    except Exception:  # noqa: BLE001
        err = {"error": rep.err.payload.to_string()}
    return {"accepted": False, "action": action, **(err if isinstance(err, dict) else {"error": err})}


def _no_answer(action: str) -> dict:
    return {"accepted": False, "action": action,
            "error": "no answer: the ECU takes no requests over Zenoh (run it with --zenoh-commands), "
                     "or this identity may not send them (access control)"}


def send_request(session, machine: str, action: str, timeout: float = 2.0, on_done=None) -> dict | None:
    """Ask the ECU of `machine` to carry out `action`; its answer as a dict: {"accepted": bool, "action",
    "mode"} from the ECU, {"accepted": False, "error": ...} otherwise. With `on_done`, the query leaves at
    once and on_done(answer) is called from a Zenoh thread when it is over (the panel: nothing waits)."""
    if action not in ACTIONS or action not in ECU_ACTIONS:
        answer = {"accepted": False, "action": action, "error": f"unknown action {action!r}"}
        if on_done is not None:
            on_done(answer)
            return None
        return answer
    selector = f"{request_key(machine)}?action={action}"
    if on_done is not None:
        import zenoh
        replies: list[dict] = []
        # indirect=False: the two small callbacks run on Zenoh's own thread; the default (indirect) starts
        # a Python thread per query, and a soak with it saw the panel's memory grow by 20 MB steps
        session.get(selector, zenoh.handlers.Callback(lambda rep: replies.append(_answer(rep, action)),
                                                      lambda: on_done(replies[0] if replies else _no_answer(action)),
                                                      indirect=False),
                    timeout=timeout)
        return None
    replies = [_answer(rep, action) for rep in session.get(selector, timeout=timeout)]
    return replies[0] if replies else _no_answer(action)
