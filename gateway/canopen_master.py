"""The gateway as the CANopen machine's NMT master, with the `canopen` library (on python-can).

    master = CanopenMaster(bus, cfg)            # cfg = dbc.canopen_map.canopen_config(profile)
    report = master.bring_up()                  # before the loop; raises BringUpRefused (a RunFailed: exit 1)
    ... the loop: PDOs, SYNC, heartbeats and EMCY through the contract (dbc/codec.py), no SDO ...
    master.shutdown(neutral_frames(contract, cfg))   # after the loop: set points neutral, then pre-operational

Bring-up, node by node as the profile lists them:
1. find: NMT reset communication to the node, wait for its boot-up (so it starts from its EDS defaults,
   pre-operational); no boot-up within `boot_timeout`: CANOPEN_NODE_MISSING;
2. identity: 1000h and 1018h:01-04 over SDO, against the EDS (1000h default, [DeviceInfo] vendor,
   product, revision); a difference: CANOPEN_IDENTITY;
3. configure over SDO: each PDO of the profile the CiA 301 way (disable it with the COB-ID it has, give
   it the profile's COB-ID, clear its mapping, write the entries and their count, transmission type,
   inhibit time, event timer, enable it), the producer
   heartbeat time 1017h, the EMCY inhibit time 1015h; an SDO abort: CANOPEN_SDO_ABORT, naming the object;
4. valves: set point 0, device mode 1 (set point from the bus), then the CiA 408 device state machine
   step by step (a fault reset first if the valve is in a fault state): DISABLED, HOLD, ACTIVE, each
   confirmed in the status word; a valve that does not get there: CANOPEN_VALVE_NOT_ACTIVE;
5. NMT start, and each node's heartbeat must then say OPERATIONAL: else CANOPEN_NMT_STATE.
The library's receive thread (a python-can Notifier on the gateway's bus) runs only during bring-up and
shutdown: in the loop the gateway's own inbox reads the bus alone.

The devices must be answering while this runs (a real machine does; on the bench the plant serves its
emulated devices on a thread during the bring-up: plant_server/canopen_devices.py `start_thread`).

`scan()` is the pre-flight look at the devices: it listens only (heartbeats, boot-ups, EMCY, PDOs give
each node's presence and NMT state; nothing is started or configured). Identity is not on the bus
unasked: with `read_identity` the scan reads 1000h and 1018h over SDO (uploads only, never a download,
never an NMT command) and names the EDS each node matches; without it, identity is reported as not read.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass, field

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from dbc.canopen_map import (DSM_ACTIVE, EMCY_BASE, HEARTBEAT_BASE, NMT_STATES, SDO_TX_BASE, TPDO_BASE,
                             CanopenConfig, NodeSpec, dsm_state_name, shipped_eds, sync_frame)
from exhil_lib.errors import RunFailed, UserError
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from gateway.preflight import Check, frames_from_now
from gateway.supervisor import Fault

log = logging.getLogger("exhil.gateway.canopen")

PDO_INVALID = 0x80000000
NMT_START, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION = 1, 128, 130     # CiA 301 command specifiers
OPERATIONAL, PRE_OPERATIONAL = 0x05, 0x7F


class BringUpRefused(RunFailed):
    """The machine's devices cannot be brought up: one node, what is wrong, and the fault code. The machine
    said no, not the command line: exit code 1 (docs/operation.md, Endings)."""

    def __init__(self, fault: Fault, node: NodeSpec | None, message: str):
        self.fault = fault
        self.node = node.name if node is not None else None
        self.node_id = node.node_id if node is not None else None
        where = f"{node.name} (node 0x{node.node_id:02X})" if node is not None else "CANopen"
        super().__init__(f"CANopen bring-up refused [{fault.name}]: {where}: {message}")


@dataclass
class NodeReport:
    name: str
    node_id: int
    device: str
    joint: str
    eds: str
    device_type: int = 0
    identity: dict = field(default_factory=dict)
    configured: list[str] = field(default_factory=list)
    nmt_state: str = ""
    dsm_state: str | None = None
    sdo_transfers: int = 0


@dataclass
class BringUpReport:
    nodes: list[NodeReport]
    seconds: float
    sync: bool

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "sync": self.sync, "nodes": [asdict(n) for n in self.nodes]}

    def lines(self) -> list[str]:
        out = []
        for n in self.nodes:
            ident = n.identity
            out.append(f"{n.name:<14} 0x{n.node_id:02X} {n.device:<6} {n.nmt_state:<12} "
                       + (f"{n.dsm_state:<9} " if n.dsm_state else " " * 10)
                       + f"vendor 0x{ident.get('vendor', 0):08X} product 0x{ident.get('product', 0):08X} "
                         f"rev 0x{ident.get('revision', 0):08X} serial 0x{ident.get('serial', 0):08X} ({n.eds}); "
                       + "; ".join(n.configured))
        return out


def _sdo_what(node: NodeSpec, index: int, sub: int) -> str:
    od = node.od
    name = ""
    if index in od:
        obj = od[index]
        name = obj.name
        if not hasattr(obj, "data_type") and sub in obj:
            name += ": " + obj[sub].name
    return f"{index:04X}h:{sub:02X} ({name})" if name else f"{index:04X}h:{sub:02X}"


class CanopenMaster:
    def __init__(self, bus: can.BusABC, cfg: CanopenConfig):
        self.bus = bus
        self.cfg = cfg
        self.network = canopen.Network(bus)
        self.nodes: dict[str, canopen.RemoteNode] = {}
        for spec in cfg.nodes:
            node = canopen.RemoteNode(spec.node_id, spec.od)
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
            self.network.add_node(node)
            self.nodes[spec.name] = node
        self._bootups: dict[int, threading.Event] = {s.node_id: threading.Event() for s in cfg.nodes}
        self._states: dict[int, int] = {}
        for spec in cfg.nodes:
            self.nodes[spec.name].nmt.add_heartbeat_callback(lambda st, nid=spec.node_id: self._on_heartbeat(nid, st))
        self._sdo_count = 0

    # ---------------------------------------------------------------- the library's receive thread
    def _listen(self) -> None:
        if self.network.notifier is None:
            self.network.notifier = can.Notifier(self.bus, self.network.listeners, timeout=0.05)

    def _stop_listening(self) -> None:
        if self.network.notifier is not None:
            self.network.notifier.stop(timeout=1.0)
            self.network.notifier = None

    def _on_heartbeat(self, node_id: int, state: int) -> None:
        self._states[node_id] = state
        if state == 0:
            self._bootups[node_id].set()

    # ---------------------------------------------------------------- SDO with the object named
    def _write(self, spec: NodeSpec, index: int, sub: int, value: int, fault_what: str = "configuring") -> None:
        self._sdo(spec, index, sub, value, f"{fault_what}: writing {value} (0x{value:X}) to", "writing")

    def _read(self, spec: NodeSpec, index: int, sub: int = 0) -> int:
        return self._sdo(spec, index, sub, None, "reading", "reading")

    def _sdo(self, spec: NodeSpec, index: int, sub: int, value: int | None, aborted: str, unanswered: str) -> int:
        """One SDO download (value given) or upload (None); a refusal names the object and what was being done."""
        node = self.nodes[spec.name]
        try:
            obj = node.sdo[index] if hasattr(spec.od[index], "data_type") else node.sdo[index][sub]
            if value is None:
                value = obj.raw
            else:
                obj.raw = value
            self._sdo_count += 1
            return value
        except SdoAbortedError as exc:
            raise BringUpRefused(Fault.CANOPEN_SDO_ABORT, spec,
                                 f"SDO abort {exc.code:08X}h ({SdoAbortedError.CODES.get(exc.code, 'unknown code')}) "
                                 f"{aborted} {_sdo_what(spec, index, sub)}") from None
        except SdoCommunicationError as exc:
            raise BringUpRefused(Fault.CANOPEN_NODE_MISSING, spec,
                                 f"no SDO answer {unanswered} {_sdo_what(spec, index, sub)} ({exc})") from None

    # ---------------------------------------------------------------- bring-up
    def bring_up(self) -> BringUpReport:
        t0 = time.monotonic()
        self._listen()
        try:
            reports = {s.name: NodeReport(s.name, s.node_id, s.device, s.joint, s.eds.name) for s in self.cfg.nodes}
            self._find()
            for spec in self.cfg.nodes:
                before = self._sdo_count
                self._check_identity(spec, reports[spec.name])
                self._configure(spec, reports[spec.name])
                if spec.device == "valve":
                    reports[spec.name].dsm_state = self._activate_valve(spec)
                reports[spec.name].sdo_transfers = self._sdo_count - before
            for spec in self.cfg.nodes:
                self.network.send_message(0x000, bytes([NMT_START, spec.node_id]))
            self._wait_operational()
            for spec in self.cfg.nodes:
                reports[spec.name].nmt_state = NMT_STATES.get(self._states.get(spec.node_id, -1), "?")
            report = BringUpReport(list(reports.values()), time.monotonic() - t0, self.cfg.sync)
            log.info("CANopen bring-up: %d nodes operational in %.2f s, %d SDO transfers", len(report.nodes),
                     report.seconds, self._sdo_count)
            return report
        finally:
            self._stop_listening()

    def _find(self) -> None:
        for spec in self.cfg.nodes:
            self._bootups[spec.node_id].clear()
            self.network.send_message(0x000, bytes([NMT_RESET_COMMUNICATION, spec.node_id]))
        end = time.monotonic() + self.cfg.boot_timeout
        for spec in self.cfg.nodes:
            if not self._bootups[spec.node_id].wait(max(0.0, end - time.monotonic())):
                raise BringUpRefused(Fault.CANOPEN_NODE_MISSING, spec,
                                     f"no boot-up within {self.cfg.boot_timeout:.1f} s of NMT reset communication "
                                     f"(is it on the bus, powered, at this bitrate, with node id {spec.node_id}?)")

    def _check_identity(self, spec: NodeSpec, rep: NodeReport) -> None:
        vendor, product, revision = spec.identity
        ident = {"vendor": self._read(spec, 0x1018, 1), "product": self._read(spec, 0x1018, 2),
                 "revision": self._read(spec, 0x1018, 3), "serial": self._read(spec, 0x1018, 4)}
        rep.identity = ident
        rep.device_type = self._read(spec, 0x1000)
        wrong = [f"{what} 0x{got:08X}, the EDS says 0x{want:08X}" for what, got, want in
                 (("vendor ID", ident["vendor"], vendor), ("product code", ident["product"], product),
                  ("revision", ident["revision"], revision),
                  ("device type 1000h", rep.device_type, int(spec.od[0x1000].default or 0)))
                 if got != want]
        if wrong:
            raise BringUpRefused(Fault.CANOPEN_IDENTITY, spec, f"not the device of {spec.eds.name}: " + "; ".join(wrong))

    def _configure(self, spec: NodeSpec, rep: NodeReport) -> None:
        od = spec.od
        for p in spec.pdos:
            comm = (0x1800 if p.direction == "tpdo" else 0x1400) + p.number - 1
            mapping = (0x1A00 if p.direction == "tpdo" else 0x1600) + p.number - 1
            cob = p.cob_id(spec.node_id)
            # CiA 301: a COB-ID does not change while its PDO exists: invalidate it with the COB-ID it has,
            # then give it the new one (still invalid), and validate it only once it is configured
            now = self._read(spec, comm, 1)
            if not now & PDO_INVALID:
                self._write(spec, comm, 1, now | PDO_INVALID, f"disabling {p.key}")
            if (now | PDO_INVALID) != (cob | PDO_INVALID):
                self._write(spec, comm, 1, cob | PDO_INVALID, f"setting the {p.key} COB-ID")
            self._write(spec, mapping, 0, 0, f"clearing the {p.key} mapping")
            for k, (index, sub) in enumerate(p.mapping, start=1):
                obj = od[index] if hasattr(od[index], "data_type") else od[index][sub]
                self._write(spec, mapping, k, (index << 16) | (sub << 8) | len(obj), f"mapping {p.key}")
            self._write(spec, mapping, 0, len(p.mapping), f"mapping {p.key}")
            self._write(spec, comm, 2, p.transmission, f"setting the {p.key} transmission type")
            if p.direction == "tpdo" and 3 in od[comm]:
                self._write(spec, comm, 3, int(round(p.inhibit_time * 10000)), f"setting the {p.key} inhibit time")
            if 5 in od[comm]:
                self._write(spec, comm, 5, int(round(p.event_timer * 1000)), f"setting the {p.key} event timer")
            self._write(spec, comm, 1, cob, f"enabling {p.key}")
            what = (f"every {p.transmission}. SYNC" if p.synchronous else
                    f"type {p.transmission}" + (f", {p.event_timer * 1000:g} ms" if p.event_timer else ""))
            rep.configured.append(f"{p.key} 0x{cob:03X} [{', '.join(f'{i:04X}:{s}' for i, s in p.mapping)}] {what}")
        if 0x1015 in od and self.cfg.emcy_inhibit_time > 0:
            self._write(spec, 0x1015, 0, int(round(self.cfg.emcy_inhibit_time * 10000)), "setting the EMCY inhibit time")
        ms = int(round(self.cfg.heartbeat_time * 1000))
        self._write(spec, 0x1017, 0, ms, "setting the producer heartbeat time")
        rep.configured.append(f"heartbeat {ms} ms")

    def _activate_valve(self, spec: NodeSpec) -> str:
        od = spec.od
        self._write(spec, 0x6300, 1, 0, "setting the set point to neutral")
        if 0x6042 in od:
            self._write(spec, 0x6042, 0, 1, "setting device mode 1 (set point from the bus)")
        sw = self._read(spec, 0x6041)
        if not sw & 0b1000:                                # R clear: a fault state, reset it first
            self._write(spec, 0x6040, 0, 0b0000, "resetting a valve fault")
            self._write(spec, 0x6040, 0, 0b1001, "resetting a valve fault")
        for cw, want in ((0b0001, 0b1001), (0b0011, 0b1011), (0b0111, DSM_ACTIVE)):
            self._write(spec, 0x6040, 0, cw, "stepping the device state machine")
            end = time.monotonic() + self.cfg.dsm_timeout
            while True:
                sw = self._read(spec, 0x6041)
                if sw & 0x0F == want:
                    break
                if time.monotonic() > end:
                    raise BringUpRefused(Fault.CANOPEN_VALVE_NOT_ACTIVE, spec,
                                         f"control word 0x{cw:04X}: status word stays 0x{sw:04X} "
                                         f"({dsm_state_name(sw)}), expected {dsm_state_name(want)} within "
                                         f"{self.cfg.dsm_timeout:.1f} s")
                time.sleep(0.002)
        return dsm_state_name(sw)

    def _wait_operational(self) -> None:
        # two heartbeats after the start command, and a margin for a busy machine
        end = time.monotonic() + 3 * self.cfg.heartbeat_time + 0.2
        for spec in self.cfg.nodes:
            self._states.pop(spec.node_id, None)
        while time.monotonic() < end:
            if all(self._states.get(s.node_id) == OPERATIONAL for s in self.cfg.nodes):
                return
            time.sleep(0.002)
        for spec in self.cfg.nodes:
            state = self._states.get(spec.node_id)
            if state != OPERATIONAL:
                raise BringUpRefused(Fault.CANOPEN_NMT_STATE, spec,
                                     "after NMT start its heartbeat says " +
                                     (NMT_STATES.get(state, f"0x{state:02X}") if state is not None else "nothing"))

    # ---------------------------------------------------------------- shutdown
    def shutdown(self, neutral: list[can.Message] = (), send=None) -> None:
        """Set points neutral (the frames `neutral_frames` gives: the set-point RPDOs at 0, then a SYNC so
        that synchronous ones take effect), then every node to pre-operational (its PDOs stop). `send`:
        how a frame goes out (a node's own send, which counts and logs it); default the bus's."""
        send = send or (lambda msg: self.bus.send(msg, timeout=0.01))
        for msg in neutral:
            send(msg)
        for spec in self.cfg.nodes:
            send(can.Message(arbitration_id=0x000, data=bytes([NMT_PRE_OPERATIONAL, spec.node_id]), is_extended_id=False))
        log.info("CANopen shutdown: set points neutral, %d nodes to pre-operational", len(self.cfg.nodes))


def neutral_frames(contract, cfg: CanopenConfig) -> list[can.Message]:
    """Every valve's set point at 0 (through the contract), then SYNC if the profile runs synchronous."""
    frames = contract.encode_roles({f"{j}.valve_command": 0.0 for j in JOINTS}, CanFrame.build)
    if cfg.sync:
        frames.append(sync_frame(contract, CanFrame.build))
    return frames


# -------------------------------------------------------------------- the pre-flight look
def _known_identities() -> dict[tuple[int, int, int], str]:
    """(vendor, product, revision) -> EDS name, for every EDS shipped with the contract (dbc/eds/)."""
    out = {}
    for path in shipped_eds():
        od = canopen.import_od(str(path), 1)
        info = od.device_information
        out[(int(info.vendor_number or 0), int(info.product_number or 0), int(info.revision_number or 0))] = path.name
    return out


def scan(bus: can.BusABC, cfg: CanopenConfig, duration: float = 1.0, *, read_identity: bool = False) -> list[Check]:
    """Which of the profile's nodes are on the bus, in which NMT state, what they send, and (with
    `read_identity`) whether each is the device of its EDS. Never starts or configures anything."""
    seen: dict[int, dict] = {}
    for msg in frames_from_now(bus, duration):
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            continue
        cob, nid = msg.arbitration_id & 0x780, msg.arbitration_id & 0x7F
        if nid == 0:
            continue
        entry = seen.setdefault(nid, {"heartbeats": [], "state": None, "emcy": [], "pdos": set(), "sdo": 0})
        if cob == HEARTBEAT_BASE and len(msg.data) >= 1:
            entry["heartbeats"].append(time.monotonic())
            entry["state"] = msg.data[0] & 0x7F
        elif cob == EMCY_BASE and len(msg.data) >= 3:
            entry["emcy"].append(int.from_bytes(msg.data[:2], "little"))
        elif cob in TPDO_BASE:
            entry["pdos"].add(msg.arbitration_id)
        elif cob == SDO_TX_BASE:
            entry["sdo"] += 1
    identities = {}
    if read_identity:
        identities = _read_identities(bus, cfg)
    known = _known_identities() if read_identity else {}
    checks = []
    for spec in cfg.nodes:
        e = seen.get(spec.node_id)
        name = f"{spec.name} 0x{spec.node_id:02X}"
        problems, detail = [], []
        if e is None or (not e["heartbeats"] and not e["pdos"] and not e["emcy"]):
            if spec.node_id in identities and isinstance(identities[spec.node_id], tuple):
                detail.append("silent (no heartbeat), answers SDO")
            else:
                checks.append(Check(name, "FAIL", f"not seen in {duration:.1f} s (no heartbeat, PDO or EMCY); "
                                                  f"expected the device of {spec.eds.name}"))
                continue
        else:
            state = NMT_STATES.get(e["state"], "?") if e["state"] is not None else "no heartbeat"
            hb = e["heartbeats"]
            gaps = sorted(b - a for a, b in zip(hb, hb[1:]))
            every = f", heartbeat every {1000 * gaps[len(gaps) // 2]:.0f} ms" if gaps else ""
            detail.append(f"{state}{every}")
            if e["pdos"]:
                detail.append("sending " + ", ".join(f"0x{p:03X}" for p in sorted(e["pdos"])))
            if e["emcy"]:
                codes = sorted({c for c in e["emcy"] if c})
                if codes:
                    problems.append("EMCY " + ", ".join(f"{c:04X}h" for c in codes))
        if read_identity:
            got = identities.get(spec.node_id)
            if isinstance(got, str):
                problems.append(got)
            elif got is not None:
                vendor, product, revision, serial, dtype = got
                match = known.get((vendor, product, revision))
                text = (f"vendor 0x{vendor:08X} product 0x{product:08X} rev 0x{revision:08X} serial 0x{serial:08X}, "
                        + (f"matches {match}" if match else "matches no EDS in dbc/eds/"))
                if (vendor, product, revision) != spec.identity:
                    problems.append(f"identity {text}; the profile expects {spec.eds.name}")
                else:
                    detail.append(text)
        else:
            detail.append(f"identity not read (listen-only; --read-identity reads 1018h over SDO); EDS {spec.eds.name}")
        checks.append(Check(name, "FAIL" if problems else "PASS", "; ".join(problems + detail)))
    for nid, e in sorted(seen.items()):
        if nid not in cfg.by_id() and (e["heartbeats"] or e["pdos"]):
            checks.append(Check(f"node 0x{nid:02X}", "INFO", "on the bus, not in the profile"))
    return checks


def _read_identities(bus: can.BusABC, cfg: CanopenConfig) -> dict[int, tuple | str]:
    """1018h:01-04 and 1000h of each node, by SDO upload only."""
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, timeout=0.05)
    out: dict[int, tuple | str] = {}
    try:
        for spec in cfg.nodes:
            node = network.add_node(spec.node_id, spec.od)
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
            try:
                out[spec.node_id] = tuple(node.sdo[0x1018][k].raw for k in (1, 2, 3, 4)) + (node.sdo[0x1000].raw,)
            except SdoAbortedError as exc:
                out[spec.node_id] = f"SDO abort {exc.code:08X}h reading its identity"
            except SdoCommunicationError:
                out[spec.node_id] = "no SDO answer reading its identity"
    finally:
        network.notifier.stop(timeout=1.0)
    return out
