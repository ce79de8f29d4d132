"""Worst-case bus load of a DBC, from its frame lengths and cycle times.

Classical CAN frame length with n data bytes, worst-case bit stuffing (Davis, Burns, Bril, Lukkien
2007, as in can-utils' canbusload), interframe space included:
    standard 11-bit ID:  55 + 10 n bits   (47 + 8 n without stuffing)
    extended 29-bit ID:  80 + 10 n bits   (67 + 8 n)
Cyclic frames count at 1 / GenMsgCycleTime. Event frames (no cycle time) count at their minimum
interval GenMsgDelayTime where the DBC gives one, and are listed apart otherwise. Frames with the
attribute SimulationOnly = 1 (the lockstep clock of a bench run) are not part of a machine's bus and
are left out; `report` says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import cantools


def frame_bits(data_bytes: int, extended: bool, worst_case: bool = True) -> int:
    if worst_case:
        return (80 if extended else 55) + 10 * data_bytes
    return (67 if extended else 47) + 8 * data_bytes


@dataclass
class FrameLoad:
    name: str
    frame_id: int
    extended: bool
    length: int
    interval_ms: float | None
    kind: str             # "cyclic", "event (min interval)", "event (unbounded)"
    bits: int

    @property
    def bits_per_second(self) -> float:
        return 0.0 if not self.interval_ms else self.bits * 1000.0 / self.interval_ms


def _attr(message, name):
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return attrs[name].value if name in attrs else None


def frame_loads(db: cantools.database.Database) -> list[FrameLoad]:
    """Loads of the frames of the machine contract (frames marked SimulationOnly are not on a machine bus)."""
    out = []
    for m in db.messages:
        if _attr(m, "SimulationOnly"):
            continue
        bits = frame_bits(m.length, m.is_extended_frame)
        if m.cycle_time:
            out.append(FrameLoad(m.name, m.frame_id, m.is_extended_frame, m.length, float(m.cycle_time), "cyclic", bits))
        else:
            delay = _attr(m, "GenMsgDelayTime")
            if delay:
                out.append(FrameLoad(m.name, m.frame_id, m.is_extended_frame, m.length, float(delay),
                                     "event (min interval)", bits))
            else:
                out.append(FrameLoad(m.name, m.frame_id, m.is_extended_frame, m.length, None, "event (unbounded)", bits))
    return sorted(out, key=lambda f: (f.extended, f.frame_id))


def bus_load(db: cantools.database.Database, bitrate: int) -> tuple[float, list[FrameLoad]]:
    loads = frame_loads(db)
    total = sum(f.bits_per_second for f in loads)
    return 100.0 * total / bitrate, loads


def report(db: cantools.database.Database, bitrate: int, source: str = "") -> str:
    percent, loads = bus_load(db, bitrate)
    w = max([22] + [len(f.name) + 1 for f in loads])      # the frame-name column fits the longest name
    lines = [f"worst-case bus load of {source or 'the DBC'} at {bitrate} bit/s "
             "(worst-case bit stuffing, interframe space included)", "",
             f"{'frame':<{w}}{'id':>11}{'dlc':>5}{'every':>10}{'bits':>7}{'kbit/s':>9}{'share':>8}"]
    for f in loads:
        fid = f"0x{f.frame_id:08X}" if f.extended else f"0x{f.frame_id:03X}"
        every = f"{f.interval_ms:g} ms" if f.interval_ms else "event"
        kbps = f.bits_per_second / 1000.0
        share = 100.0 * f.bits_per_second / bitrate
        lines.append(f"{f.name:<{w}}{fid:>11}{f.length:>5}{every:>10}{f.bits:>7}{kbps:>9.1f}{share:>7.1f}%"
                     + ("" if f.kind == "cyclic" else f"  ({f.kind})"))
    sim = [m.name for m in db.messages if _attr(m, "SimulationOnly")]
    if sim:
        lines.append("")
        lines.append("not on a machine bus (SimulationOnly, lockstep bench runs): " + ", ".join(sim))
    unbounded = [f.name for f in loads if f.kind == "event (unbounded)"]
    if unbounded:
        lines.append("")
        lines.append("not counted (event frames without GenMsgDelayTime): " + ", ".join(unbounded))
    lines.append("")
    lines.append(f"bus load: {percent:.1f} %")
    return "\n".join(lines)
