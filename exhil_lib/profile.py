"""Hardware profiles: which bus, which DBC, which signal carries each role, calibration, valve stage.

A profile is a TOML file in profiles/ (chosen by name) or anywhere (chosen by path). See
profiles/bench.toml for the fields.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from exhil_lib.machine import JOINTS
from exhil_lib.errors import BadValue, NotFound
from exhil_lib.layers import read_layers
from exhil_lib.plant_spec import FmuPlantSpec, parse_plant, resolve_fmu_path
from exhil_lib.resources import data_dir, find_resource


@dataclass(frozen=True)
class BusSpec:
    interface: str = "virtual"
    channel: str = "exhil"
    bitrate: int = 1_000_000
    fd: bool = False
    options: dict = field(default_factory=dict)   # extra keyword arguments for can.Bus

    @classmethod
    def parse(cls, text: str, base: "BusSpec | None" = None) -> "BusSpec":
        """'INTERFACE:CHANNEL' (e.g. socketcan:vcan0, virtual:bench, udp_multicast:239.74.163.2)."""
        base = base or cls()
        if ":" in text:
            interface, channel = text.split(":", 1)
        else:
            interface, channel = text, base.channel
        import can
        if interface not in can.VALID_INTERFACES:
            raise BadValue(f"bus {text!r}: python-can has no interface {interface!r} (INTERFACE:CHANNEL, e.g. "
                           f"virtual:bench, udp_multicast:239.74.163.2, socketcan:vcan0; known interfaces: "
                           f"{', '.join(sorted(can.VALID_INTERFACES))})")
        options = dict(base.options) if interface == base.interface else {}
        if interface == "udp_multicast":
            if channel in ("", "default"):
                channel = "239.74.163.2"
            if channel.count(":") == 1 and "." in channel:       # IPv4 GROUP:PORT
                channel, port = channel.split(":")
                options["port"] = int(port)
        return dataclasses.replace(base, interface=interface, channel=channel, options=options)

    def __str__(self) -> str:
        port = self.options.get("port") if self.interface == "udp_multicast" else None
        return f"{self.interface}:{self.channel}" + (f":{port}" if port else "")


@dataclass(frozen=True)
class Timing:
    """A profile's [timing]. The defaults are a real machine's (MACHINE_TIMING); the bench profile
    relaxes them for a bench on an ordinary computer."""

    period: float = 0.001
    sensor_timeout: float = 0.003
    valve_timeout: float = 0.002
    heartbeat_timeout: float = 0.05
    max_counter_delta: int = 1
    overrun_streak: int = 3          # consecutive loop overruns that count as a fault
    wake_early: float = 0.0          # s: the gateway stops sleeping this long before each deadline and polls
                                     # the bus until it (a kernel that wakes a sleeper late: a VM wakes
                                     # 30-100 us late, PREEMPT_RT ~10 us); it costs that share of a core
    plant_lead: float = 0.0          # s: a simulated plant on the same host ticks this long before each of the
                                     # gateway's deadlines (both on one grid of CLOCK_MONOTONIC), so that its
                                     # positions are in and its CPU free when the gateway ticks; 0: each node
                                     # keeps the phase it started with (a real machine's sensors do)

    def __post_init__(self):
        problems = timing_problems(self)
        if problems:
            raise BadValue("; ".join(problems))

    def overrides(self) -> dict:
        """Every field, as `exhil ... --timing KEY=VALUE` takes them (a child process gets the same)."""
        return dataclasses.asdict(self)


# the shortest period the gateway may be given: 10 kHz. This DBC's frames need 46 % of a 1 Mbit/s bus at
# 1 kHz (exhil busload); below 0.1 ms nothing could carry them, and the loop's arrays (a whole cycle of
# ticks) would no longer fit in memory
MIN_PERIOD = 1e-4
MAX_PERIOD = 1.0
MAX_TIMEOUT = 60.0


def timing_problems(t: "Timing") -> list[str]:
    """What is wrong with a [timing] table, each in a few words (empty: nothing). A timeout shorter than
    the period could never be met: a sensor sends, and the gateway checks, once a period."""
    import math
    out = []
    numbers = {"period": t.period, "sensor_timeout": t.sensor_timeout, "valve_timeout": t.valve_timeout,
               "heartbeat_timeout": t.heartbeat_timeout, "wake_early": t.wake_early, "plant_lead": t.plant_lead}
    for name, v in numbers.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            out.append(f"{name} = {v!r} is not a finite number of seconds")
    for name, v, lo, hi in (("max_counter_delta", t.max_counter_delta, 1, 15),
                            ("overrun_streak", t.overrun_streak, 1, 10**9)):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            out.append(f"{name} = {v!r} must be a whole number from {lo} to {hi}"
                       + (" (the E2E counter has 4 bits)" if name == "max_counter_delta" else ""))
    if out:
        return out
    if not MIN_PERIOD <= t.period <= MAX_PERIOD:
        out.append(f"period = {t.period:g} s must be within {MIN_PERIOD:g} .. {MAX_PERIOD:g} s")
        return out
    for name in ("sensor_timeout", "valve_timeout", "heartbeat_timeout"):
        v = numbers[name]
        if v < t.period:
            out.append(f"{name} = {v:g} s is shorter than the period ({t.period:g} s): it could never be met")
        elif v > MAX_TIMEOUT:
            out.append(f"{name} = {v:g} s is longer than {MAX_TIMEOUT:g} s: it would never trip")
    for name in ("wake_early", "plant_lead"):
        v = numbers[name]
        if not 0.0 <= v < t.period:
            out.append(f"{name} = {v:g} s must be at least 0 and shorter than the period ({t.period:g} s)")
    return out


MACHINE_TIMING = Timing()            # a real machine's timeouts: what `exhil faults` judges at


@dataclass(frozen=True)
class Calibration:
    """position (m) = sign * scale * (signal value - offset)."""

    offset: float = 0.0
    scale: float = 1.0
    sign: int = 1

    def __post_init__(self):
        _check_sign(self.sign, "calibration")
        _check_finite(self, ("offset", "scale"), "calibration")
        if self.scale == 0:
            raise BadValue("calibration: scale = 0 turns every position into 0")

    def to_position(self, raw: float) -> float:
        return self.sign * self.scale * (raw - self.offset)

    def to_signal(self, position: float) -> float:
        return position / (self.sign * self.scale) + self.offset


@dataclass(frozen=True)
class ValveOutput:
    deadband: float = 0.0     # the valve's dead zone as a share of the command range, compensated
    limit: float = 1.0        # |command| never exceeds this
    sign: int = 1

    def __post_init__(self):
        _check_sign(self.sign, "valves")
        _check_finite(self, ("deadband", "limit"), "valves")
        if not 0.0 <= self.deadband < 0.5:
            raise BadValue(f"valves: deadband = {self.deadband:g} must be within 0 .. 0.5 (a share of the command range)")
        if not 0.0 < self.limit <= 1.0:
            raise BadValue(f"valves: limit = {self.limit:g} must be within 0 .. 1 (the command is normalised)")


def _check_sign(sign, where: str) -> None:
    if isinstance(sign, bool) or sign not in (1, -1):
        raise BadValue(f"{where}: sign = {sign!r} must be 1 or -1")


def _check_finite(obj, names, where: str) -> None:
    import math
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise BadValue(f"{where}: {name} = {v!r} is not a finite number")


def _table(cls, d, where: str):
    """A dataclass from a profile's table: an unknown key or a wrong value is said with where it is."""
    if not isinstance(d, dict):
        raise BadValue(f"{where} must be a table, not {d!r}")
    known = [f.name for f in dataclasses.fields(cls)]
    for k in d:
        if k not in known:
            raise BadValue(f"{where}: unknown key {k!r} (one of {', '.join(known)})")
    try:
        return cls(**d)
    except BadValue as exc:
        msg = str(exc)
        msg = msg.split(": ", 1)[1] if msg.startswith(("calibration: ", "valves: ")) else msg
        raise BadValue(f"{where}: {msg}") from None


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    machine: str
    bus: BusSpec
    dbc_path: Path
    timing: Timing
    e2e: dict
    signals: dict
    calibration: dict
    valves: dict
    source: Path
    extra: dict = field(default_factory=dict)
    gains: str | None = None      # the gain folder tuned on this profile's machine (gains/<folder>/)
    supervision: dict = field(default_factory=dict)   # [supervision]: the supervisor's limits (gateway)
    plant: FmuPlantSpec | None = None   # [plant]: what emulates the machine on the bench (None: the built-in
                                        # model of `machine`; exhil_lib/plant_spec.py)
    adapter: str = "can"    # the machine adapter, by name in the entry-point groups exhil.gateway_adapters and
                            # exhil.plant_adapters: "can" (frames of the DBC), "canopen" (a [canopen] table)

    def with_bus(self, bus: BusSpec | str | None) -> "Profile":
        if bus is None:
            return self
        spec = bus if isinstance(bus, BusSpec) else BusSpec.parse(bus, self.bus)
        return dataclasses.replace(self, bus=spec)


def _read_profile(path: Path) -> dict:
    """A profile file; with `extends = "other"` a layer over that profile (exhil_lib/layers.py), which
    names itself: the name and description are not inherited."""
    return read_layers(path, "profile", "extends", lambda name: find_resource("profile", name, "exhil_lib.profiles"),
                       not_inherited=("name", "description"), prepare=_fmu_beside_its_layer)


def _fmu_beside_its_layer(own: dict, path: Path) -> dict:
    """A layer's `[plant] fmu` is relative to that layer's file, not to the profile that extends it."""
    if "plant" in own:
        own["plant"] = resolve_fmu_path(own["plant"], path.parent)
    return own


def load_profile(name_or_path: str | Path | None = None) -> Profile:
    path = find_resource("profile", name_or_path or "bench", "exhil_lib.profiles").resolve()
    d = _read_profile(path)
    try:
        return _parse_profile(d, path)
    except BadValue as exc:
        said = str(exc)             # a part that names the profile itself already ([plant]: plant_spec)
        raise BadValue(said if said.startswith(f"profile {path.name}:") else f"profile {path.name}: {said}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        # what a file that is not a profile (or half of one) gives
        what = f"no {exc.args[0]!r} (a profile has [bus], [dbc] file, [signals], ...)" if isinstance(exc, KeyError) \
            else str(exc)
        raise BadValue(f"profile {path.name}: not a usable profile: {what}") from None


def _parse_profile(d: dict, path: Path) -> Profile:
    for table in ("bus", "dbc", "timing", "e2e", "signals", "calibration", "valves", "supervision"):
        if table in d and not isinstance(d[table], dict):
            raise BadValue(f"[{table}] must be a table")
    if "dbc" not in d or not isinstance(d["dbc"].get("file"), str):
        raise BadValue("no [dbc] file = \"...\" (a profile names its DBC; see profiles/bench.toml)")
    dbc_file = Path(d["dbc"]["file"])
    if not dbc_file.is_absolute():
        local = path.parent / dbc_file
        # the contract's own DBC files, found as data (the library imports no code of the contract)
        dbc_file = local if local.exists() else data_dir("dbc") / dbc_file
    if not dbc_file.exists():
        raise NotFound(f"profile {path.name}: DBC {dbc_file} not found")
    bus = d.get("bus", {})
    known_bus = {"interface", "channel", "bitrate", "fd"}
    spec = BusSpec(interface=bus.get("interface", "virtual"), channel=str(bus.get("channel", "exhil")),
                   bitrate=int(bus.get("bitrate", 1_000_000)), fd=bool(bus.get("fd", False)),
                   options={k: v for k, v in bus.items() if k not in known_bus})
    cal = {j: _table(Calibration, d.get("calibration", {}).get(j, {}), f"[calibration.{j}]") for j in JOINTS}
    valves = {j: _table(ValveOutput, d.get("valves", {}).get(j, {}), f"[valves.{j}]") for j in JOINTS}
    timing = _table(Timing, d.get("timing", {}), "[timing]")
    if not isinstance(spec.bitrate, int) or spec.bitrate <= 0:
        raise BadValue(f"[bus] bitrate = {spec.bitrate!r} must be a positive number of bit/s")
    known = {"name", "description", "machine", "gains", "supervision", "bus", "dbc", "timing", "e2e", "signals",
             "calibration", "valves", "plant", "adapter"}
    adapter = d.get("adapter", "canopen" if "canopen" in d else "can")
    if not isinstance(adapter, str) or not adapter:
        raise BadValue(f"adapter = {adapter!r}: the name of a machine adapter (\"can\", \"canopen\", or a plug-in's)")
    return Profile(
        name=d.get("name", path.stem), description=d.get("description", ""),
        machine=d.get("machine", "mini_excavator"), bus=spec, dbc_path=dbc_file,
        timing=timing, e2e=d.get("e2e", {}), signals=d.get("signals", {}),
        calibration=cal, valves=valves, source=path,
        extra={k: v for k, v in d.items() if k not in known}, gains=d.get("gains"),
        supervision=dict(d.get("supervision", {})),
        plant=parse_plant(d.get("plant"), path.name), adapter=adapter,
    )
