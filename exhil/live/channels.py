"""What a telemetry sample becomes on a Foxglove channel or in an MCAP file. `exhil record` (MCAP) and
`exhil foxglove` (live, over the Foxglove WebSocket protocol) both write what `Translator` gives them,
so the topics, the schemas and the messages are the same live and recorded, and one Foxglove layout
(docs/foxglove-layout.json) serves both.

Channels from the telemetry (the Zenoh keys, message encoding "json", a JSON Schema each):

    excavator/<m>/gateway/joints    one message per tick (the batch's rows), log time = the node's epoch + t
    excavator/<m>/plant/state       one message per tick
    excavator/<m>/gateway/loop      as published (10 Hz)
    excavator/<m>/<node>/status     as published (1 Hz and on change)
    excavator/<m>/<node>/events     as published
    excavator/<m>/<node>/info       the node's info reply, when its token appears
    excavator/<m>/<node>/alive      {"node", "alive"} when its liveliness token comes or goes

Channels derived here (the viewer's, not on Zenoh):

    excavator/<m>/view/scene        foxglove.SceneUpdate (protobuf): boom, arm, bucket, cylinders, the
                                    reference pose as a ghost (scene.py), 30 Hz of node time
    excavator/<m>/view/tf           foxglove.FrameTransforms (protobuf): world -> boom -> arm -> bucket
    excavator/<m>/view/log          foxglove.Log (protobuf): every event, faults as errors
    excavator/<m>/view/bus          JSON: frames/s the gateway read and wrote, and the bus load they make
                                    (worst-case bit stuffing), from the loop statistics

Floats are written in their shortest round-trip form (as Python's repr), which reads back to the same
float64: the joints' messages hold the gateway's numbers bit for bit (RMSE recomputed from them is the
run's).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import orjson

from exhil.telemetry import schema

SCENE_HZ = 30.0                 # scene and transforms, per second of node time (simulated time in lockstep)
FRAME_BITS = 135                # an 8-byte standard frame with worst-case stuffing, intermission included


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    message_encoding: str           # json | protobuf
    schema_name: str
    schema_encoding: str            # jsonschema | protobuf
    schema_data: bytes


def _num(nullable: bool = True) -> dict:
    return {"type": ["number", "null"]} if nullable else {"type": "number"}


def _int(nullable: bool = False) -> dict:
    return {"type": ["integer", "null"]} if nullable else {"type": "integer"}


_STR = {"type": "string"}
_STR_N = {"type": ["string", "null"]}
_BOOL = {"type": "boolean"}
_OBJ = {"type": "object"}
_PCT = {"type": "object", "properties": {"p50": _num(), "p99": _num(), "max": _num()}}
_COMMON = {"node": _STR, "machine": _STR, "epoch_ns": _int(True), "wall": _num()}


def json_schema_for_stream(stream: schema.Stream) -> dict:
    """The JSON Schema of one per-tick row of a stream (a message of gateway/joints or plant/state)."""
    props = {}
    for c in stream.columns:
        t = "integer" if c.dtype[1] in "iu" else "number"
        item = {"type": [t, "null"] if t == "number" else t}
        if c.width > 1:
            props[c.name] = {"type": "array", "items": item, "minItems": c.width, "maxItems": c.width,
                             "description": f"{c.doc} [{c.unit}] ({', '.join(schema.JOINT_ORDER)})"}
        else:
            props[c.name] = {**item, "description": f"{c.doc} [{c.unit}]" if c.unit else c.doc}
    return {"title": f"exhil.{stream.node}.{stream.leaf}.v{schema.SCHEMA_VERSION}", "type": "object",
            "properties": props, "required": [c.name for c in stream.columns]}


def _status_schema(node: str) -> dict:
    props = dict(_COMMON, schema=_int(), t=_num(), telemetry=_OBJ)
    if node == "gateway":
        props.update(state=_STR, phase=_STR, ecu_mode={"type": ["string", "integer", "null"]}, ecu_enable=_BOOL,
                     tick=_int(), overruns=_int(),
                     fault={"type": "object", "properties": {"code": _int(), "name": _STR, "joint": _int(),
                                                             "reason": _STR}},
                     cycle={"type": "object", "properties": {"seq": _int(True), "start": _num(),
                                                             "done": _BOOL, "aborted": {}}})
        required = ["node", "state", "phase", "fault"]
    elif node == "plant":
        props.update(ticks=_int(), valves={"type": "array", "items": _STR}, cycle_offset=_num(),
                     frames_out=_int(), send_errors=_int())
        required = ["node", "ticks"]
    else:
        props.update(mode=_STR, enable=_BOOL, estop=_BOOL, gateway_alive=_BOOL, reset_seq=_int(),
                     cycle_seq=_int(), ticks=_int(), commands=_BOOL, requests=_OBJ)
        required = ["node", "mode", "enable", "estop"]
    return {"title": f"exhil.{node}.status.v{schema.SCHEMA_VERSION}", "type": "object", "properties": props,
            "required": required}


LOOP_SCHEMA = {
    "title": f"exhil.gateway.loop.v{schema.SCHEMA_VERSION}", "type": "object",
    "properties": dict(_COMMON, clock=_STR_N, period_s=_num(), ticks=_int(), t=_num(), window_ticks=_int(),
                       compute_us=_PCT, jitter_us=_PCT, overruns=_int(), frames_in=_int(), frames_out=_int(),
                       send_errors=_int(), neutral_ticks=_int(), telemetry=_OBJ),
    "required": ["node", "ticks", "compute_us", "overruns", "frames_in", "frames_out"]}

EVENTS_SCHEMA = {
    "title": f"exhil.events.v{schema.SCHEMA_VERSION}", "type": "object",
    "properties": dict(_COMMON, seq=_int(), kind=_STR, t=_num(), text=_STR, reason=_STR, phase=_STR,
                       **{"from": {}, "to": {}}),
    "required": ["node", "seq", "kind"]}

INFO_SCHEMA = {
    "title": f"exhil.info.v{schema.SCHEMA_VERSION}", "type": "object",
    "properties": {"schema": _int(), "node": _STR, "machine": _STR, "host": _STR, "pid": _int(), "run": _OBJ,
                   "config": _OBJ, "status": _OBJ, "keys": _OBJ, "streams": {"type": "array"}},
    "required": ["schema", "node"]}

ALIVE_SCHEMA = {"title": f"exhil.alive.v{schema.SCHEMA_VERSION}", "type": "object",
                "properties": {"node": _STR, "alive": _BOOL}, "required": ["node", "alive"]}

BUS_SCHEMA = {
    "title": f"exhil.view.bus.v{schema.SCHEMA_VERSION}", "type": "object",
    "properties": {"t": _num(False), "frames_in_per_s": _num(False), "frames_out_per_s": _num(False),
                   "load_pct": {"type": "number", "description": "the gateway's frames in and out at "
                                f"{FRAME_BITS} bits each (8 data bytes, worst-case stuffing) over the bitrate"},
                   "bitrate": _int()},
    "required": ["t", "frames_in_per_s", "frames_out_per_s", "load_pct"]}

GENERIC_SCHEMA = {"type": "object", "title": f"exhil.json.v{schema.SCHEMA_VERSION}"}


def _json_spec(topic: str, body: dict) -> ChannelSpec:
    return ChannelSpec(topic, "json", body["title"], "jsonschema", json.dumps(body).encode())


def telemetry_spec(machine: str, node: str, leaf: str) -> ChannelSpec:
    """The channel of a telemetry key excavator/<machine>/<node>/<leaf>."""
    topic = schema.key(machine, node, leaf)
    stream = schema.STREAM_BY_LEAF.get((node, leaf))
    if stream is not None:
        return _json_spec(topic, json_schema_for_stream(stream))
    body = {"status": _status_schema(node) if node in schema.NODES else None, "loop": LOOP_SCHEMA,
            "events": EVENTS_SCHEMA, "info": INFO_SCHEMA, "alive": ALIVE_SCHEMA}.get(leaf) or GENERIC_SCHEMA
    return _json_spec(topic, body)


def _protobuf_spec(topic: str, message_cls) -> ChannelSpec:
    s = message_cls.get_schema()
    return ChannelSpec(topic, "protobuf", s.name, s.encoding, bytes(s.data))


def view_topic(machine: str, leaf: str) -> str:
    return f"{schema.machine_prefix(machine)}/view/{leaf}"


def known_specs(machine: str) -> list[ChannelSpec]:
    """Every channel a run of `machine` fills: what a viewer advertises before the first sample."""
    from foxglove.messages import FrameTransforms, Log, SceneUpdate
    out = [telemetry_spec(machine, s.node, s.leaf) for s in schema.STREAMS.values()]
    out.append(telemetry_spec(machine, "gateway", "loop"))
    for node in schema.NODES:
        for leaf in ("status", "events", "info", "alive"):
            out.append(telemetry_spec(machine, node, leaf))
    out += [_protobuf_spec(view_topic(machine, "scene"), SceneUpdate),
            _protobuf_spec(view_topic(machine, "tf"), FrameTransforms),
            _protobuf_spec(view_topic(machine, "log"), Log),
            _json_spec(view_topic(machine, "bus"), BUS_SCHEMA)]
    return out


def _dumps(obj) -> bytes:
    """Compact JSON; floats in their shortest round-trip form (orjson: the float64 reads back bit for bit,
    as with Python's repr, 10x faster than json.dumps, which was most of a viewer's CPU); NaN as null."""
    try:
        return orjson.dumps(obj)
    except TypeError:                       # a value orjson does not take (an int beyond 64 bits, ...)
        return json.dumps(obj, separators=(",", ":"), default=str).encode()


class Translator:
    """Telemetry messages (exhil.telemetry.client.Message) -> (ChannelSpec, log time ns, bytes).

    One per viewer or recording: it keeps what the derived channels need (the last rows, the scene's
    next frame time, the loop's last counters)."""

    def __init__(self, machine: str, *, scene: bool = True, scene_hz: float = SCENE_HZ, bitrate: int = 1_000_000):
        self.machine = machine
        self._specs: dict[tuple[str, str], ChannelSpec] = {}
        self._scene = None
        self._scene_enabled = scene
        self._scene_period = 1.0 / scene_hz
        self._next_scene_t: float | None = None
        self._reference = None                  # the gateway's last reference row (the ghost)
        self._bitrate = bitrate
        self._last_loop = None
        self._views: dict[str, ChannelSpec] = {}
        if scene:
            # now, before any subscription: building the linkage loads numba (a second with the GIL held,
            # in which a subscriber's Zenoh callbacks could not run and its link would drop samples)
            self.set_machine_geometry(None)

    def spec(self, node: str, leaf: str) -> ChannelSpec:
        s = self._specs.get((node, leaf))
        if s is None:
            s = self._specs[(node, leaf)] = telemetry_spec(self.machine, node, leaf)
        return s

    def view(self, leaf: str) -> ChannelSpec:
        s = self._views.get(leaf)
        if s is None:
            s = self._views[leaf] = next(x for x in known_specs(self.machine) if x.topic == view_topic(self.machine, leaf))
        return s

    def set_machine_geometry(self, machine_name: str | None) -> None:
        """The linkage the scene draws (default: the profile's machine, else the bench's)."""
        from exhil.live.scene import Scene
        if self._scene is not None and machine_name == self._scene_machine:
            return
        try:
            self._scene = Scene.for_machine(machine_name, self.machine)
            self._scene_machine = machine_name
        except Exception:  # noqa: BLE001 - a machine this host does not have: keep the one drawn
            if self._scene is None:
                self._scene = Scene.for_machine(None, self.machine)
                self._scene_machine = None

    _scene_machine: str | None = None

    def translate(self, m) -> list[tuple[ChannelSpec, int, bytes]]:
        out = []
        if m.kind == "batch":
            b = m.data
            spec = self.spec(m.node, m.leaf)
            epoch = b.epoch_ns
            ts = b.columns["t"].tolist()
            for row, t in zip(schema.batch_rows(b), ts):
                out.append((spec, epoch + round(t * 1e9), _dumps(row)))
            if m.node == "gateway" and b.n:
                self._reference = b.columns["reference"][-1]
            elif m.node == "plant" and b.n and self._scene_enabled:
                out += self._scene_frames(b, epoch)
        elif m.kind == "json":
            d = m.data
            t, epoch = d.get("t"), d.get("epoch_ns")
            log_ns = epoch + round(t * 1e9) if isinstance(t, (int, float)) and isinstance(epoch, int) else m.recv_ns
            out.append((self.spec(m.node, m.leaf), log_ns, _dumps(d)))
            if m.leaf == "events":
                out.append(self._log(d, log_ns))
            elif m.leaf == "loop":
                bus = self._bus(d, log_ns)
                if bus is not None:
                    out.append(bus)
        elif m.kind in ("alive", "gone"):
            out.append((self.spec(m.node, "alive"), m.recv_ns, _dumps({"node": m.node, "alive": m.kind == "alive"})))
        return out

    def info(self, node: str, info: dict, log_ns: int) -> tuple[ChannelSpec, int, bytes]:
        return self.spec(node, "info"), log_ns, _dumps(info)

    # ---------------------------------------------------------------- derived channels
    def _scene_frames(self, b, epoch: int) -> list:
        if self._scene is None:
            self.set_machine_geometry(None)
        ts = b.columns["t"]
        angles = b.columns["joint_angle"]
        out = []
        for k in range(b.n):
            t = float(ts[k])
            if self._next_scene_t is not None and t < self._next_scene_t:
                continue
            if self._next_scene_t is None or t - self._next_scene_t > 1.0:
                self._next_scene_t = t                       # first frame, or after a gap: start again here
            self._next_scene_t += self._scene_period
            log_ns = epoch + round(t * 1e9)
            tf, scene = self._scene.frame(angles[k], self._reference, log_ns)
            out.append((self.view("tf"), log_ns, tf.encode()))
            out.append((self.view("scene"), log_ns, scene.encode()))
        return out

    def _log(self, e: dict, log_ns: int):
        from foxglove.messages import Log, LogLevel, Timestamp
        kind = e.get("kind", "?")
        level = LogLevel.Info
        if kind == "fault":
            level = LogLevel.Error
        elif kind in ("cycle_aborted",) or (kind == "mode" and e.get("to") == "ESTOP"):
            level = LogLevel.Warning
        skip = {"seq", "node", "machine", "kind", "t", "epoch_ns", "wall", "telemetry", "loop", "faults", "info"}
        detail = {k: v for k, v in e.items() if k not in skip}
        text = e.get("text") or (f"{kind}: {detail.get('reason')}" if detail.get("reason") else
                                 f"{kind} {json.dumps(detail, separators=(',', ':'))}" if detail else kind)
        msg = Log(timestamp=Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000), level=level,
                  message=text, name=str(e.get("node", "?")), file="", line=0)
        return self.view("log"), log_ns, msg.encode()

    def _bus(self, d: dict, log_ns: int):
        t, fin, fout = d.get("t"), d.get("frames_in"), d.get("frames_out")
        if not isinstance(t, (int, float)) or not isinstance(fin, int) or not isinstance(fout, int):
            return None
        last, self._last_loop = self._last_loop, (t, fin, fout)
        if last is None or t <= last[0] or fin < last[1] or fout < last[2]:
            return None                                     # the first, or a new run of the gateway
        dt = t - last[0]
        rin, rout = (fin - last[1]) / dt, (fout - last[2]) / dt
        body = {"t": t, "frames_in_per_s": rin, "frames_out_per_s": rout,
                "load_pct": 100.0 * (rin + rout) * FRAME_BITS / self._bitrate, "bitrate": self._bitrate}
        return self.view("bus"), log_ns, _dumps(body)
