"""Campaign files (campaigns/*.toml): distributions of machine tolerances, crossed with scenarios and
controllers, and the samples they give.

    campaign = load_campaign("tolerances")          # a name in campaigns/ or a path
    s = campaign.sample(17)                         # Sample: draw, scenario, controller, values, plant
    campaign.size                                   # draws x scenarios x controllers

A campaign file:

    name = "tolerances"
    seed = 1                        # the campaign's seed: with a sample's index, all its randomness
    draws = 200                     # machines drawn; each runs every scenario with every controller
    scenarios = ["s1", "s2"]
    controllers = ["fo-astsmc", "tsmc", "afsmc", "pid"]
    feedforward = "velocity"        # optional (default velocity)
    horizon = 5.0                   # optional: only the first HORIZON s of each scenario (quick looks)
    profile = "bench"               # optional: the hardware profile (and so the machine) by name
    [gains]                         # optional: a gain set per controller (default: its own, for the
    pid = "pid"                     #   feedforward); names in gains/ or paths

    [[parameter]]
    path = "plant.valve_flow_scale.boom"     # a dotted path into the scenario's [plant] table ...
    dist = "normal"                          # uniform | loguniform | normal | choice | integer | fixed
    mean = 1.0
    std = 0.04
    low = 0.9                                # normal: truncated to [low, high] (required)
    high = 1.1
    source = "proportional valve datasheets: rated flow +-10 %"

    [[parameter]]
    path = "machine.cylinders.arm.coulomb_friction"   # ... or into the machine description
    dist = "uniform"
    low = 0.7
    high = 1.5
    relative = true                          # the draw multiplies the machine file's value

Paths. `plant.<key>...` sets a key of the scenario's [plant] table, over what the scenario has there:
valve_flow_scale.<joint>, cylinders.<joint>.<field>, sensor_noise, noise_seed. `machine.<path>` is
any parameter of the machine description, by its path in the machine file (exhil_lib.machine.parameter_paths:
valves.overlap, valves.hysteresis, cylinders.boom.bristle_stiffness, fluid.temperature, payload.mass,
sensors.frame_loss, ...) or in exhil_lib.machine.Machine (exhil/running/machine_paths.py: bulk_modulus), applied to
the plant only, through [plant.machine] (exhil_lib.machine.set_parameter). `fmu.<name>` is a parameter of
the profile's FMU plant (its [plant] table, docs/fmu.md), by the FMU's own name, set through [plant.fmu]
(relative draws multiply its [plant.parameters] value, else its start value). A machine parameter added to the
description later is reachable with no code; its path is checked against the description when the
campaign is loaded. A parameter with no value in the machine (fluid.temperature on the paper's machine:
no temperature scaling) takes absolute draws only.

Samples. Sample k is draw d = k // (scenarios x controllers) run on scenario and controller
(k // controllers) % scenarios and k % controllers: every controller meets the same machines (common
random numbers), and adding draws keeps every existing sample's meaning. A draw's value of a parameter
comes from numpy.random.SeedSequence(seed, spawn_key=(d, crc32(path))) alone: from the campaign's seed
and the sample's index, independent of the other parameters (adding one changes no other's values) and
of where or in which order samples run.

Random streams. Every sample's random streams are its own: its sensors' noise, latency jitter and frame
loss (plant_server/sensor_model.py, the plant's only random stream) are seeded with
Campaign.sample_seed(k), from numpy.random.SeedSequence(seed, spawn_key=(STREAMS, k)), set as the
sample's machine.sensors.seed (over the machine file's and the scenario's). So two machines that draw
the same frame-loss rate do not lose the same frames, and neither do two controllers on one machine:
a failure rate counts independent events. A campaign that draws the seed itself (a parameter
machine.sensors.seed or plant.noise_seed) keeps its draws instead. A plain `exhil run` keeps the
machine file's and the scenario's seed.

Pure but for reading the campaign file and the scenarios, gain sets and machine it names.
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exhil_lib.errors import BadValue, UserError
from exhil_lib.resources import find_resource, read_toml

# the [plant] keys this version's plant and bus-free simulation read (a `plant.` path outside them is
# refused: most likely a typing mistake; machine parameters are `machine.<path>`)
PLANT_KEYS = ("valve_flow_scale", "cylinders", "sensor_noise", "noise_seed", "machine", "fmu")
CAMPAIGN_KEYS = {"name", "description", "seed", "draws", "scenarios", "controllers", "feedforward", "horizon",
                 "profile", "gains", "parameter", "notes"}
FEEDFORWARDS = ("velocity", "none")
# the parameter that seeds a sample's random streams (the sensors'), and the paths that draw it instead
STREAM_SEED = "machine.sensors.seed"
SEED_PATHS = (STREAM_SEED, "plant.noise_seed")
STREAMS = zlib.crc32(b"sample random streams")     # the spawn key that sets them apart from the draws


# ---------------------------------------------------------------------------- distributions
def _number(d: dict, key: str, where: str) -> float:
    if key not in d:
        raise BadValue(f"{where}: needs {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BadValue(f"{where}: {key} = {v!r} is not a finite number")
    return float(v)


@dataclass(frozen=True)
class Distribution:
    kind: str
    args: dict

    KINDS = {"uniform": ("low", "high"), "loguniform": ("low", "high"), "normal": ("mean", "std", "low", "high"),
             "choice": ("values", "weights"), "integer": ("low", "high"), "fixed": ("value",)}

    @classmethod
    def parse(cls, d: dict, where: str) -> "Distribution":
        kind = d.get("dist")
        if kind not in cls.KINDS:
            raise BadValue(f"{where}: dist = {kind!r}: use one of {', '.join(cls.KINDS)}")
        extra = set(d) - set(cls.KINDS[kind]) - {"dist", "path", "relative", "source"}
        if extra:
            raise BadValue(f"{where}: {kind} takes {', '.join(cls.KINDS[kind])}, not {', '.join(sorted(extra))}")
        if kind in ("uniform", "loguniform", "integer"):
            lo, hi = _number(d, "low", where), _number(d, "high", where)
            if kind == "integer":
                if lo != int(lo) or hi != int(hi) or hi < lo:
                    raise BadValue(f"{where}: integer needs whole numbers low <= high")
                return cls(kind, {"low": int(lo), "high": int(hi)})
            if not hi > lo or (kind == "loguniform" and lo <= 0.0):
                raise BadValue(f"{where}: {kind} needs low < high" + (", low > 0" if kind == "loguniform" else ""))
            return cls(kind, {"low": lo, "high": hi})
        if kind == "normal":
            mean, std = _number(d, "mean", where), _number(d, "std", where)
            lo, hi = _number(d, "low", where), _number(d, "high", where)
            if not std > 0.0 or not hi > lo:
                raise BadValue(f"{where}: normal needs std > 0 and low < high (it is truncated to them)")
            nd = statistics.NormalDist(mean, std)
            if nd.cdf(hi) - nd.cdf(lo) < 1e-6:
                raise BadValue(f"{where}: [{lo:g}, {hi:g}] holds almost none of normal({mean:g}, {std:g})")
            return cls(kind, {"mean": mean, "std": std, "low": lo, "high": hi})
        if kind == "choice":
            values = d.get("values")
            if not isinstance(values, list) or not values:
                raise BadValue(f"{where}: choice needs a non-empty list `values`")
            weights = d.get("weights")
            if weights is not None:
                if (not isinstance(weights, list) or len(weights) != len(values)
                        or any(isinstance(w, bool) or not isinstance(w, (int, float)) or w < 0 for w in weights)
                        or sum(weights) <= 0):
                    raise BadValue(f"{where}: weights must be {len(values)} numbers >= 0, not all 0")
                weights = [float(w) for w in weights]
            return cls(kind, {"values": list(values), "weights": weights})
        if "value" not in d:
            raise BadValue(f"{where}: fixed needs `value`")
        return cls(kind, {"value": d["value"]})

    def draw(self, rng: np.random.Generator):
        a = self.args
        if self.kind == "uniform":
            return float(a["low"] + (a["high"] - a["low"]) * rng.random())
        if self.kind == "loguniform":
            return float(math.exp(math.log(a["low"]) + (math.log(a["high"]) - math.log(a["low"])) * rng.random()))
        if self.kind == "normal":      # inverse CDF over the truncated range: one uniform draw, no rejection
            nd = statistics.NormalDist(a["mean"], a["std"])
            lo, hi = nd.cdf(a["low"]), nd.cdf(a["high"])
            u = lo + (hi - lo) * rng.random()
            return float(min(max(nd.inv_cdf(min(max(u, 1e-300), 1.0 - 1e-16)), a["low"]), a["high"]))
        if self.kind == "integer":
            return int(rng.integers(a["low"], a["high"] + 1))
        if self.kind == "choice":
            w = a["weights"]
            p = None if w is None else np.array(w) / sum(w)
            return a["values"][int(rng.choice(len(a["values"]), p=p))]
        return a["value"]

    def describe(self) -> str:
        a = self.args
        if self.kind == "integer":
            return f"integer [{a['low']}, {a['high']}]"
        if self.kind in ("uniform", "loguniform"):
            return f"{self.kind} [{a['low']:g}, {a['high']:g}]"
        if self.kind == "normal":
            return f"normal({a['mean']:g}, {a['std']:g}) in [{a['low']:g}, {a['high']:g}]"
        if self.kind == "choice":
            return "choice of " + ", ".join(map(str, a["values"])) + (f" (weights {a['weights']})" if a["weights"] else "")
        return f"fixed {a['value']!r}"


@dataclass(frozen=True)
class Parameter:
    path: str                  # "plant.sensor_noise", "machine.valves.dead_zone"
    dist: Distribution
    relative: bool = False     # the draw multiplies the nominal value (machine.* paths)
    source: str = ""
    nominal: object = None     # the machine file's value (machine.* paths), else None

    def value(self, rng: np.random.Generator):
        v = self.dist.draw(rng)
        return float(v) * float(self.nominal) if self.relative else v


@dataclass(frozen=True)
class Sample:
    index: int
    draw: int
    scenario: str
    controller: str
    values: dict               # path -> value, in the campaign's order
    plant: dict                # the [plant] table these values give (merged over the scenario's by the runner)
    seed: int | None = None    # the seed of its random streams (None: the campaign draws it as a parameter)


# ---------------------------------------------------------------------------- the campaign
@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    seed: int
    draws: int
    scenarios: tuple
    controllers: tuple
    parameters: tuple
    feedforward: str = "velocity"
    horizon: float | None = None
    profile: str | None = None
    gains: dict = field(default_factory=dict)   # controller -> gain set (name or path)
    source: str = ""

    @property
    def size(self) -> int:
        return self.draws * len(self.scenarios) * len(self.controllers)

    def gain_set(self, controller: str) -> str:
        """The gain set (name or path) `controller` runs with: the campaign's [gains], else the one tuned
        on the profile's machine (gateway.controllers.base.default_gain_set)."""
        from exhil_lib.profile import load_profile
        from gateway.controllers.base import default_gain_set

        return self.gains.get(controller) or default_gain_set(controller, self.feedforward,
                                                              load_profile(self.profile).gains)

    def definition(self) -> dict:
        """What decides every sample's numbers (not the number of draws, nor the words). The gain sets:
        the campaign's own, and those its profile's machine was tuned with (a table written with other
        gains does not resume); the versions of the code and the data a row's figures come from
        (exhil/campaign/version.py)."""
        from exhil.campaign.version import code_version, data_version
        from gateway.controllers.base import default_gain_set

        gains = dict(self.gains)
        for c in self.controllers:
            picked = self.gain_set(c)
            if c not in gains and picked != default_gain_set(c, self.feedforward):
                gains[c] = picked
        return {"seed": self.seed, "sample_seeds": not self.draws_own_seed(),
                "scenarios": list(self.scenarios), "controllers": list(self.controllers),
                "feedforward": self.feedforward, "horizon": self.horizon, "profile": self.profile,
                "gains": dict(sorted(gains.items())),
                "parameters": [{"path": p.path, "dist": p.dist.kind, **p.dist.args, "relative": p.relative}
                               for p in self.parameters],
                "code": code_version(), "data": data_version(self)}

    def fingerprint(self, definition: dict | None = None) -> str:
        text = json.dumps(definition or self.definition(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def locate(self, k: int) -> tuple[int, str, str]:
        """Sample k's (draw, scenario, controller)."""
        k = int(k)
        if not 0 <= k < self.size:
            raise BadValue(f"campaign {self.name}: sample {k} is not one of 0..{self.size - 1}")
        nc, ns = len(self.controllers), len(self.scenarios)
        return k // (ns * nc), self.scenarios[(k // nc) % ns], self.controllers[k % nc]

    def draw_values(self, d: int) -> dict:
        """Draw d's value of every parameter: from the campaign's seed and d alone."""
        out = {}
        for p in self.parameters:
            ss = np.random.SeedSequence(self.seed, spawn_key=(int(d), zlib.crc32(p.path.encode())))
            out[p.path] = p.value(np.random.default_rng(ss))
        return out

    def draws_own_seed(self) -> bool:
        """True when a parameter of the campaign draws the sensors' seed (then no sample seed is set)."""
        return any(p.path in SEED_PATHS for p in self.parameters)

    def sample_seed(self, k: int) -> int:
        """Sample k's seed of its random streams: from the campaign's seed and k alone."""
        ss = np.random.SeedSequence(self.seed, spawn_key=(STREAMS, int(k)))
        return int(ss.generate_state(1)[0])

    def sample(self, k: int) -> Sample:
        d, scenario, controller = self.locate(k)
        values = self.draw_values(d)
        seed = None if self.draws_own_seed() else self.sample_seed(k)
        return Sample(int(k), d, scenario, controller, values, plant_table(values, seed), seed)


def plant_table(values: dict, seed: int | None = None) -> dict:
    """{path: value} -> the [plant] table it sets: plant.x.y -> [plant] x.y, machine.p -> [plant.machine] p;
    a sample's seed -> [plant.machine.sensors] seed (applied last: over the scenario's own)."""
    from exhil.running.machine_paths import nest

    flat, fmu = {}, {}
    for path, v in values.items():
        root, _, rest = path.partition(".")
        if root == "fmu":                 # an FMU's parameter names may hold dots: kept whole
            fmu[rest] = v
        else:
            flat[rest if root == "plant" else f"machine.{rest}"] = v
    if seed is not None:
        flat[STREAM_SEED] = int(seed)
    out = nest(flat)
    if fmu:
        out["fmu"] = fmu
    return out


def load_campaign(name_or_path: str | Path) -> Campaign:
    path = find_resource("campaign", name_or_path, "exhil.campaigns")
    return parse_campaign(read_toml(path), str(path))


def _names(d: dict, key: str, where: str) -> tuple:
    v = d.get(key)
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise BadValue(f"{where}: {key} must be a non-empty list of names")
    if len(set(v)) != len(v):
        raise BadValue(f"{where}: {key} names one twice")
    return tuple(v)


def parse_campaign(d: dict, source: str = "<campaign>") -> Campaign:
    where = source
    unknown = set(d) - CAMPAIGN_KEYS
    if unknown:
        raise BadValue(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (a campaign has "
                       f"{', '.join(sorted(CAMPAIGN_KEYS))})")
    seed, draws = d.get("seed", 0), d.get("draws")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadValue(f"{where}: seed must be an integer >= 0")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise BadValue(f"{where}: draws must be an integer >= 1 (how many machines to draw)")
    scenarios, controllers = _names(d, "scenarios", where), _names(d, "controllers", where)
    feedforward = d.get("feedforward", "velocity")
    if feedforward not in FEEDFORWARDS:
        raise BadValue(f"{where}: feedforward must be one of {', '.join(FEEDFORWARDS)}")
    horizon = d.get("horizon")
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or horizon <= 0):
        raise BadValue(f"{where}: horizon must be a number of seconds > 0")
    gains = d.get("gains") or {}
    if not isinstance(gains, dict) or not all(isinstance(v, str) for v in gains.values()):
        raise BadValue(f"{where}: [gains] maps a controller to a gain set name or path")
    stray = set(gains) - set(controllers)
    if stray:
        raise BadValue(f"{where}: [gains] names controllers the campaign does not run: {', '.join(sorted(stray))}")
    profile = d.get("profile")

    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile
    from gateway.controllers.base import list_controllers
    known = list_controllers()
    for c in controllers:
        if c not in known:
            raise BadValue(f"{where}: no controller {c!r} (there are: {', '.join(known)})")
    prof = load_profile(profile)
    machine = load_machine(prof.machine)

    raw = d.get("parameter") or []
    if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
        raise BadValue(f"{where}: parameters are [[parameter]] tables")
    params, seen = [], set()
    for i, p in enumerate(raw):
        ref = f"{where}: parameter {i + 1}"
        params.append(_parameter(p, ref, machine, prof))
        if params[-1].path in seen:
            raise BadValue(f"{ref}: {params[-1].path} is given twice")
        seen.add(params[-1].path)
    return Campaign(name=str(d.get("name") or Path(source).stem), description=str(d.get("description", "")),
                    seed=seed, draws=draws, scenarios=scenarios, controllers=controllers,
                    parameters=tuple(params), feedforward=feedforward,
                    horizon=float(horizon) if horizon is not None else None, profile=profile,
                    gains=dict(gains), source=source)


def _fmu_parameter(p: dict, ref: str, name: str, profile, dist, relative: bool) -> Parameter:
    """fmu.<name>: a parameter of the profile's FMU plant; nominal: its [plant.parameters] value, else its start."""
    if profile is None or profile.plant is None:
        raise BadValue(f"{ref}: fmu.<name> needs a profile whose [plant] is an FMU (the campaign's profile "
                       f"{getattr(profile, 'name', None)!r} has the built-in model)")
    from plant_server.fmu_description import describe_fmu
    md = describe_fmu(profile.plant.fmu)
    v = {x.name: x for x in md.modelVariables}.get(name)
    if v is None or v.causality != "parameter":
        raise BadValue(f"{ref}: FMU {profile.plant.name} has no parameter {name!r}"
                       + (f" ({name} has causality {v.causality})" if v is not None else ""))
    nominal = profile.plant.parameters.get(name, v.start)
    try:
        nominal = float(nominal) if nominal is not None else None
    except ValueError:
        nominal = None
    if relative and nominal is None:
        raise BadValue(f"{ref}: relative needs a number as {name}'s nominal value")
    return Parameter(f"fmu.{name}", dist, relative, str(p.get("source", "")), nominal)


def _parameter(p: dict, ref: str, machine, profile=None) -> Parameter:
    from exhil_lib.machine import parameter_paths, set_parameter
    from exhil.running.machine_paths import get_value, is_table

    path = p.get("path")
    if not isinstance(path, str) or not path:
        raise BadValue(f"{ref}: needs a path (plant.<key>... or machine.<path>)")
    ref = f"{ref} ({path})"
    root, _, rest = path.partition(".")
    if root not in ("plant", "machine", "fmu") or not rest or "" in rest.split("."):
        raise BadValue(f"{ref}: a path starts with plant. (the scenario's [plant] table), machine. "
                       f"(the machine description) or fmu. (a parameter of the profile's FMU plant)")
    dist = Distribution.parse(p, ref)
    relative = p.get("relative", False)
    if not isinstance(relative, bool):
        raise BadValue(f"{ref}: relative is true or false")
    if root == "fmu":
        return _fmu_parameter(p, ref, rest, profile, dist, relative)
    nominal = None
    if root == "plant":
        key = rest.split(".")[0]
        if key not in PLANT_KEYS:
            raise BadValue(f"{ref}: the [plant] table has no key {key!r} (it has {', '.join(PLANT_KEYS)}); "
                           f"a parameter of the machine description is machine.<path>")
        if key in ("machine", "fmu"):
            return _parameter({**p, "path": rest}, ref, machine, profile)
        if relative:
            raise BadValue(f"{ref}: relative draws need a machine.<path> (the nominal value is the machine file's)")
    else:
        # the machine file's terms (fluid.bulk_modulus, boom.mass) or the Machine tree's (bulk_modulus)
        settable = parameter_paths(machine)
        nominal = settable[rest] if rest in settable else get_value(machine, rest)
        if is_table(nominal):
            raise BadValue(f"{ref}: machine.{rest} is a table, not a value")
        if nominal is not None:
            set_parameter(machine, rest, nominal)    # what the plant's setter refuses (the linkage geometry)
        if relative and (isinstance(nominal, bool) or not isinstance(nominal, (int, float))):
            raise BadValue(f"{ref}: relative needs a number at machine.{rest}, not {nominal!r}")
    if relative and dist.kind in ("choice", "fixed") and not all(
            isinstance(v, (int, float)) and not isinstance(v, bool)
            for v in (dist.args.get("values") or [dist.args.get("value")])):
        raise BadValue(f"{ref}: relative values must be numbers")
    return Parameter(path, dist, relative, str(p.get("source", "")), nominal)


def check_campaign(campaign: Campaign) -> None:
    """What can only be checked by building it: the scenarios, the gain sets, and draw 0's [plant] table
    applied to the machine (a cylinder field that does not exist, a value of the wrong kind)."""
    from exhil_lib.machine import load_machine, with_plant_overrides
    from exhil_lib.profile import load_profile
    from exhil_lib.layers import merge_tables
    from exhil_lib.scenario import load_scenario
    from gateway.controllers.base import load_gains

    profile = load_profile(campaign.profile)
    machine = load_machine(profile.machine)
    plant = campaign.sample(0).plant
    for name in campaign.scenarios:
        sc = load_scenario(name)
        try:
            if profile.plant is not None:     # an FMU: the sensors' keys, and its parameters by name
                from plant_server.fmu_description import Mapping, describe_fmu
                from plant_server.plant_factory import split_fmu_overrides
                sensors, parameters = split_fmu_overrides(merge_tables(sc.get("plant", {}), plant), profile.plant.name)
                with_plant_overrides(machine, sensors)
                Mapping(profile.plant, describe_fmu(profile.plant.fmu), parameters)
                continue
            with_plant_overrides(machine, merge_tables(sc.get("plant", {}), plant))
        except UserError:
            raise
        except (TypeError, ValueError, KeyError) as exc:
            raise BadValue(f"campaign {campaign.name}: its [plant] values do not apply to the machine on "
                           f"{name}: {exc}") from None
    for c in campaign.controllers:
        load_gains(campaign.gain_set(c))
