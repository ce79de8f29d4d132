"""The one factory of plant models: the plant node (through exhil/running/run.py), the bus-free simulation and
every tool get their plant here, chosen by the profile's [plant] table (plant_server/plant_model.py has
the interface, docs/fmu.md the story)."""

from __future__ import annotations

import numpy as np

from exhil_lib.errors import BadValue
from exhil_lib.machine import Machine, with_plant_overrides
from plant_server.plant_model import PlantModel


def is_fmu_profile(profile) -> bool:
    return getattr(profile, "plant", None) is not None


def make_plant_model(profile, machine: Machine, overrides: dict | None = None) -> PlantModel:
    """The model that emulates the machine of `profile` on the bench: its [plant] FMU, else the built-in
    model of `machine` (the profile's). `overrides`: the scenario's [plant] table (a campaign sample's
    values merged in): machine parameters for the built-in model; for an FMU, [plant.fmu] NAME = value
    sets its parameters, and only the sensor keys of the machine apply (the bench's sensors)."""
    spec = getattr(profile, "plant", None)
    if spec is None:
        from plant_server.model import ExcavatorPlant
        return ExcavatorPlant(with_plant_overrides(machine, overrides))
    from plant_server.fmu_plant import FmuPlant
    sensor_overrides, parameters = split_fmu_overrides(overrides, spec.name)
    sensors = with_plant_overrides(machine, sensor_overrides).sensors
    return FmuPlant(spec, sensors=sensors, parameters=parameters, strokes=np.array(machine.strokes, dtype=float))


#: a scenario's [plant] keys that reach the bench's sensors, not the model (exhil_lib.machine)
_SENSOR_KEYS = ("sensor_noise", "noise_seed")


def split_fmu_overrides(overrides: dict | None, fmu_name: str) -> tuple[dict, dict]:
    """A scenario's [plant] table on an FMU plant: (the machine overrides that reach the sensors,
    the FMU parameters of [plant.fmu]). A machine parameter of the built-in model is refused: it
    would silently change nothing."""
    from exhil_lib.machine import flatten_overrides
    if not overrides:
        return {}, {}
    parameters = dict(overrides.get("fmu") or {})
    sensors: dict = {}
    rest = {k: v for k, v in overrides.items() if k != "fmu"}
    flat = flatten_overrides({k: v for k, v in rest.items() if k != "machine"})
    flat.update(flatten_overrides(rest.get("machine")))
    for path, value in flat.items():
        if path in _SENSOR_KEYS or path.startswith("sensors."):
            sensors[path] = value
        else:
            raise BadValue(f"the scenario's [plant] sets {path}, a parameter of the built-in model; the plant is "
                           f"FMU {fmu_name}: set its parameters as [plant.fmu] NAME = value (or a campaign's "
                           f"fmu.NAME)")
    return sensors, parameters
