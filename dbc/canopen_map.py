"""The CANopen part of the bus contract: the profile's [canopen] table, the EDS files, and the DBC made
from them.

A CANopen machine's process data (PDOs), heartbeats, EMCY, NMT and SYNC are ordinary CAN frames once
the PDO mapping is fixed. This module turns the profile's mapping and the devices' EDS files into DBC
messages, so that the gateway's fast decode and encode path (dbc/codec.py, IntelLayout) handles them
like any other frame: no SDO and no CANopen library in the 1 kHz tick.

    cfg = canopen_config(profile)               # None for a profile without [canopen]
    db = build_database(cfg, profile.timing)    # a cantools Database, in memory
    text = dbc_text(cfg, profile.timing)        # the same as DBC text (dbc/canopen.dbc is this output)

`python -m dbc.canopen_map --profile canopen -o dbc/canopen.dbc` writes the DBC a profile names;
`--check` says whether the file on disk is what the profile and the EDS files give (a test runs it).

Frames (CiA 301 pre-defined connection set): NMT 000h, SYNC 080h (no counter), EMCY 080h + id,
TPDO1..4 180h/280h/380h/480h + id, RPDO1..4 200h/300h/400h/500h + id, heartbeat 700h + id. The ECU
interlock frames of dbc/excavator.dbc (ECU_STATUS, BENCH_REQUEST, GATEWAY_STATUS, SIM_TICK) stay on
the bus and are copied in; the bench's VALVE_CMD (080h) would collide with SYNC and is left out.

Units: a mapped object's raw value is scaled to SI from an object of the EDS that says its unit
(`SCALES`): a CiA 406 position value in steps of 6005h:01 nm becomes m; a CiA 408 spool set point or
actual value in 1/6311h:01 of full travel becomes the project's normalised -1..1.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cantools

from dbc.frame import Frame
from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import JOINTS
from exhil_lib.resources import data_dir, find_resource

DEVICE_KINDS = ("sensor", "valve")
INTERLOCK_MESSAGES = ("BENCH_REQUEST", "ECU_STATUS", "GATEWAY_STATUS", "SIM_TICK")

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

_SIZES = {1: 1, 2: 8, 3: 16, 4: 32, 5: 8, 6: 16, 7: 32, 0x15: 64, 0x1B: 64}
_SIGNED = {2, 3, 4, 0x15}


def measuring_step(node: NodeSpec) -> float:
    """A CiA 406 sensor's position step in m (6005h:01, nm)."""
    return SCALES[(0x6004, 0)][0](node)


def spool_step(node: NodeSpec) -> float:
    """A CiA 408 valve's set-point step as a share of full travel (1 / 6311h:01)."""
    return _spool_scale(node)


def signal_name(obj) -> str:
    """'Position value' -> PositionValue, 'Set-point' -> SetPoint (DBC signal names from the EDS)."""
    words = re.split(r"[^0-9A-Za-z]+", obj.name)
    return "".join(w[:1].upper() + w[1:] for w in words if w)


# ----------------------------------------------------------------------------------- the DBC
@dataclass
class _Sig:
    name: str
    start: int
    length: int
    signed: bool
    scale: float = 1.0
    offset: float = 0.0
    minimum: float | None = None
    maximum: float | None = None
    unit: str = ""
    receivers: str = "Vector__XXX"
    choices: dict | None = None
    comment: str = ""


@dataclass
class _Msg:
    frame_id: int
    name: str
    length: int
    sender: str
    signals: list
    cycle_ms: int = 0
    comment: str = ""


def _range(sig: _Sig) -> tuple[float, float]:
    lo_raw = -(1 << (sig.length - 1)) if sig.signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.signed else (1 << sig.length) - 1
    lo, hi = lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset
    return (sig.minimum if sig.minimum is not None else lo), (sig.maximum if sig.maximum is not None else hi)


def _num(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else str(int(x))


def canopen_messages(cfg: CanopenConfig, timing) -> list[_Msg]:
    period_ms = max(1, int(round(timing.period * 1000)))
    hb_ms = int(round(cfg.heartbeat_time * 1000))
    gw = "GATEWAY"
    msgs = [_Msg(NMT_ID, "NMT", 2, gw, [
        _Sig("Command", 0, 8, False, choices={v: k for v, k in NMT_COMMANDS.items()}, receivers="",
             comment="NMT command specifier (CiA 301): 1 start, 2 stop, 128 pre-operational, 129 reset node, "
                     "130 reset communication."),
        _Sig("NodeId", 8, 8, False, receivers="", comment="Addressed node, 0 = all nodes.")],
        comment="NMT module control (CiA 301), from the gateway as NMT master: bring-up and shutdown only.")]
    if cfg.sync:
        msgs.append(_Msg(SYNC_ID, "SYNC", 0, gw, [], period_ms,
                         "SYNC (CiA 301, no counter) at the loop's rate: synchronous TPDOs are sent and "
                         "synchronous RPDOs take effect on it."))
    shared = _shared_rpdos(cfg)
    done_shared: set[int] = set()
    for n in cfg.nodes:
        up = n.upper
        for p in n.pdos:
            cob = p.cob_id(n.node_id)
            users = shared.get(cob) if p.direction == "rpdo" else None
            if users and cob in done_shared:
                continue
            sigs, bit = [], 0
            for node, pdo in (users or [(n, p)]):
                s_, bit = _pdo_signals(node, pdo, prefix=bool(users))
                sigs += s_
            if bit > 64:
                raise BadValue(f"{n.name} {p.key}: {bit} bits mapped, a PDO carries at most 64")
            if p.direction == "rpdo":
                cycle = period_ms                      # the gateway writes its set points every tick
            elif p.synchronous:
                cycle = period_ms * p.transmission
            else:
                cycle = int(round(p.event_timer * 1000))
            kind = (f"synchronous, every {p.transmission}. SYNC" if p.synchronous else
                    f"event-driven (type {p.transmission}), event timer {p.event_timer * 1000:g} ms")
            sender = up if p.direction == "tpdo" else gw
            if users:
                done_shared.add(cob)
                names = ", ".join(f"{u.name} (node {u.node_id})" for u, _ in users)
                msgs.append(_Msg(cob, shared_rpdo_name(users[0][0], p), (bit + 7) // 8, sender, sigs, cycle,
                                 f"{p.key.upper()} consumed by {names}: each maps its own slot, dummies for the "
                                 f"others' (CiA 301 dummy mapping); {kind}."))
            else:
                msgs.append(_Msg(cob, f"{up}_{p.key.upper()}", (bit + 7) // 8, sender, sigs, cycle,
                                 f"{p.key.upper()} of {n.name} (node {n.node_id}), {kind}."))
        msgs.append(_Msg(EMCY_BASE + n.node_id, f"{up}_EMCY", 8, up, [
            _Sig("ErrorCode", 0, 16, False, receivers=gw, comment="Emergency error code (CiA 301 table 21, device profile)."),
            _Sig("ErrorRegister", 16, 8, False, receivers=gw, comment="Object 1001h at the time of the EMCY."),
            _Sig("ManufacturerError", 24, 40, False, receivers=gw)],
            comment=f"EMCY of {n.name}: on an error, and with code 0 when the errors are gone."))
        msgs.append(_Msg(HEARTBEAT_BASE + n.node_id, f"{up}_HEARTBEAT", 1, up, [
            _Sig("NmtState", 0, 7, False, receivers=gw, choices=dict(NMT_STATES)),
            _Sig("Toggle", 7, 1, False, receivers=gw, comment="Node guarding only; 0 in a heartbeat.")],
            hb_ms, f"Heartbeat of {n.name} (producer time 1017h = {hb_ms} ms), also its boot-up (state 0)."))
    return msgs


def _pdo_signals(n: NodeSpec, p: PdoSpec, prefix: bool) -> tuple[list, int]:
    """The DBC signals of one node's PDO mapping (dummies leave gaps) and its length in bits."""
    sigs, bit = [], 0
    receivers = "GATEWAY" if p.direction == "tpdo" else n.upper
    for index, sub in p.mapping:
        obj = mapped_object(n, index, sub)
        length = _SIZES.get(obj.data_type)
        if length is None:
            raise BadValue(f"{n.name} {p.key}: {obj.name} has a data type ({obj.data_type}) a PDO "
                           "layout here cannot carry (integers only)")
        if not is_dummy(index):
            scale, unit, lo, hi = 1.0, "", None, None
            rule = SCALES.get((index, sub))
            if rule is not None:
                scale, unit, lo, hi = rule[0](n), rule[1], rule[2], rule[3]
            name = signal_name(obj)
            if prefix:
                name = "".join(w.capitalize() for w in n.name.split("_")) + name
            sigs.append(_Sig(name, bit, length, obj.data_type in _SIGNED, scale, 0.0, lo, hi,
                             unit, receivers, comment=f"{index:04X}h:{sub:02X} {obj.name} of {n.name} ({n.eds.name})"))
        bit += length
    return sigs, bit


def _shared_rpdos(cfg: CanopenConfig) -> dict[int, list]:
    """COB-ID -> [(node, pdo)] for the RPDOs that several nodes consume; their mappings must have one length
    and must not both map a real object into the same bits."""
    by_cob: dict[int, list] = {}
    for n in cfg.nodes:
        for p in n.pdos:
            if p.direction == "rpdo":
                by_cob.setdefault(p.cob_id(n.node_id), []).append((n, p))
    shared = {cob: users for cob, users in by_cob.items() if len(users) > 1}
    for cob, users in shared.items():
        lengths, used = set(), {}
        for n, p in users:
            sigs, bit = _pdo_signals(n, p, prefix=True)
            lengths.add(bit)
            for s in sigs:
                for b in range(s.start, s.start + s.length):
                    if b in used:
                        raise BadValue(f"RPDO 0x{cob:03X}: {n.name} and {used[b]} both map bit {b} "
                                       "(a shared RPDO needs dummies where the others' slots are)")
                    used[b] = n.name
        if len(lengths) != 1:
            raise BadValue(f"RPDO 0x{cob:03X}: its consumers map {sorted(lengths)} bits: one length for all")
    return shared


def shared_rpdo_name(node: NodeSpec, p: PdoSpec) -> str:
    return f"{node.device.upper()}S_{p.key.upper()}"


def dbc_text(cfg: CanopenConfig, timing, interlock_dbc: str | Path | None = None) -> str:
    """The DBC of a CANopen machine: its CANopen frames, plus the ECU interlock frames of the bench DBC."""
    from dbc.codec import DBC_DIR
    bench = cantools.database.load_file(str(interlock_dbc or DBC_DIR / "excavator.dbc"), strict=True)
    msgs = []
    for name in INTERLOCK_MESSAGES:
        m = bench.get_message_by_name(name)
        attrs = m.dbc.attributes if m.dbc is not None else {}
        sigs = [_Sig(s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset), s.minimum, s.maximum,
                     s.unit or "", ",".join(s.receivers) or "Vector__XXX",
                     {int(v): str(k) for v, k in s.choices.items()} if s.choices else None,
                     (s.comment or "")) for s in m.signals]
        mm = _Msg(m.frame_id, m.name, m.length, m.senders[0] if m.senders else "Vector__XXX", sigs,
                  int(m.cycle_time or 0), m.comment or "")
        mm.attrs = {k: attrs[k].value for k in ("GenMsgSendType", "GenMsgDelayTime", "E2EDataId", "SimulationOnly")
                    if k in attrs}
        msgs.append(mm)
    msgs += canopen_messages(cfg, timing)
    nodes = ["GATEWAY", "ECU", "BENCH", "PLANT_SIM"] + [n.upper for n in cfg.nodes]
    out = [f'VERSION "excavator-hil CANopen machine contract, generated from {Path(cfg.source).name} and its EDS files"',
           "", "", "NS_ :", "\tNS_DESC_", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_", "\tVAL_TABLE_",
           "", "BS_:", "", "BU_: " + " ".join(nodes), "", ""]
    for m in msgs:
        out.append(f"BO_ {m.frame_id} {m.name}: {m.length} {m.sender}")
        for s in m.signals:
            lo, hi = _range(s)
            out.append(f" SG_ {s.name} : {s.start}|{s.length}@1{'-' if s.signed else '+'} "
                       f"({_num(s.scale) if s.scale != 1 else '1'},{_num(s.offset)}) [{_num(lo)}|{_num(hi)}] "
                       f'"{s.unit}" {s.receivers or "Vector__XXX"}')
        out.append("")
    out.append("")
    out.append('CM_ "CANopen machine: CiA 408 proportional valves and CiA 406 position sensors behind the gateway as '
               'NMT master, plus the bench ECU interlock frames. Generated by python -m dbc.canopen_map; do not edit.";')
    for m in msgs:
        if m.comment:
            out.append(f'CM_ BO_ {m.frame_id} "{_q(m.comment)}";')
        for s in m.signals:
            if s.comment:
                out.append(f'CM_ SG_ {m.frame_id} {s.name} "{_q(s.comment)}";')
    out += ['BA_DEF_  "BusType" STRING ;', 'BA_DEF_  "Baudrate" INT 0 1000000;',
            'BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_ BO_  "GenMsgSendType" ENUM  "Cyclic","Event";',
            'BA_DEF_ BO_  "GenMsgDelayTime" INT 0 65535;', 'BA_DEF_ BO_  "E2EDataId" INT 0 255;',
            'BA_DEF_ BO_  "SimulationOnly" INT 0 1;', 'BA_DEF_ BO_  "CANopenNodeId" INT 0 127;',
            'BA_DEF_DEF_  "BusType" "CAN";', 'BA_DEF_DEF_  "Baudrate" 1000000;', 'BA_DEF_DEF_  "GenMsgCycleTime" 0;',
            'BA_DEF_DEF_  "GenMsgSendType" "Cyclic";', 'BA_DEF_DEF_  "GenMsgDelayTime" 0;',
            'BA_DEF_DEF_  "E2EDataId" 0;', 'BA_DEF_DEF_  "SimulationOnly" 0;', 'BA_DEF_DEF_  "CANopenNodeId" 0;',
            'BA_ "BusType" "CAN";', 'BA_ "Baudrate" 1000000;']
    ids = {n.upper: n.node_id for n in cfg.nodes}
    for m in msgs:
        if m.cycle_ms:
            out.append(f'BA_ "GenMsgCycleTime" BO_ {m.frame_id} {m.cycle_ms};')
        else:
            out.append(f'BA_ "GenMsgSendType" BO_ {m.frame_id} 1;')
        for k, v in getattr(m, "attrs", {}).items():
            if k == "GenMsgSendType" and not m.cycle_ms:
                continue
            out.append(f'BA_ "{k}" BO_ {m.frame_id} {v};')
        node = next((u for u in ids if m.name.startswith(u + "_")), None)
        if node is not None:
            out.append(f'BA_ "CANopenNodeId" BO_ {m.frame_id} {ids[node]};')
    for m in msgs:
        for s in m.signals:
            if s.choices:
                out.append(f"VAL_ {m.frame_id} {s.name} " + " ".join(f'{v} "{k}"' for v, k in sorted(s.choices.items()))
                           + " ;")
    return "\n".join(out) + "\n"


def _q(text: str) -> str:
    return text.replace('"', "'")


def build_database(cfg: CanopenConfig, timing) -> cantools.database.Database:
    return cantools.database.load_string(dbc_text(cfg, timing), "dbc", strict=True)


def standard_roles(cfg: CanopenConfig) -> dict[str, str]:
    """role -> MESSAGE.Signal for every role the nodes use on a CANopen machine, from the PDO mapping."""
    roles = {"canopen.nmt_command": "NMT.Command", "canopen.nmt_node": "NMT.NodeId"}
    wanted = {("sensor", 0x6004, 0): "position", ("valve", 0x6300, 1): "valve_command",
              ("valve", 0x6301, 1): "spool_feedback", ("valve", 0x6041, 0): "valve_status_word"}
    shared = _shared_rpdos(cfg)
    for n in cfg.nodes:
        for p in n.pdos:
            users = shared.get(p.cob_id(n.node_id)) if p.direction == "rpdo" else None
            for index, sub in p.mapping:
                role = wanted.get((n.device, index, sub))
                if role is None:
                    continue
                name = signal_name(mapped_object(n, index, sub))
                if users:
                    prefix = "".join(w.capitalize() for w in n.name.split("_"))
                    roles[f"{n.joint}.{role}"] = f"{shared_rpdo_name(users[0][0], p)}.{prefix}{name}"
                else:
                    roles[f"{n.joint}.{role}"] = f"{n.upper}_{p.key.upper()}.{name}"
        roles[f"{n.name}.nmt_state"] = f"{n.upper}_HEARTBEAT.NmtState"
        roles[f"{n.name}.emcy_code"] = f"{n.upper}_EMCY.ErrorCode"
        roles[f"{n.name}.emcy_register"] = f"{n.upper}_EMCY.ErrorRegister"
    return roles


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


def bus_ids(cfg: CanopenConfig) -> dict[int, str]:
    """Every CAN ID a CANopen machine's devices may use (PDOs, EMCY, heartbeat, both SDO channels), plus
    NMT and SYNC: for the collision check. An ID used twice raises."""
    ids: dict[int, str] = {}
    shared, added_shared = _shared_rpdos(cfg), set()

    def add(i, what):
        if i in ids:
            raise BadValue(f"CAN ID 0x{i:03X} is used by both {ids[i]} and {what}")
        ids[i] = what
    add(NMT_ID, "NMT")
    add(SYNC_ID, "SYNC")
    for n in cfg.nodes:
        add(EMCY_BASE + n.node_id, f"{n.name} EMCY")
        add(HEARTBEAT_BASE + n.node_id, f"{n.name} heartbeat")
        add(SDO_TX_BASE + n.node_id, f"{n.name} SDO server->client")
        add(SDO_RX_BASE + n.node_id, f"{n.name} SDO client->server")
        for p in n.pdos:
            cob = p.cob_id(n.node_id)
            if p.direction == "rpdo" and cob in shared:
                if cob not in added_shared:             # one ID, however many consume it
                    add(cob, f"shared {p.key} of the {n.device}s")
                    added_shared.add(cob)
                continue
            add(cob, f"{n.name} {p.key}")
    return ids


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dbc.canopen_map", description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="canopen")
    ap.add_argument("-o", "--output", help="write the DBC here (default: stdout)")
    ap.add_argument("--check", action="store_true", help="exit 1 if the profile's DBC file differs from what "
                                                         "its [canopen] table and EDS files give")
    args = ap.parse_args(argv)
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile)
    cfg = canopen_config(profile)
    if cfg is None:
        print(f"profile {profile.name} has no [canopen] table", file=sys.stderr)
        return 2
    text = dbc_text(cfg, profile.timing)
    if args.check:
        same = Path(profile.dbc_path).read_text() == text
        print(f"{profile.dbc_path}: " + ("up to date" if same else
              f"differs from its profile and EDS files: python -m dbc.canopen_map --profile {args.profile} "
              f"-o {profile.dbc_path}"))
        return 0 if same else 1
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

