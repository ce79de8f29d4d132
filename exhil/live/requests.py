"""The one way the panel acts on the machine: an operator request to the ECU over Zenoh.

It goes where `exhil ecu ...` requests go when the ECU runs with `--zenoh-commands`: the ECU's request
queryable (exhil/telemetry/pubproc.py), which hands it to the ECU's own tick through shared memory; the
ECU carries it out as it would a BENCH_REQUEST frame and says what it did. Nothing here touches the bus
or the gateway. The request is sent on the exact key `excavator/<machine>/ecu/request` (no wildcard),
from the panel's own session, under the identity its Zenoh configuration gives (the router's access
control decides whether that identity may: zenoh/router-acl.json5 allows it to `operator` only).
"""

from __future__ import annotations

from exhil.telemetry import schema
from exhil.telemetry.sinks import ECU_ACTIONS

ACTIONS = ("manual", "auto", "start", "stop", "estop", "reset")


def request_key(machine: str) -> str:
    """The ECU's request key of `machine`: exact, one chunk per level, no wildcard."""
    return schema.key(schema.valid_machine(machine), "ecu", "request")


def send_request(session, machine: str, action: str, timeout: float = 2.0) -> dict:
    """Ask the ECU of `machine` to carry out `action`; its answer as a dict:
    {"accepted": bool, "action", "mode"} from the ECU, {"accepted": False, "error": ...} otherwise."""
    if action not in ACTIONS or action not in ECU_ACTIONS:
        return {"accepted": False, "action": action, "error": f"unknown action {action!r}"}
    replies = []
    for rep in session.get(f"{request_key(machine)}?action={action}", timeout=timeout):
        if rep.ok is not None:
            replies.append(schema.decode_json(rep.ok.payload))
        else:
            try:
                err = schema.decode_json(rep.err.payload)
            except Exception:  # noqa: BLE001
                err = {"error": rep.err.payload.to_string()}
            replies.append({"accepted": False, "action": action, **(err if isinstance(err, dict) else {"error": err})})
    if not replies:
        return {"accepted": False, "action": action,
                "error": "no answer: the ECU takes no requests over Zenoh (run it with --zenoh-commands), "
                         "or this identity may not send them (access control)"}
    return replies[0]
