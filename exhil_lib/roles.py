"""The role table: the names by which the nodes, the tools and a profile's [signals] speak of a signal.

A node never names a frame ID, a scale or a byte layout: it names a role, and the profile maps the role
onto a DBC signal (dbc/codec.py). The per-joint roles are tuples in JOINTS order (boom, arm, bucket), so
`POSITION[i]` is joint i's position wherever it is used; the rest are plain names. One table, so that a
role is spelt once and a typo is a NameError, not a frame that is silently never decoded.
"""

from __future__ import annotations

from exhil_lib.machine import JOINTS


def per_joint(signal: str) -> tuple[str, str, str]:
    """('boom.<signal>', 'arm.<signal>', 'bucket.<signal>')."""
    return tuple(f"{j}.{signal}" for j in JOINTS)


# what the plant's sensor nodes send
POSITION = per_joint("position")               # m, 0 = fully retracted
SENSOR_STATUS = per_joint("sensor_status")     # 0 ok, 1 warning, >= 2 fault
# what the gateway sends the valves, and what the valves report
VALVE_COMMAND = per_joint("valve_command")     # normalised spool command, -1 .. 1
VALVE_ENABLE = per_joint("valve_enable")       # 1: follow the command; 0: neutral
VALVE_STATE = per_joint("valve_state")
SPOOL_FEEDBACK = per_joint("spool_feedback")

# the gateway's status frame (its heartbeat), in the order GatewayOutputs fills it
GATEWAY_STATE = "gateway.state"
GATEWAY_FAULT = "gateway.fault"
GATEWAY_CYCLE_TIME = "gateway.cycle_time"
GATEWAY_STATUS_ROLES = (GATEWAY_STATE, GATEWAY_FAULT, "gateway.fault_joint", GATEWAY_CYCLE_TIME,
                  "gateway.overruns", "gateway.load", "gateway.reset_seq")

# the ECU's status frame
ECU_MODE = "ecu.mode"
ECU_ENABLE = "ecu.enable"
ECU_ESTOP = "ecu.estop"
ECU_RESET_SEQ = "ecu.reset_seq"
ECU_CYCLE_SEQ = "ecu.cycle_seq"
ECU_CYCLE_REQUEST = "ecu.cycle_request"
ECU_GATEWAY_ALIVE = "ecu.gateway_alive"

# lockstep: the plant's tick (a simulation-only frame)
LOCKSTEP_TICK = "sim.tick"
