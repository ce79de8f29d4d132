"""The telemetry schema, version 1: key expressions, streams, columns, units, and the batch codec.

Every key starts with `excavator/<machine>/<node>/` (node: gateway, plant, ecu):

    <node>/alive     liveliness token, while the node's telemetry is up
    <node>/info      queryable: schema, status and configuration of the node (JSON)
    <node>/status    JSON, 1 Hz and on every change of state
    <node>/events    JSON, one sample per event (faults, mode changes, cycle phases, end of run)
    gateway/joints   per-tick batch (binary, below), every 10 ms: what the controller saw and did
    gateway/loop     JSON, 10 Hz: loop statistics of the last 100 ms, drop counters
    plant/state      per-tick batch (binary), every 10 ms: the plant's true state, for evaluation
    ecu/request      queryable, only where enabled: operator requests (auto, estop, ...), see docs

A per-tick batch ("application/x-exhil-telemetry;v=1", named in every Zenoh sample's encoding) is a
40-byte little-endian header followed by one block per column, in the order of the stream's column
table, each block `n` rows of `width` values of the column's dtype (little-endian, struct of arrays):

    magic  4s  b"EXHT"       version  u8  1          stream  u8  (1 gateway/joints, 2 plant/state)
    header u16 40            seq      u32 batch number of this stream, from 0, +1 per batch
    n      u32 rows          first    i64 tick of the first row (rows are consecutive ticks)
    dropped u64 rows lost at the source so far (ring overflow), cumulative
    epoch_ns i64 the node's wall clock (ns since 1970) at its t = 0

`decode_batch(payload)` returns the header and the columns as numpy arrays; `Stream.describe()` is the
machine-readable form of the tables below (also in the `info` reply). JSON samples are UTF-8 objects
("application/json;exhil/v1"); NaN is written as null.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = 1
ROOT = "excavator"
BATCH_ENCODING = "application/x-exhil-telemetry;v=1"
JSON_ENCODING = "application/json;exhil/v1"
NODES = ("gateway", "plant", "ecu")
JOINT_ORDER = ("boom", "arm", "bucket")

PHASES = ("idle", "approach", "cycle", "done", "hold")       # gateway reference phase, by code
PHASE_CODE = {name: i for i, name in enumerate(PHASES)}
ECU_MODES = {0: "OFF", 1: "MANUAL", 2: "AUTO", 3: "ESTOP"}    # ecu.mode value table (dbc/excavator.dbc)

_HEADER = struct.Struct("<4sBBHIIqQq")
HEADER_SIZE = _HEADER.size
MAGIC = b"EXHT"
assert HEADER_SIZE == 40


def valid_machine(name: str) -> str:
    """A machine name is one key-expression chunk: letters, digits, '-', '_', '.'."""
    if not name or any(c in name for c in "/*$?#@ ") or not name.isprintable():
        raise ValueError(f"machine name {name!r}: one word of letters, digits, '-', '_' or '.'")
    return name


def key(machine: str, node: str, leaf: str) -> str:
    return f"{ROOT}/{machine}/{node}/{leaf}"


def machine_prefix(machine: str) -> str:
    return f"{ROOT}/{machine}"


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str          # numpy dtype string, little-endian
    width: int          # 1 (scalar per tick) or 3 (boom, arm, bucket)
    unit: str
    doc: str

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize * self.width


@dataclass(frozen=True)
class Stream:
    id: int
    node: str
    leaf: str
    columns: tuple[Column, ...]
    doc: str
    rate: str = "1 kHz, batched every 10 ms"

    def key(self, machine: str) -> str:
        return key(machine, self.node, self.leaf)

    @property
    def row_size(self) -> int:
        return sum(c.itemsize for c in self.columns)

    def describe(self) -> dict:
        return {"stream": self.id, "key": f"{ROOT}/<machine>/{self.node}/{self.leaf}", "doc": self.doc,
                "rate": self.rate, "encoding": BATCH_ENCODING, "joint_order": list(JOINT_ORDER),
                "columns": [{"name": c.name, "dtype": c.dtype, "width": c.width, "unit": c.unit, "doc": c.doc}
                            for c in self.columns]}


def _c(name, dtype, width, unit, doc):
    return Column(name, dtype, width, unit, doc)


GATEWAY_JOINTS = Stream(1, "gateway", "joints", (
    _c("tick", "<i8", 1, "", "gateway tick index from 0, +1 every tick (skipped deadlines are not ticks)"),
    _c("t", "<f8", 1, "s", "the tick's time on the node's clock (simulated time in lockstep)"),
    _c("wake", "<f8", 1, "s", "monotonic clock when the tick began (real-time clock's wake-up where it has one)"),
    _c("compute", "<f8", 1, "s", "the tick's work: read + supervise + update + write + telemetry (NaN if not kept)"),
    _c("cycle_time", "<f8", 1, "s", "time since the dig cycle began (0 outside the cycle)"),
    _c("phase", "<u1", 1, "", "reference phase: 0 idle, 1 approach, 2 cycle, 3 done, 4 hold; "
                                "2 = the tick belongs to the dig cycle (what RMSE and MAXE are computed on)"),
    _c("drive", "<u1", 1, "", "1: the valves were driven (valve enable on), 0: neutral"),
    _c("fault", "<u1", 1, "", "latched supervisor fault code (gateway.fault value table), 0 none"),
    _c("ecu_mode", "<i1", 1, "", "ECU mode as the gateway last heard it (0 OFF 1 MANUAL 2 AUTO 3 ESTOP, -1 none)"),
    _c("cycle_seq", "<i2", 1, "", "the ECU cycle request the current/last cycle answers (-1 none)"),
    _c("overruns", "<u4", 1, "", "loop overruns so far (real time)"),
    _c("reference", "<f8", 3, "m", "reference cylinder position y_ref"),
    _c("reference_velocity", "<f8", 3, "m/s", "reference cylinder velocity (feeds the feedforward)"),
    _c("position", "<f8", 3, "m", "measured cylinder position y, as decoded from the bus and calibrated"),
    _c("error", "<f8", 3, "m", "tracking error e = y_ref - y, as the controller got it"),
    _c("error_rate", "<f4", 3, "m/s", "estimated e' (controller diagnostics; NaN when not driving)"),
    _c("error_accel", "<f4", 3, "m/s^2", "estimated e'' (controller diagnostics; NaN when not driving)"),
    _c("sliding", "<f4", 3, "law-specific", "sliding variable s (NaN when not driving or the law has none)"),
    _c("gain", "<f4", 3, "law-specific", "adaptive switching gain (NaN for fixed-gain laws, when not driving)"),
    _c("feedback", "<f4", 3, "1", "controller output u_fb, normalised valve command (NaN when not driving)"),
    _c("feedforward", "<f4", 3, "1", "shared velocity feedforward u_ff, normalised"),
    _c("command", "<f8", 3, "1", "valve command written to the bus (after the output stage; before the DBC's "
                                   "quantisation), +1 extends; 0 with drive = 0"),
), "per tick: what the gateway read, computed and wrote")

# a plant model that does not compute a field (an FMU that maps no such output: docs/fmu.md) gives NaN
_NOT_GIVEN = " (NaN, null in JSON: not given by the model)"

PLANT_STATE = Stream(2, "plant", "state", (
    _c("tick", "<i8", 1, "", "plant tick index from 0"),
    _c("t", "<f8", 1, "s", "the tick's time on the plant's clock; the state is the one at t, whose positions "
                           "the sensors sent at t"),
    _c("position", "<f8", 3, "m", "true cylinder position (before sensor quantisation)"),
    _c("velocity", "<f8", 3, "m/s", "true cylinder velocity" + _NOT_GIVEN),
    _c("joint_angle", "<f8", 3, "rad", "joint angles" + _NOT_GIVEN),
    _c("cap_pressure", "<f4", 3, "Pa", "cap-side chamber pressure" + _NOT_GIVEN),
    _c("rod_pressure", "<f4", 3, "Pa", "rod-side chamber pressure" + _NOT_GIVEN),
    _c("spool", "<f4", 3, "1", "actual spool position, normalised" + _NOT_GIVEN),
    _c("spool_command", "<f4", 3, "1", "spool command the valves apply over [t, t + T] (0 when a valve is neutral)"),
    _c("load", "<f4", 3, "N", "external load force, + opposes extension"),
    _c("supply_pressure", "<f4", 1, "Pa", "pump supply pressure" + _NOT_GIVEN),
    _c("pump_flow", "<f4", 1, "m^3/s", "flow drawn by the valves" + _NOT_GIVEN),
    _c("relief_flow", "<f4", 1, "m^3/s", "flow over the relief valve" + _NOT_GIVEN),
), "per tick: the plant's true state, as the plant knows it (for evaluation)")

STREAMS = {s.id: s for s in (GATEWAY_JOINTS, PLANT_STATE)}
STREAM_BY_LEAF = {(s.node, s.leaf): s for s in STREAMS.values()}


# ---------------------------------------------------------------------------- batch codec
@dataclass
class Batch:
    stream: Stream
    seq: int
    first_tick: int
    dropped: int
    epoch_ns: int
    columns: dict[str, np.ndarray]

    @property
    def n(self) -> int:
        return int(self.columns["tick"].shape[0])


def encode_batch(stream: Stream, seq: int, dropped: int, epoch_ns: int, columns: dict) -> bytes:
    """columns: name -> array (n,) or (n, 3), any numeric dtype (converted to the column's)."""
    n = int(np.shape(columns["tick"])[0])
    first = int(columns["tick"][0]) if n else -1
    parts = [_HEADER.pack(MAGIC, SCHEMA_VERSION, stream.id, HEADER_SIZE, seq & 0xFFFFFFFF, n, first,
                          int(dropped), int(epoch_ns))]
    for c in stream.columns:
        a = np.ascontiguousarray(columns[c.name], dtype=c.dtype)
        if a.size != n * c.width:
            raise ValueError(f"column {c.name}: {a.shape}, expected ({n}, {c.width})")
        parts.append(a.tobytes())
    return b"".join(parts)


def decode_header(payload: bytes) -> tuple:
    magic, version, stream_id, hsize, seq, n, first, dropped, epoch = _HEADER.unpack_from(payload, 0)
    if magic != MAGIC:
        raise ValueError("not an exhil telemetry batch (bad magic)")
    if version != SCHEMA_VERSION:
        raise ValueError(f"telemetry batch version {version}: this decoder reads version {SCHEMA_VERSION}")
    return stream_id, hsize, seq, n, first, dropped, epoch


def decode_batch(payload) -> Batch:
    """A batch payload (bytes, or a Zenoh ZBytes) -> Batch with numpy columns (n,) or (n, 3)."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        payload = payload.to_bytes()
    stream_id, hsize, seq, n, first, dropped, epoch = decode_header(payload)
    stream = STREAMS.get(stream_id)
    if stream is None:
        raise ValueError(f"unknown telemetry stream {stream_id}")
    expected = hsize + n * stream.row_size
    if len(payload) != expected:
        raise ValueError(f"batch of {len(payload)} bytes, expected {expected} for {n} rows of stream {stream_id}")
    off = hsize
    cols = {}
    for c in stream.columns:
        count = n * c.width
        a = np.frombuffer(payload, dtype=c.dtype, count=count, offset=off)
        off += count * np.dtype(c.dtype).itemsize
        cols[c.name] = a.reshape(n, c.width) if c.width > 1 else a
    return Batch(stream, seq, first, dropped, epoch, cols)


def batch_rows(batch: Batch) -> list[dict]:
    """Per-tick dicts of plain Python values (NaN -> None), e.g. for JSON."""
    names, values = [], []
    for c in batch.stream.columns:
        a = batch.columns[c.name]
        lst = a.tolist()
        if a.dtype.kind == "f" and np.isnan(a).any():
            if c.width > 1:
                lst = [[None if x != x else x for x in row] for row in lst]
            else:
                lst = [None if x != x else x for x in lst]
        names.append(c.name)
        values.append(lst)
    return [dict(zip(names, row)) for row in zip(*values)]


# ---------------------------------------------------------------------------- JSON samples
def _clean(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return _clean(o.item())
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    return o


def _default(o):
    if isinstance(o, (np.floating, np.integer, np.bool_, np.ndarray)):
        return o.tolist()
    return str(o)


def encode_json(obj) -> bytes:
    """Compact JSON; NaN and infinities become null (JSON has no NaN)."""
    text = json.dumps(obj, separators=(",", ":"), default=_default)
    if "NaN" in text or "Infinity" in text:
        text = json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False, default=_default)
    return text.encode()


def decode_json(payload):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        payload = payload.to_bytes()
    return json.loads(bytes(payload))


def describe() -> dict:
    """The whole schema, machine-readable (also what `exhil monitor --schema` prints)."""
    return {"version": SCHEMA_VERSION, "root": f"{ROOT}/<machine>", "batch_encoding": BATCH_ENCODING,
            "json_encoding": JSON_ENCODING, "phases": list(PHASES), "ecu_modes": ECU_MODES,
            "streams": [s.describe() for s in STREAMS.values()],
            "keys": {"<node>/alive": "liveliness token", "<node>/info": "queryable (JSON)",
                     "<node>/status": "JSON, 1 Hz + on change", "<node>/events": "JSON events",
                     "gateway/loop": "JSON, 10 Hz", "ecu/request": "queryable, operator requests (if enabled)"}}
