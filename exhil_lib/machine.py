"""The machine description: one TOML file read by the plant and by the gateway.

`load_machine()` returns a `Machine`: plain dataclasses for people, plus `linkage_geometry`, a flat
NamedTuple of floats that the compiled kinematics and plant code take as an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from exhil_lib.errors import BadValue
from exhil_lib.layers import read_layers
from exhil_lib.resources import find_resource

JOINTS = ("boom", "arm", "bucket")


class LinkageGeometry(NamedTuple):
    """Pin layout and link lengths, as numba-friendly floats (see machines/*.toml for frames)."""

    foot_x: float
    foot_z: float
    boom_length: float
    arm_length: float
    bucket_length: float
    # boom cylinder: base pin in the base frame relative to the boom foot; rod pin in the boom frame
    boom_base_x: float
    boom_base_z: float
    boom_rod_x: float
    boom_rod_z: float
    # arm cylinder: base pin in the boom frame; rod pin in the arm frame
    arm_base_x: float
    arm_base_z: float
    arm_rod_x: float
    arm_rod_z: float
    # bucket cylinder and four-bar: base pin, rocker pivot in the arm frame; link pin in bucket frame
    bucket_base_x: float
    bucket_base_z: float
    rocker_x: float
    rocker_z: float
    rocker_length: float
    link_length: float
    link_pin_x: float
    link_pin_z: float
    # retracted pin-to-pin lengths and strokes
    boom_retracted: float
    arm_retracted: float
    bucket_retracted: float
    boom_stroke: float
    arm_stroke: float
    bucket_stroke: float


@dataclass(frozen=True)
class Link:
    length: float
    mass: float
    com: tuple[float, float]
    inertia: float


@dataclass(frozen=True)
class Cylinder:
    name: str
    bore: float
    rod: float
    stroke: float
    retracted_length: float
    dead_volume_cap: float
    dead_volume_rod: float
    coulomb_friction: float
    static_friction: float
    stribeck_velocity: float
    viscous_friction: float
    internal_leakage: float
    external_leakage: float
    # velocity scale of the tanh that smooths the friction sign (plant model), m/s
    friction_smoothing_velocity: float = 1.0e-3
    # this cylinder's valve: flow gain relative to the nominal [valves] one (a valve's tolerance; the
    # gateway's feedforward only knows the nominal), -
    valve_flow_scale: float = 1.0
    # non-idealities (docs/plant.md, "Non-idealities"); each is off at its default
    hose_length: float = 0.0             # m of hose from the valve to each port (0: no hose modelled)
    hose_inner_diameter: float = 0.0127  # m (1/2" SAE 100R2AT)
    bristle_stiffness: float = 0.0       # N/m, LuGre sigma0 (0: the smooth Stribeck law, no true stiction)
    bristle_damping: float = 0.0         # N s/m, LuGre sigma1

    @property
    def cap_area(self) -> float:
        return math.pi * self.bore**2 / 4.0

    @property
    def rod_area(self) -> float:
        return math.pi * (self.bore**2 - self.rod**2) / 4.0


@dataclass(frozen=True)
class Valves:
    rated_flow: float
    rated_pressure_drop: float
    natural_frequency: float
    damping_ratio: float
    dead_zone: float
    laminar_pressure: float
    # null leakage of the centred valve: P->T flow with ports A and B blocked, at this P->T drop
    null_leakage_flow: float = 5.0e-7
    null_leakage_pressure_drop: float = 1.0e7
    # non-idealities of a mobile proportional valve (docs/plant.md); each is off at its default
    overlap: float = 0.0                 # spool overlap: no metering opening for |spool| below it, - of travel
    flow_curve: tuple = ()               # ((opening, flow fraction), ...) beyond the overlap; () = linear
    hysteresis: float = 0.0              # full width of the play band between current and spool, - of travel
    delay: float = 0.0                   # s from the command frame to the valve driver's output (PWM update)
    current_time_constant: float = 0.0   # s, first-order lag of the solenoid current loop
    compensator_pressure: float = 0.0    # Pa held across the meter-in edge by a pressure compensator (0: none)
    load_check: bool = False             # load-drop check valve in each section's P channel
    load_check_cracking_pressure: float = 5.0e4     # Pa
    port_relief_pressure: float = 0.0    # Pa, cracking pressure of the port (shock) reliefs (0: none)
    port_relief_override: float = 1.0e6  # Pa of rise above cracking for port_relief_rated_flow
    port_relief_rated_flow: float = 5.0e-4          # m^3/s
    anti_cavitation: bool = False        # make-up check from tank into each port
    anti_cavitation_cracking_pressure: float = 3.0e4  # Pa below tank pressure
    anti_cavitation_rated_flow: float = 5.0e-4      # m^3/s at 5 bar beyond cracking

    @property
    def flow_coefficient(self) -> float:
        """Kv in Q = Kv * spool * sqrt(dp), per metering edge, m^3/(s sqrt(Pa))."""
        return self.rated_flow / math.sqrt(self.rated_pressure_drop)


@dataclass(frozen=True)
class Supply:
    pump_displacement: float
    pump_speed: float
    relief_pressure: float
    relief_override: float
    tank_pressure: float
    volume: float
    # pump efficiencies at relief_pressure and the reference oil temperature (1: ideal)
    volumetric_efficiency: float = 1.0
    mechanical_efficiency: float = 1.0   # used by the engine model (the torque the pump takes)

    @property
    def pump_flow(self) -> float:
        return self.pump_displacement * self.pump_speed / 60.0


@dataclass(frozen=True)
class Engine:
    """A diesel engine with a droop (proportional) governor driving the pump. Off while rated_torque
    is 0: the pump then turns at [supply] pump_speed whatever its load."""

    high_idle_speed: float = 0.0         # rpm, governed speed at no load
    rated_speed: float = 0.0             # rpm, governed speed at rated torque (droop = high idle / rated - 1)
    rated_torque: float = 0.0            # N m
    max_torque: float = 0.0              # N m, full-load torque (the governor cannot give more)
    inertia: float = 0.5                 # kg m^2 of engine, flywheel and pump
    torque_time_constant: float = 0.05   # s, fuel system and combustion lag of the governor's torque
    pump_ratio: float = 1.0              # pump speed / engine speed
    auxiliary_torque: float = 0.0        # N m taken by fan, alternator, pilot pump

    @property
    def enabled(self) -> bool:
        return self.rated_torque > 0.0


@dataclass(frozen=True)
class Fluid:
    """Oil temperature: the machine file's bulk modulus, leakages, friction and lines hold at
    reference_temperature; at `temperature` they are scaled (docs/plant.md). None: no scaling."""

    temperature: float | None = None     # degC of the run
    reference_temperature: float = 40.0  # degC
    viscosity_40: float = 46.0           # mm^2/s (cSt) at 40 degC (ISO VG 46)
    viscosity_100: float = 6.8           # mm^2/s at 100 degC
    bulk_modulus_temperature_coefficient: float = 0.005   # 1/K: beta(T) = beta_ref exp(-c (T - T_ref))
    friction_viscosity_exponent: float = 0.5   # viscous seal friction ~ viscosity^this


@dataclass(frozen=True)
class Lines:
    hose_wall_bulk_modulus: float = 5.0e8   # Pa: the hose's volumetric compliance as a modulus


@dataclass(frozen=True)
class Payload:
    mass: float = 0.0                    # kg carried in the bucket throughout
    com: tuple = (0.30, 0.10)            # its centre of mass in the bucket frame, m


@dataclass(frozen=True)
class Soil:
    """Digging resistance at the bucket tip (Zelenin's empirical formula) and the soil it fills the
    bucket with. Off while blow_count is 0."""

    blow_count: float = 0.0              # C: blows of the DorNII impact penetrometer (soil strength)
    surface_height: float = -1.2         # m, the soil surface (z, base frame, ground = 0)
    bucket_width: float = 0.45           # m
    cutting_angle: float = 45.0          # deg
    tooth_factor: float = 1.0            # z in Zelenin's formula
    normal_ratio: float = 0.3            # normal over tangential force
    smoothing_velocity: float = 0.01     # m/s over which the resistance builds up from rest
    density: float = 1600.0              # kg/m^3 of the loose soil in the bucket
    capacity: float = 0.08               # m^3 the bucket holds (heaped)
    dump_angle: float = -60.0            # deg: the bucket line's absolute angle above which soil falls out
    dump_time_constant: float = 0.5      # s

    @property
    def enabled(self) -> bool:
        return self.blow_count > 0.0


@dataclass(frozen=True)
class Sensors:
    """The position sensors and their frames (plant_server/sensor_model.py). Every field off by
    default: then each sensor reports the true position at the gateway's tick, in time."""

    noise_rms: float = 0.0               # m, white, at the sensor's sampling
    seed: int = 0
    bandwidth: float = 0.0               # Hz, -3 dB of the signal conditioner's first-order low-pass (0: none)
    clock_drift: tuple = (0.0, 0.0, 0.0)  # ppm of each sensor's own sampling clock against the gateway's
    phase: tuple = (0.0, 0.0, 0.0)       # each sensor samples this fraction of a period before a tick (at t=0)
    latency: float = 0.0                 # s from sampling to the frame's arrival (conversion + frame time)
    latency_jitter: float = 0.0          # s, uniform extra latency per frame (arbitration behind other frames)
    frame_loss: float = 0.0              # probability that a frame never arrives

    @property
    def ideal(self) -> bool:
        return (self.bandwidth == 0.0 and self.latency == 0.0 and self.latency_jitter == 0.0
                and self.frame_loss == 0.0 and not any(self.clock_drift) and not any(self.phase))


@dataclass(frozen=True)
class Integration:
    """How the plant model integrates one control period (docs/plant.md, "Integration"): substeps of
    at most max_substep seconds, by the scheme named (plant_server.hydraulics.SCHEMES)."""

    max_substep: float = 50e-6           # s: 20 substeps per 1 ms period
    scheme: str = "euler"                # "euler" (linearly implicit Euler), "trapezoidal"


@dataclass(frozen=True)
class Machine:
    name: str
    links: dict[str, Link]
    cylinders: dict[str, Cylinder]
    valves: Valves
    supply: Supply
    density: float
    bulk_modulus: float
    gravity: float
    end_stop_stiffness: float
    end_stop_damping: float
    linkage_geometry: LinkageGeometry
    source: str
    # pressure floor of the plant model (cavitation, no vapour volume tracked), Pa
    cavitation_pressure: float = 1.0e4
    # non-idealities (docs/plant.md); each section off by default
    engine: Engine = Engine()
    fluid: Fluid = Fluid()
    lines: Lines = Lines()
    payload: Payload = Payload()
    soil: Soil = Soil()
    sensors: Sensors = Sensors()
    integration: Integration = Integration()

    def cylinder(self, joint: str) -> Cylinder:
        return self.cylinders[joint]

    @property
    def strokes(self) -> tuple[float, float, float]:
        return tuple(self.cylinders[j].stroke for j in JOINTS)  # type: ignore[return-value]


_CACHE: dict[Path, Machine] = {}

# dotted paths that name a TOML table key which Machine keeps flat
_FLAT = {"fluid.density": "density", "fluid.bulk_modulus": "bulk_modulus",
         "fluid.cavitation_pressure": "cavitation_pressure", "environment.gravity": "gravity",
         "end_stops.stiffness": "end_stop_stiffness", "end_stops.damping": "end_stop_damping"}
# scenario keys from before dotted paths (scenarios/s3.toml), kept
_LEGACY = {"sensor_noise": "sensors.noise_rms", "noise_seed": "sensors.seed"}
# scenario [plant] keys that are not machine parameters
_NOT_MACHINE = {"valve_flow_scale", "machine"}


def flatten_overrides(overrides: dict | None, prefix: str = "") -> dict[str, object]:
    """Nested tables ({"valves": {"overlap": 0.1}}) and dotted keys ({"valves.overlap": 0.1}) alike
    as {dotted path: value}; arrays and scalars are values."""
    out: dict[str, object] = {}
    for key, value in (overrides or {}).items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten_overrides(value, path + "."))
        else:
            out[path] = value
    return out


def _coerce(current, value, path: str):
    """value as the type of the field it replaces (TOML gives ints for floats, lists for tuples)."""
    try:
        if isinstance(current, (bool, str)):
            if type(value) is not type(current):
                raise TypeError
            return value
        if isinstance(current, int) and not isinstance(current, bool):
            if isinstance(value, bool) or float(value) != int(value):
                raise TypeError
            return int(value)
        if isinstance(current, tuple):
            return tuple(tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else float(v) for v in value)
        return float(value)
    except (TypeError, ValueError):
        raise BadValue(f"machine parameter {path}: {value!r} is not a {type(current).__name__}") from None


def _replace_path(obj, parts: list[str], value, path: str):
    import dataclasses
    head, rest = parts[0], parts[1:]
    if isinstance(obj, dict):
        if head not in obj:
            raise BadValue(f"machine parameter {path}: no {head!r} (one of {', '.join(obj)})")
        if not rest:
            raise BadValue(f"machine parameter {path}: {head!r} is a table, name one of its fields")
        new = dict(obj)
        new[head] = _replace_path(obj[head], rest, value, path)
        return new
    fields = {f.name for f in dataclasses.fields(obj)}
    if head not in fields:
        raise BadValue(f"machine parameter {path}: no {head!r} here (one of {', '.join(sorted(fields))})")
    current = getattr(obj, head)
    if rest:
        return dataclasses.replace(obj, **{head: _replace_path(current, rest, value, path)})
    if dataclasses.is_dataclass(current) or isinstance(current, dict):
        raise BadValue(f"machine parameter {path}: {head!r} is a table, name one of its fields")
    if current is None:                       # an optional number (fluid.temperature)
        new_value = float(value)
    else:
        new_value = _coerce(current, value, path)
    return dataclasses.replace(obj, **{head: new_value})


def _is_geometry(parts: list[str]) -> bool:
    """Fields the linkage geometry is built from at parse time: an override would not reach it."""
    return ((parts[0] == "cylinders" and len(parts) == 3 and parts[2] in ("stroke", "retracted_length"))
            or (parts[0] == "links" and len(parts) == 3 and parts[2] == "length"))


def set_parameter(machine: Machine, path: str, value) -> Machine:
    """The machine with one parameter changed, by its dotted path as in the machine file:
    valves.overlap, cylinders.boom.internal_leakage, fluid.temperature, sensors.noise_rms, boom.mass."""
    path = _LEGACY.get(path, path)
    if path in _FLAT:
        path = _FLAT[path]
    parts = path.split(".")
    if parts[0] in JOINTS:                    # [boom] mass = ... in the file: the link
        parts = ["links"] + parts
    if _is_geometry(parts):
        raise BadValue(f"machine parameter {path}: part of the linkage geometry, change it in a machine file "
                       f"(extends = ...), not by an override")
    return _replace_path(machine, parts, value, path)


def parameter_paths(machine: Machine) -> dict[str, object]:
    """Every parameter a campaign or a scenario can set, {dotted path: current value}, in the
    machine file's terms (cylinders.arm.internal_leakage, valves.overlap, fluid.bulk_modulus, ...)."""
    import dataclasses
    out: dict[str, object] = {}
    flat_to_path = {v: k for k, v in _FLAT.items()}

    def walk(obj, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if f.name in ("name", "source", "linkage_geometry", "com") and prefix == "links.":
                continue
            path = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(value):
                walk(value, path + ".")
            elif isinstance(value, dict):
                for k, v in value.items():
                    walk(v, f"{path}.{k}.")
            elif not _is_geometry(path.split(".")):
                out[flat_to_path.get(path, path)] = value

    walk(machine, "")
    for k in ("name", "source", "linkage_geometry"):
        out.pop(k, None)
    for j in JOINTS:
        out.pop(f"cylinders.{j}.name", None)
        for f in ("length", "mass", "com", "inertia"):
            if f"links.{j}.{f}" in out:
                out[f"{j}.{f}"] = out.pop(f"links.{j}.{f}")
    return out


def with_plant_overrides(machine: Machine, overrides: dict | None) -> Machine:
    """The machine as a scenario's [plant] table changes it, for the plant only (the gateway keeps the
    nominal description).

    Any machine parameter by its dotted path (nested tables or dotted keys), e.g.
    valves.overlap = 0.12, cylinders.arm.coulomb_friction = 400, fluid.temperature = -10,
    sensors.frame_loss = 1e-4; valve_flow_scale = {boom = 0.92, ...} (each cylinder's valve gain).
    The same paths under a `machine` sub-table ([plant.machine] valves.dead_zone = 0.06, what a
    campaign's machine.<path> parameters set: exhil/campaign/spec.py) are applied last, over the rest."""
    if not overrides:
        return machine
    for j, scale in (overrides.get("valve_flow_scale") or {}).items():
        machine = set_parameter(machine, f"cylinders.{j}.valve_flow_scale", scale)
    for path, value in flatten_overrides({k: v for k, v in overrides.items() if k not in _NOT_MACHINE}).items():
        machine = set_parameter(machine, path, value)
    for path, value in flatten_overrides(overrides.get("machine")).items():
        machine = set_parameter(machine, path, value)
    return machine


def _machine_file(name_or_path) -> Path:
    return find_resource("machine", name_or_path, "exhil_lib.machines",
                         aliases=lambda name: [name.replace("-", "_")]).resolve()


def _read_layers(path: Path) -> dict:
    """A machine file; with `extends = "other"` a layer over that machine (exhil_lib/layers.py). (Not
    `base`, as scenarios say: [base] is the machine's base frame.)"""
    return read_layers(path, "machine", "extends", _machine_file)


def load_machine(name_or_path: str | Path | None = None) -> Machine:
    path = _machine_file(name_or_path or "mini_excavator")
    if path not in _CACHE:
        try:
            _CACHE[path] = _parse(_read_layers(path), str(path))
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            if isinstance(exc, BadValue):
                raise
            what = f"no {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc)
            raise BadValue(f"machine file {path.name}: not a usable machine description: {what}") from None
    return _CACHE[path]


def _table(cls, d: dict | None, where: str):
    import dataclasses
    fields = {f.name: f for f in dataclasses.fields(cls)}
    default = cls() if all(f.default is not dataclasses.MISSING for f in fields.values()) else None
    kwargs = {}
    for k, v in (d or {}).items():
        if k not in fields:
            raise BadValue(f"machine file [{where}]: unknown key {k!r} (one of {', '.join(fields)})")
        current = getattr(default, k) if default is not None else 0.0
        kwargs[k] = _coerce(current, v, f"{where}.{k}") if current is not None else float(v)
    return cls(**kwargs)


def _parse(d: dict, source: str) -> Machine:
    links = {j: Link(float(d[j]["length"]), float(d[j]["mass"]), tuple(map(float, d[j]["com"])),
                     float(d[j]["inertia"])) for j in JOINTS}
    cylinders = {j: Cylinder(name=j, **{k: float(v) for k, v in d["cylinders"][j].items()})
                 for j in JOINTS}
    boom, arm, bucket = d["boom"], d["arm"], d["bucket"]
    geo = LinkageGeometry(
        foot_x=float(d["base"]["boom_foot_x"]), foot_z=float(d["base"]["boom_foot_z"]),
        boom_length=links["boom"].length, arm_length=links["arm"].length,
        bucket_length=links["bucket"].length,
        boom_base_x=boom["cylinder_base"][0], boom_base_z=boom["cylinder_base"][1],
        boom_rod_x=boom["cylinder_rod"][0], boom_rod_z=boom["cylinder_rod"][1],
        arm_base_x=arm["cylinder_base"][0], arm_base_z=arm["cylinder_base"][1],
        arm_rod_x=arm["cylinder_rod"][0], arm_rod_z=arm["cylinder_rod"][1],
        bucket_base_x=bucket["cylinder_base"][0], bucket_base_z=bucket["cylinder_base"][1],
        rocker_x=bucket["rocker_pivot"][0], rocker_z=bucket["rocker_pivot"][1],
        rocker_length=float(bucket["rocker_length"]), link_length=float(bucket["link_length"]),
        link_pin_x=bucket["link_pin"][0], link_pin_z=bucket["link_pin"][1],
        boom_retracted=cylinders["boom"].retracted_length,
        arm_retracted=cylinders["arm"].retracted_length,
        bucket_retracted=cylinders["bucket"].retracted_length,
        boom_stroke=cylinders["boom"].stroke, arm_stroke=cylinders["arm"].stroke,
        bucket_stroke=cylinders["bucket"].stroke,
    )
    geo = LinkageGeometry(*(float(v) for v in geo))
    fluid = d["fluid"]
    flat_fluid = ("density", "bulk_modulus", "cavitation_pressure")
    return Machine(
        name=d.get("name", "machine"), links=links, cylinders=cylinders,
        valves=_valves(d["valves"]),
        supply=Supply(**{k: float(v) for k, v in d["supply"].items()}),
        density=float(fluid["density"]), bulk_modulus=float(fluid["bulk_modulus"]),
        gravity=float(d["environment"]["gravity"]),
        end_stop_stiffness=float(d["end_stops"]["stiffness"]),
        end_stop_damping=float(d["end_stops"]["damping"]),
        linkage_geometry=geo, source=source,
        cavitation_pressure=float(fluid.get("cavitation_pressure", 1.0e4)),
        engine=_table(Engine, d.get("engine"), "engine"),
        fluid=_table(Fluid, {k: v for k, v in fluid.items() if k not in flat_fluid}, "fluid"),
        lines=_table(Lines, d.get("lines"), "lines"),
        payload=_table(Payload, d.get("payload"), "payload"),
        soil=_table(Soil, d.get("soil"), "soil"),
        sensors=_table(Sensors, d.get("sensors"), "sensors"),
        integration=_table(Integration, d.get("integration"), "integration"),
    )


def _valves(d: dict) -> Valves:
    import dataclasses
    fields = {f.name: f for f in dataclasses.fields(Valves)}
    kwargs = {}
    for k, v in d.items():
        if k not in fields:
            raise BadValue(f"machine file [valves]: unknown key {k!r} (one of {', '.join(fields)})")
        default = fields[k].default
        kwargs[k] = float(v) if default is dataclasses.MISSING else _coerce(default, v, f"valves.{k}")
    return Valves(**kwargs)
