"""Supervision of a CANopen machine's devices, as pure logic: no I/O, no clock (the caller gives `now`).

Fed the decoded heartbeat, EMCY and valve status-word frames (dbc/codec.py DecodedFrame, by role), it
decides, each with its own fault code (gateway/supervisor.py `Fault`) and a message naming the node:
- CANOPEN_HEARTBEAT_LOST: a node's heartbeat older than the consumer time (profile
  [canopen] heartbeat_consumer_time), counted from `start()` for a node not heard since;
- CANOPEN_EMCY: an EMCY with a non-zero error code (its code and CiA 301 class in the message; code 0000h,
  "error reset", is no fault); and an EMCY frame of another length than CiA 301's 8 bytes, whatever it
  says (counted per node): a device that breaks the EMCY format cannot be trusted to report its errors;
- CANOPEN_NMT_STATE: a heartbeat with any NMT state but OPERATIONAL (pre-operational, stopped, or a
  boot-up: the device restarted);
- CANOPEN_VALVE_NOT_ACTIVE: a CiA 408 valve's status word whose state bits (RMHD) are not ACTIVE.
Frames before `start()` (the bring-up) only update what is known. The gateway's tick asks `poll(now)`
once, before its supervisor's verdict: a fault shown by a frame read in this tick is in this tick's
verdict, so the valves are commanded neutral in the same period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dbc.canopen_map import DSM_ACTIVE, NMT_STATES, CanopenConfig, dsm_state_name
from exhil_lib.machine import JOINTS
from gateway.supervisor import Fault

OPERATIONAL = 0x05

# CiA 301 emergency error codes (table 21): the exact codes first, then the class by the high nibble / byte
EMCY_CODES = {0x0000: "error reset or no error", 0x8110: "CAN overrun", 0x8120: "CAN in error passive mode",
              0x8130: "life guard or heartbeat error", 0x8140: "recovered from bus-off",
              0x8150: "CAN-ID collision", 0x8210: "PDO not processed due to length error",
              0x8220: "PDO length exceeded", 0x8230: "DAM MPDO not processed", 0x8240: "unexpected SYNC data length",
              0x8250: "RPDO timeout", 0xFF00: "device specific"}
EMCY_CLASSES = {1: "generic error", 2: "current", 3: "voltage", 4: "temperature", 5: "device hardware",
                6: "device software", 7: "additional modules", 8: "monitoring", 9: "external error",
                15: "additional functions"}                       # by the code's high nibble


def emcy_text(code: int) -> str:
    code = int(code)
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    if code >> 8 == 255:
        return "device specific"
    return EMCY_CLASSES.get(code >> 12, "unknown class")


_NO_FAULTS: list = []        # what poll returns on a tick without a fault, shared


@dataclass(frozen=True)
class DeviceFault:
    fault: Fault
    joint: int          # 1 boom, 2 arm, 3 bucket (the node's cylinder)
    node: str
    reason: str


class _Node:
    __slots__ = ("name", "node_id", "joint", "kind", "status_role", "last_heartbeat", "state", "lost", "status_word",
                 "emcy", "malformed_emcy")

    def __init__(self, spec):
        self.name, self.node_id, self.kind = spec.name, spec.node_id, spec.device
        self.joint = JOINTS.index(spec.joint) + 1
        self.status_role = f"{spec.joint}.valve_status_word"
        self.last_heartbeat = -math.inf
        self.state: int | None = None
        self.lost = False
        self.status_word: int | None = None
        self.emcy: tuple[int, int] | None = None       # (code, error register) of the last EMCY
        self.malformed_emcy = 0                        # EMCY frames not 8 bytes long

    @property
    def label(self) -> str:
        return f"{self.name} (node 0x{self.node_id:02X})"


class DeviceSupervision:
    def __init__(self, cfg: CanopenConfig, messages: dict[str, tuple[str, str]]):
        """messages: DBC message name -> (node name, "heartbeat" | "emcy" | "status"), as `from_contract` builds."""
        self.consumer_time = cfg.heartbeat_consumer_time
        self.nodes = {s.name: _Node(s) for s in cfg.nodes}
        self._messages = {m: (self.nodes[n], what) for m, (n, what) in messages.items()}
        self._started = False
        self._pending: list[DeviceFault] = []
        self.faults: list[tuple[float, DeviceFault]] = []
        # at most the oldest heartbeat of a node not yet lost (a heartbeat only makes a node's newer): no
        # node is overdue while now - this is within the consumer time, so `poll` looks at each node only
        # then, and the tick it finds one overdue is the same
        self._oldest_heartbeat = -math.inf

    @classmethod
    def from_contract(cls, cfg: CanopenConfig, contract) -> "DeviceSupervision":
        messages = {}
        for s in cfg.nodes:
            messages[contract.message_for_role(f"{s.name}.nmt_state")] = (s.name, "heartbeat")
            messages[contract.message_for_role(f"{s.name}.emcy_code")] = (s.name, "emcy")
            if s.device == "valve" and contract.has_role(f"{s.joint}.valve_status_word"):
                messages[contract.message_for_role(f"{s.joint}.valve_status_word")] = (s.name, "status")
        return cls(cfg, messages)

    def start(self, now: float) -> None:
        """The loop begins: from now on a state change is a fault, and each heartbeat is due."""
        self._started = True
        for n in self.nodes.values():
            n.last_heartbeat = max(n.last_heartbeat, now)
        self._oldest_heartbeat = min((n.last_heartbeat for n in self.nodes.values()), default=math.inf)

    # ------------------------------------------------------------------ per frame
    def on_frame(self, frame, now: float, data=None) -> bool:
        """A decoded frame (`data`: its payload, if at hand); True if it is one of the devices' (heartbeat,
        EMCY, valve status)."""
        hit = self._messages.get(frame.message)
        if hit is None:
            return False
        node, what = hit
        if not frame.valid:
            if what == "emcy" and not frame.length_ok:
                self._malformed_emcy(node, data, now)
            return True
        v = frame.values
        if what == "heartbeat":
            self._heartbeat(node, int(v[f"{node.name}.nmt_state"]), now)
        elif what == "emcy":
            code = int(v[f"{node.name}.emcy_code"])
            register = int(v.get(f"{node.name}.emcy_register", 0))
            node.emcy = (code, register)
            if code != 0:
                self._fault(Fault.CANOPEN_EMCY, node, f"EMCY {code:04X}h ({emcy_text(code)}), error register "
                                                      f"0x{register:02X}", now)
        else:
            self._status_word(node, int(v[node.status_role]), now)
        return True

    def _status_word(self, node: _Node, sw: int, now: float) -> None:
        node.status_word = sw
        if self._started and sw & 0x0F != DSM_ACTIVE:
            self._fault(Fault.CANOPEN_VALVE_NOT_ACTIVE, node,
                        f"status word 0x{sw:04X}: {dsm_state_name(sw)}, not ACTIVE: it no longer follows its set point", now)

    def fast_routes(self, contract, general) -> list:
        """(codec, reader) for the heartbeat and valve status frames, the ones every tick brings: each read
        on the contract's fast path (dbc/fastpath.py) and handled as `on_frame` handles it, without a
        decoded frame's dict; a frame its decoder refuses (a wrong length) goes to `general(msg, now)`, the
        node's path for any frame. EMCY frames, rare, stay on that path."""
        out = []
        for name, (node, what) in self._messages.items():
            if what == "emcy":
                continue
            codec = contract.codecs[name]
            decode = codec.decoder([f"{node.name}.nmt_state" if what == "heartbeat" else node.status_role])
            handle = self._heartbeat if what == "heartbeat" else self._status_word

            def read(msg, now: float, decode=decode, node=node, handle=handle) -> None:
                r = decode(msg.data)
                if r.__class__ is int:                  # BAD_LENGTH (or BAD_CRC): as any frame
                    general(msg, now)
                    return
                handle(node, int(r[1]), now)
            out.append((codec, read))
        return out

    def _malformed_emcy(self, node: _Node, data, now: float) -> None:
        node.malformed_emcy += 1
        if data is None:
            what = "not 8 bytes"
        else:
            what = f"{len(data)} bytes"
            if len(data) >= 2:
                code = int.from_bytes(bytes(data[:2]), "little")
                what += f", error code {code:04X}h ({emcy_text(code)})"
        self._fault(Fault.CANOPEN_EMCY, node, f"malformed EMCY ({what}; CiA 301: 8 bytes), "
                                              f"{node.malformed_emcy} so far", now)

    def _heartbeat(self, node: _Node, state: int, now: float) -> None:
        previous = node.state
        node.state = state
        node.last_heartbeat = now
        if node.lost:                       # watched again
            node.lost = False
            if now < self._oldest_heartbeat:
                self._oldest_heartbeat = now
        if self._started and state != OPERATIONAL and (previous != state or previous is None):
            what = "boot-up: the device restarted" if state == 0 else f"NMT state {NMT_STATES.get(state, hex(state))}"
            was = NMT_STATES.get(previous, "unknown") if previous is not None else "unknown"
            self._fault(Fault.CANOPEN_NMT_STATE, node, f"{what} (was {was}): its PDOs have stopped", now)

    def _fault(self, fault: Fault, node: _Node, reason: str, now: float) -> None:
        f = DeviceFault(fault, node.joint, node.name, f"{node.label}: {reason}")
        self._pending.append(f)
        self.faults.append((now, f))

    # ------------------------------------------------------------------ per tick
    def poll(self, now: float) -> list[DeviceFault]:
        """The faults found since the last call, and the heartbeats that are now overdue."""
        limit = self.consumer_time + 1e-9
        if self._started and now - self._oldest_heartbeat > limit:
            oldest = math.inf
            for node in self.nodes.values():
                if node.lost:
                    continue
                age = now - node.last_heartbeat
                if age > limit:
                    node.lost = True
                    self._fault(Fault.CANOPEN_HEARTBEAT_LOST, node,
                                f"no heartbeat for {age * 1000:.1f} ms (consumer time {self.consumer_time * 1000:.0f} ms)", now)
                elif node.last_heartbeat < oldest:
                    oldest = node.last_heartbeat
            self._oldest_heartbeat = oldest
        if not self._pending:
            return _NO_FAULTS             # a quiet tick allocates nothing (read it, never append to it)
        out, self._pending = self._pending, []
        return out

    def summary(self) -> dict:
        return {n.name: {"nmt_state": NMT_STATES.get(n.state) if n.state is not None else None,
                         "status_word": n.status_word, "last_emcy": n.emcy, "malformed_emcy": n.malformed_emcy,
                         "heartbeat_lost": n.lost}
                for n in self.nodes.values()} | {
            "faults": [{"t": t, "fault": f.fault.name, "node": f.node, "reason": f.reason} for t, f in self.faults]}
