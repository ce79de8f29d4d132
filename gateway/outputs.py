"""What the gateway writes on the bus: the valve command frames (one for all three spools on the bench,
one per valve elsewhere) and its status frame, the heartbeat the ECU and the plant follow. Each frame
has one compiled encoder, its values in a list reused every tick (nothing is built on the tick's path).
It encodes, the node sends: each call returns the frames, in a list reused every call.

    outputs = GatewayOutputs(contract, period)
    outputs.valves(command)         # (3,) normalised spool commands; None: neutral, valve enable off
    outputs.status(state, fault, fault_joint, cycle_time, overruns, load, reset_seq)
    outputs.status_due(tick, fault_code)  # a status slot, or a fault latched or cleared since the last
    outputs.status_of(record)       # the status frame of a GatewayStatus record (gateway/records.py)

A value outside its signal's range is clamped by the encoder (a cycle time past 65.535 s reads 65.535).
"""

from __future__ import annotations

import operator

import numpy as np

from dbc.codec import BusContract, choice_table
from exhil_lib import roles
from exhil_lib.frames import CanFrame

STATUS_ROLES = roles.GATEWAY_STATUS_ROLES


def status_every(contract: BusContract, period: float) -> int | None:
    """Ticks between two status frames: the DBC's cycle time of the status message (10 ms if it names
    none) in periods; None: the contract carries no status frame."""
    if not contract.has_role(roles.GATEWAY_STATE):
        return None
    return max(1, int(round((contract.cycle_time(roles.GATEWAY_STATE) or 0.01) / period)))


def _picker(joints: list[int]):
    """command list -> the tuple of the spools a frame carries, in its order."""
    if len(joints) == 1:
        k = joints[0]
        return lambda c: (c[k],)
    return operator.itemgetter(*joints)


class GatewayOutputs:
    def __init__(self, contract: BusContract, period: float):
        valve_roles = roles.VALVE_COMMAND
        enable_roles = [r for r in roles.VALVE_ENABLE if contract.has_role(r)]
        groups: dict[str, tuple] = {}
        for k, role in enumerate(valve_roles):
            codec = contract.codec_for_role(role)
            groups.setdefault(codec.name, (codec, [], []))[1].append((k, role))
        for role in enable_roles:
            groups[contract.message_for_role(role)][2].append(role)
        self.valve_frames = list(groups.values())
        # per frame, decided once: its encoder, its spools picked from the command (a tuple, even of one),
        # its enables set, and its neutral arguments (every spool 0, every enable off)
        self._valve_calls = [(codec.encoder([r for _, r in spools] + enables, CanFrame.build),
                              _picker([k for k, _ in spools]), (1,) * len(enables),
                              (0.0,) * len(spools) + (0,) * len(enables))
                             for codec, spools, enables in self.valve_frames]
        self._valve_out = [None] * len(self._valve_calls)        # the frames of the last call
        self.status_every = status_every(contract, period)    # ticks between status frames (None: none)
        self._status_fault = 0                        # the fault code in the last status frame sent
        if self.status_every:
            self.state_codes = choice_table(contract, roles.GATEWAY_STATE)
            carried = [r for r in STATUS_ROLES if contract.has_role(r)]
            self._status_slots = [STATUS_ROLES.index(r) for r in carried]
            self._status_all = [0] * len(STATUS_ROLES)
            self._status_values = [0] * len(carried)
            self._status_encoder = contract.encoder(carried, CanFrame.build)

    def valves(self, command) -> list:
        """Valve command frames; `command` None: neutral with the valve enable off."""
        out = self._valve_out
        if command is None:
            for f, (encode, _, _, neutral) in enumerate(self._valve_calls):
                out[f] = encode(*neutral)
            return out
        c = command.tolist() if command.__class__ is np.ndarray else [float(x) for x in command]
        for f, (encode, spools, enables, _) in enumerate(self._valve_calls):
            out[f] = encode(*spools(c), *enables)
        return out

    def status(self, state: str, fault: int, fault_joint: int, cycle_time: float, overruns: int,
               load: float, reset_seq: int) -> list:
        """The status frame: state by name, cycle time s (0: no cycle running), load in % of the period."""
        full, values = self._status_all, self._status_values
        full[0], full[1], full[2] = self.state_codes.get(state, 0), fault, fault_joint
        full[3], full[4], full[5], full[6] = cycle_time, overruns & 0xFF, min(load, 127.0), reset_seq & 0x0F
        for i, k in enumerate(self._status_slots):
            values[i] = full[k]
        return self._status_encoder(values)

    def status_due(self, tick: int, fault_code: int) -> bool:
        """A status frame this tick: its slot, or a fault latched (or cleared) since the last one sent."""
        every = self.status_every
        return bool(every) and (tick % every == 0 or fault_code != self._status_fault)

    def status_of(self, st) -> list:
        """The status frame of a GatewayStatus record (gateway/records.py): state, latched fault, the cycle
        time (0 outside a cycle), overruns, the last tick's load in % of the period, the ECU's reset
        sequence; [] where the contract carries no status frame. It is the last status sent, for
        `status_due`."""
        if not self.status_every:
            return []
        self._status_fault = st.fault
        return self.status(st.state, st.fault, st.fault_joint, st.cycle_time, st.overruns, st.load, st.reset_seq)

    def status_skipped(self, fault_code: int) -> None:
        """A gateway that transmits nothing: the status it would have sent (for `status_due`)."""
        self._status_fault = fault_code
