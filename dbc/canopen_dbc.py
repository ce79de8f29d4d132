"""A CANopen machine's DBC, made from its profile's [canopen] table and its devices' EDS files
(dbc/canopen_map.py reads both): every PDO, EMCY, heartbeat, NMT and SYNC frame as a DBC message, so that
the gateway's fast path (dbc/codec.py) handles them like any other frame.

    text = dbc_text(cfg, profile.timing)        # DBC text (dbc/canopen.dbc is this output)
    db = build_database(cfg, profile.timing)    # the same as a cantools Database, in memory
    roles = standard_roles(cfg)                 # role -> MESSAGE.Signal, from the PDO mapping
    ids = bus_ids(cfg)                          # every CAN ID the machine uses; one used twice raises

`exhil canopen dbc --profile canopen -o dbc/canopen.dbc` writes the DBC a profile names; `--check` says
whether the file on disk is what the profile and the EDS files give (a test runs it).

The ECU interlock frames of dbc/excavator.dbc (ECU_STATUS, BENCH_REQUEST, GATEWAY_STATUS, SIM_TICK) stay on
the bus and are copied in; the bench's VALVE_CMD (080h) would collide with SYNC and is left out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cantools

from dbc.canopen_map import (EMCY_BASE, HEARTBEAT_BASE, NMT_COMMANDS, NMT_ID, NMT_STATES, SCALES, SDO_RX_BASE,
                             SDO_TX_BASE, SYNC_ID, CanopenConfig, NodeSpec, PdoSpec, is_dummy, mapped_object)
from exhil_lib.errors import BadValue

INTERLOCK_MESSAGES = ("BENCH_REQUEST", "ECU_STATUS", "GATEWAY_STATUS", "SIM_TICK")

# a PDO-mappable integer's EDS data type -> its length in bits, and the signed ones
_SIZES = {1: 1, 2: 8, 3: 16, 4: 32, 5: 8, 6: 16, 7: 32, 0x15: 64, 0x1B: 64}
_SIGNED = {2, 3, 4, 0x15}


def signal_name(obj) -> str:
    """'Position value' -> PositionValue, 'Set-point' -> SetPoint (DBC signal names from the EDS)."""
    words = re.split(r"[^0-9A-Za-z]+", obj.name)
    return "".join(w[:1].upper() + w[1:] for w in words if w)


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
               'NMT master, plus the bench ECU interlock frames. Generated by exhil canopen dbc; do not edit.";')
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
