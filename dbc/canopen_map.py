"""The CANopen part of the bus contract: the profile's [canopen] table, the devices' EDS files, the frames'
IDs and states, and the units.

A CANopen machine's process data (PDOs), heartbeats, EMCY, NMT and SYNC are ordinary CAN frames once
the PDO mapping is fixed. The profile's mapping and the devices' EDS files make the machine's DBC
(dbc/canopen_dbc.py), so that the gateway's fast decode and encode path (dbc/codec.py, IntelLayout)
handles them like any other frame: no SDO and no CANopen library in the 1 kHz tick.

    cfg = canopen_config(profile)               # None for a profile without [canopen]
    node = cfg.for_joint("boom", "valve")       # a NodeSpec: id, EDS, PDOs; node.od its object dictionary

Frames (CiA 301 pre-defined connection set): NMT 000h, SYNC 080h (no counter), EMCY 080h + id,
TPDO1..4 180h/280h/380h/480h + id, RPDO1..4 200h/300h/400h/500h + id, heartbeat 700h + id.

Units: a mapped object's raw value is scaled to SI from an object of the EDS that says its unit
(`SCALES`): a CiA 406 position value in steps of 6005h:01 nm becomes m; a CiA 408 spool set point or
actual value in 1/6311h:01 of full travel becomes the project's normalised -1..1.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from dbc.frame import Frame
from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import JOINTS
from exhil_lib.resources import data_dir, find_resource

DEVICE_KINDS = ("sensor", "valve")

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
HEARTBEAT_BASE = 0x700
SDO_TX_BASE = 0x580          # server -> client
SDO_RX_BASE = 0x600          # client -> server
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)

# NMT states as a heartbeat carries them (CiA 301 7.2.8.3.2.2); bit 7 is the node-guarding toggle
NMT_STATES = {0x00: "BOOTUP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE_OPERATIONAL"}
NMT_COMMANDS = {0x01: "START", 0x02: "STOP", 0x80: "ENTER_PRE_OPERATIONAL", 0x81: "RESET_NODE",
                0x82: "RESET_COMMUNICATION"}

# CiA 408 device state machine, status word bits 0-3 (R M H D), as the Moog ACV manual (B99224-DV018-D-211,
# 5.2) documents them: the low nibble of 6041h names the state
DSM_STATES = {0b0000: "NOT_READY", 0b1000: "INIT", 0b1001: "DISABLED", 0b1011: "HOLD", 0b1111: "ACTIVE",
              0b0111: "FAULT_REACTION", 0b0001: "FAULT_DISABLED", 0b0011: "FAULT_HOLD"}
DSM_ACTIVE = 0b1111


def dsm_state_name(status_word: int) -> str:
    return DSM_STATES.get(int(status_word) & 0x0F, f"0x{int(status_word) & 0x0F:X}")


@dataclass(frozen=True)
class PdoSpec:
    """One PDO of a device as the profile configures it (written over SDO at bring-up)."""

    direction: str                        # "tpdo" (device -> gateway) or "rpdo" (gateway -> device)
    number: int                           # 1..4
    mapping: tuple[tuple[int, int], ...]  # (index, subindex) of each mapped object, in order
    transmission: int                     # 1..240 synchronous (every n-th SYNC), 254/255 event-driven
    event_timer: float = 0.0              # s; TPDO: cycle of an event-driven PDO; RPDO: deadline (0 = off)
    inhibit_time: float = 0.0             # s, TPDO only: the least time between two transmissions
    cob: int | None = None                # a COB-ID other than the pre-defined connection set's (several
                                          # valves may consume one RPDO, each mapping its own slot)

    def cob_id(self, node_id: int) -> int:
        if self.cob is not None:
            return self.cob
        return (TPDO_BASE if self.direction == "tpdo" else RPDO_BASE)[self.number - 1] + node_id

    @property
    def synchronous(self) -> bool:
        return 1 <= self.transmission <= 240

    @property
    def key(self) -> str:
        return f"{self.direction}{self.number}"


@dataclass(frozen=True)
class NodeSpec:
    name: str                 # e.g. boom_valve
    node_id: int
    device: str               # "sensor" or "valve"
    joint: str
    eds: Path
    pdos: tuple[PdoSpec, ...]
    serial: int = 0           # the emulated device's serial number (1018h:04); a real one reports its own

    @cached_property
    def od(self):
        """The object dictionary of this node from its EDS (canopen's EDS reader), with $NODEID resolved."""
        import canopen
        return canopen.import_od(str(self.eds), self.node_id)

    @property
    def upper(self) -> str:
        return self.name.upper()

    def pdo(self, key: str) -> PdoSpec | None:
        return next((p for p in self.pdos if p.key == key), None)

    @property
    def identity(self) -> tuple[int, int, int]:
        """(vendor ID, product code, revision number) as the EDS's [DeviceInfo] states them."""
        info = self.od.device_information
        return int(info.vendor_number or 0), int(info.product_number or 0), int(info.revision_number or 0)


@dataclass(frozen=True)
class CanopenConfig:
    nodes: tuple[NodeSpec, ...]
    sync: bool = True                        # a SYNC producer at the loop's rate
    heartbeat_time: float = 0.01             # s, written to every node's 1017h
    heartbeat_consumer_time: float = 0.03    # s: a node silent this long is lost
    emcy_inhibit_time: float = 0.0           # s, written to 1015h where the EDS has it (0: left as it is)
    sdo_timeout: float = 0.5                 # s per SDO request
    boot_timeout: float = 2.0                # s to wait for a node's boot-up after its reset
    dsm_timeout: float = 0.5                 # s for a valve to reach each state of its device state machine
    source: str = ""
    extra: dict = field(default_factory=dict)

    def node(self, name: str) -> NodeSpec:
        for n in self.nodes:
            if n.name == name:
                return n
        raise NotFound(f"no CANopen node {name!r} in {self.source} (has {', '.join(n.name for n in self.nodes)})")

    def by_id(self) -> dict[int, NodeSpec]:
        return {n.node_id: n for n in self.nodes}

    def devices(self, kind: str) -> list[NodeSpec]:
        return [n for n in self.nodes if n.device == kind]

    def for_joint(self, joint: str, kind: str) -> NodeSpec:
        for n in self.nodes:
            if n.joint == joint and n.device == kind:
                return n
        raise NotFound(f"{self.source}: no CANopen {kind} for the {joint}")


EDS_FOLDER = "eds"             # the contract's EDS files: dbc/eds/, package data of dbc


def find_eds(name_or_path: str | Path, base: Path | None = None) -> Path:
    """An EDS file by name (dbc/eds/<name>.eds, installed with the contract) or by path (relative to `base`)."""
    p = Path(name_or_path)
    if base is not None and not p.is_absolute() and (base / p).is_file():
        return (base / p).resolve()
    return find_resource("EDS", name_or_path, "dbc", suffix=".eds", folder=EDS_FOLDER)


def shipped_eds() -> list[Path]:
    """Every EDS file shipped with the contract (dbc/eds/*.eds)."""
    return sorted(data_dir("dbc", EDS_FOLDER).glob("*.eds"))


def _index(text: str, where: str) -> tuple[int, int]:
    """'6300:1' / '0x6300:0x01' / '6004' -> (0x6300, 1), (0x6004, 0); index in hex as EDS files write it."""
    m = re.fullmatch(r"(?:0x)?([0-9A-Fa-f]{4})(?::(?:0x)?([0-9A-Fa-f]{1,2}))?", str(text).strip())
    if not m:
        raise BadValue(f"{where}: {text!r} is not an object INDEX or INDEX:SUB (hex, e.g. 6300:1)")
    return int(m.group(1), 16), int(m.group(2) or "0", 16)


def _pdo(key: str, d: dict, where: str) -> PdoSpec:
    m = re.fullmatch(r"(tpdo|rpdo)([1-4])", key)
    if not m:
        raise BadValue(f"{where}: {key!r} is not tpdo1..4 or rpdo1..4")
    known = {"map", "transmission", "event_timer", "inhibit_time", "cob_id"}
    if set(d) - known:
        raise BadValue(f"{where}.{key}: unknown keys {sorted(set(d) - known)} (known: {sorted(known)})")
    trans = int(d.get("transmission", 254))
    if not (1 <= trans <= 240 or trans in (254, 255)):
        raise BadValue(f"{where}.{key}: transmission {trans} is not 1..240 (synchronous) or 254/255 (event)")
    cob = d.get("cob_id")
    if cob is not None and not 0x001 <= int(cob) <= 0x7FF:
        raise BadValue(f"{where}.{key}: cob_id {cob!r} is not an 11-bit CAN ID")
    return PdoSpec(m.group(1), int(m.group(2)), tuple(_index(x, f"{where}.{key}") for x in d.get("map", [])),
                   trans, float(d.get("event_timer", 0.0)), float(d.get("inhibit_time", 0.0)),
                   None if cob is None else int(cob))


def canopen_config(profile) -> CanopenConfig | None:
    """The profile's [canopen] table, checked against the EDS files; None if the profile has none."""
    d = (getattr(profile, "extra", None) or {}).get("canopen")
    if d is None:
        return None
    source = str(getattr(profile, "source", "profile"))
    base = Path(source).parent if source else None
    devices = d.get("devices", {})
    nodes = []
    for name, nd in d.get("nodes", {}).items():
        where = f"{source} [canopen.nodes] {name}"
        kind = nd.get("device")
        if kind not in DEVICE_KINDS:
            raise BadValue(f"{where}: device {kind!r} is not one of {', '.join(DEVICE_KINDS)}")
        joint = nd.get("joint")
        if joint not in JOINTS:
            raise BadValue(f"{where}: joint {joint!r} is not one of {', '.join(JOINTS)}")
        node_id = int(nd.get("id", 0))
        if not 1 <= node_id <= 127:
            raise BadValue(f"{where}: node id {node_id} is not 1..127")
        dev = {**devices.get(kind, {}), **{k: v for k, v in nd.items() if k not in ("id", "device", "joint", "serial")}}
        eds = find_eds(dev.get("eds", ""), base)
        pdos = tuple(_pdo(k, v, f"{source} [canopen.devices.{kind}]") for k, v in dev.items() if k != "eds")
        nodes.append(NodeSpec(name, node_id, kind, joint, eds, pdos, int(nd.get("serial", 0))))
    ids = [n.node_id for n in nodes]
    if len(set(ids)) != len(ids):
        raise BadValue(f"{source} [canopen.nodes]: node ids {ids} are not all different")
    known = {"nodes", "devices", "sync", "heartbeat_time", "heartbeat_consumer_time", "emcy_inhibit_time",
             "sdo_timeout", "boot_timeout", "dsm_timeout"}
    cfg = CanopenConfig(tuple(nodes), bool(d.get("sync", True)), float(d.get("heartbeat_time", 0.01)),
                        float(d.get("heartbeat_consumer_time", 0.03)), float(d.get("emcy_inhibit_time", 0.0)),
                        float(d.get("sdo_timeout", 0.5)), float(d.get("boot_timeout", 2.0)),
                        float(d.get("dsm_timeout", 0.5)), source,
                        {k: v for k, v in d.items() if k not in known})
    for n in cfg.nodes:
        for p in n.pdos:
            for index, sub in p.mapping:
                mapped_object(n, index, sub)          # raises if the EDS has no such mappable object
            if p.synchronous and not cfg.sync:
                raise BadValue(f"{source}: {n.name} {p.key} is synchronous (transmission {p.transmission}) "
                               "but [canopen] sync = false: nothing would trigger it")
    for joint in JOINTS:
        for kind in DEVICE_KINDS:
            cfg.for_joint(joint, kind)
    return cfg


def is_dummy(index: int) -> bool:
    """CiA 301 dummy mapping: a data type's index (0001h-0007h) maps a gap of its size in an RPDO."""
    return 0x0001 <= index <= 0x0007


def mapped_object(node: NodeSpec, index: int, sub: int):
    """The EDS variable at index:sub that a PDO may map (a dummy where the EDS's [DummyUsage] allows it)."""
    od = node.od
    if index not in od:
        what = "a dummy mapping of" if is_dummy(index) else "object"
        raise BadValue(f"{node.name}: its EDS {node.eds.name} has no {what} {index:04X}h")
    obj = od[index]
    if is_dummy(index):
        return obj
    if not hasattr(obj, "data_type"):
        if sub not in obj:
            raise BadValue(f"{node.name}: object {index:04X}h of {node.eds.name} has no sub-index {sub}")
        obj = obj[sub]
    if not obj.pdo_mappable:
        raise BadValue(f"{node.name}: {index:04X}h:{sub:02X} ({obj.name}) is not PDO-mappable in {node.eds.name}")
    return obj


# ----------------------------------------------------------------------------------- units
def _default(node: NodeSpec, index: int, sub: int = 0):
    obj = node.od[index]
    if not hasattr(obj, "data_type"):
        obj = obj[sub]
    return obj.default


def _spool_scale(node):
    return 1.0 / float(_default(node, 0x6311, 1))


# (index, sub) -> (how to scale the raw value to SI from the EDS, unit, minimum, maximum). A set point is
# clamped to -1..1 at encoding (full spool travel), an actual value decodes up to the INT16 range.
SCALES = {
    (0x6004, 0): (lambda n: float(_default(n, 0x6005, 1)) * 1e-9, "m", None, None),
    (0x6300, 1): (_spool_scale, "", -1.0, 1.0),
    (0x6301, 1): (_spool_scale, "", None, None),
}


def measuring_step(node: NodeSpec) -> float:
    """A CiA 406 sensor's position step in m (6005h:01, nm)."""
    return SCALES[(0x6004, 0)][0](node)


def spool_step(node: NodeSpec) -> float:
    """A CiA 408 valve's set-point step as a share of full travel (1 / 6311h:01)."""
    return _spool_scale(node)


# ----------------------------------------------------------------------------------- the frames at run time
def sync_frame(contract, frame=Frame):
    """The SYNC frame of a CANopen contract's DBC (no counter, no data), as frame(ID, payload, extended):
    the gateway sends it after its set points, once a tick, where the profile has `sync = true`."""
    m = contract.db.get_message_by_frame_id(SYNC_ID)
    return frame(m.frame_id, bytearray(m.length), m.is_extended_frame)


def device_reads(cfg: CanopenConfig) -> list[int]:
    """The CAN IDs the machine's devices read: NMT, SYNC (where the profile has it), the set-point RPDOs
    and every node's SDO requests (the plant's receive filter on a CANopen profile)."""
    ids = [NMT_ID] + ([SYNC_ID] if cfg.sync else [])
    for n in cfg.nodes:
        ids.append(SDO_RX_BASE + n.node_id)
        ids += [p.cob_id(n.node_id) for p in n.pdos if p.direction == "rpdo"]
    return sorted(set(ids))
