"""A profile's [plant] table: what emulates the machine on the bench. Pure data: parsed and checked
against itself here, against the FMU (FMI 2.0 or 3.0) in plant_server/fmu_plant.py.

Without a [plant] table the bench runs the built-in model (plant_server/model.py) of the profile's
`machine`. With one, an FMI 2.0 or 3.0 co-simulation FMU:

    [plant]
    fmu = "my_machine.fmu"            # relative to the profile file that says it
    [plant.inputs]                    # FMU input variable for each plant input (role)
    "boom.spool" = "u_boom"           # normalised valve command -1..1 (required, each joint)
    "boom.load" = "F_boom"            # N, + opposes extension (optional)
    [plant.outputs]
    "boom.position" = "y_boom"        # m, 0 = retracted (required, each joint)
    "boom.velocity" = "v_boom"        # m/s (optional; so are the others of OUTPUT_ROLES)
    [plant.start]                     # FMU parameters set from the scenario's start positions
    "boom.position" = "y0_boom"
    [plant.parameters]                # any other FMU parameter, by name
    Kv_boom = 0.12
    [plant.scale]                     # SI value = FMU value * scale, for a variable not in SI units
    "boom.position" = 0.001           # the FMU's y_boom is in mm

docs/fmu.md has the whole story.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import JOINTS

#: plant input roles -> SI unit (what the plant node hands the model each period)
INPUT_ROLES = {**{f"{j}.spool": "1" for j in JOINTS}, **{f"{j}.load": "N" for j in JOINTS}}
REQUIRED_INPUTS = tuple(f"{j}.spool" for j in JOINTS)
#: plant output roles -> (SI unit, the PlantState field they fill, index in it or None for a scalar)
OUTPUT_ROLES = {
    **{f"{j}.position": ("m", "positions", i) for i, j in enumerate(JOINTS)},
    **{f"{j}.velocity": ("m/s", "velocities", i) for i, j in enumerate(JOINTS)},
    **{f"{j}.joint_angle": ("rad", "joint_angles", i) for i, j in enumerate(JOINTS)},
    **{f"{j}.cap_pressure": ("Pa", "cap_pressures", i) for i, j in enumerate(JOINTS)},
    **{f"{j}.rod_pressure": ("Pa", "rod_pressures", i) for i, j in enumerate(JOINTS)},
    **{f"{j}.spool_position": ("1", "spools", i) for i, j in enumerate(JOINTS)},
    "supply_pressure": ("Pa", "supply_pressure", None),
    "pump_flow": ("m3/s", "pump_flow", None),
    "relief_flow": ("m3/s", "relief_flow", None),
}
REQUIRED_OUTPUTS = tuple(f"{j}.position" for j in JOINTS)
#: start roles: FMU parameters set from the scenario's start pose before initialisation
START_ROLES = {f"{j}.position": "m" for j in JOINTS}

#: units an FMU may declare, as SI factors (value in SI = value in the unit * factor); an FMU unit not
#: listed is compared by name only
UNIT_FACTORS = {
    "m": ("m", 1.0), "mm": ("m", 1e-3), "cm": ("m", 1e-2),
    "m/s": ("m/s", 1.0), "mm/s": ("m/s", 1e-3),
    "N": ("N", 1.0), "kN": ("N", 1e3),
    "Pa": ("Pa", 1.0), "kPa": ("Pa", 1e3), "MPa": ("Pa", 1e6), "bar": ("Pa", 1e5),
    "rad": ("rad", 1.0), "deg": ("rad", math.pi / 180.0),
    "m3/s": ("m3/s", 1.0), "m^3/s": ("m3/s", 1.0), "l/min": ("m3/s", 1e-3 / 60.0), "L/min": ("m3/s", 1e-3 / 60.0),
    "1": ("1", 1.0), "": ("1", 1.0), "%": ("1", 1e-2),
}
#: the SI units of the roles as the exponents of an FMI <BaseUnit> (kg, m, s, A, K, mol, cd, rad): a unit
#: the FMU defines in its <UnitDefinitions> is that base unit times its factor, whatever its name
BASE_UNIT_EXPONENTS = {
    "m": (0, 1, 0, 0, 0, 0, 0, 0), "m/s": (0, 1, -1, 0, 0, 0, 0, 0), "N": (1, 1, -2, 0, 0, 0, 0, 0),
    "Pa": (1, -1, -2, 0, 0, 0, 0, 0), "rad": (0, 0, 0, 0, 0, 0, 0, 1), "m3/s": (0, 3, -1, 0, 0, 0, 0, 0),
    "1": (0, 0, 0, 0, 0, 0, 0, 0),
}
PLANT_KEYS = ("fmu", "inputs", "outputs", "start", "parameters", "scale")


@dataclass(frozen=True)
class FmuPlantSpec:
    """The [plant] table of a profile whose bench plant is an FMU."""

    fmu: Path                       # absolute
    inputs: dict                    # role -> FMU variable name
    outputs: dict
    start: dict
    parameters: dict = field(default_factory=dict)   # FMU variable name -> value
    scale: dict = field(default_factory=dict)        # role -> SI per FMU unit
    profile: str = ""               # the profile file that names it (for messages)

    @property
    def name(self) -> str:
        return self.fmu.name

    def factor(self, role: str) -> float:
        return float(self.scale.get(role, 1.0))


def resolve_fmu_path(plant: dict, folder: Path) -> dict:
    """A layer's [plant] table with its `fmu` made absolute against that layer's own folder (a profile
    that extends another keeps the path its base gave, relative to the base's file)."""
    if not isinstance(plant, dict) or not isinstance(plant.get("fmu"), str):
        return plant
    p = Path(plant["fmu"]).expanduser()
    return {**plant, "fmu": str(p if p.is_absolute() else (folder / p).resolve())}


def parse_plant(d, where: str) -> FmuPlantSpec | None:
    """The [plant] table of profile `where`; None: no table (the built-in model)."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise BadValue(f"profile {where}: [plant] must be a table")
    unknown = set(d) - set(PLANT_KEYS)
    if unknown:
        raise BadValue(f"profile {where}: [plant] has no key {', '.join(sorted(unknown))} (it has "
                       f"{', '.join(PLANT_KEYS)})")
    if not d:
        return None
    if not isinstance(d.get("fmu"), str) or not d["fmu"]:
        raise BadValue(f"profile {where}: [plant] needs fmu = \"FILE.fmu\" (relative to the profile file)")
    fmu = Path(d["fmu"])
    if not fmu.is_file():
        raise NotFound(f"profile {where}: [plant] fmu {fmu} not found")

    def table(key: str, roles, required=(), values=str) -> dict:
        t = d.get(key, {})
        if not isinstance(t, dict):
            raise BadValue(f"profile {where}: [plant.{key}] must be a table")
        out = {}
        for role, v in t.items():
            if roles is not None and role not in roles:
                raise BadValue(f"profile {where}: [plant.{key}] has no role {role!r} (roles: {', '.join(roles)})")
            if values is str and (not isinstance(v, str) or not v):
                raise BadValue(f"profile {where}: [plant.{key}] {role!r} must name an FMU variable (a string)")
            if values is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                    or v == 0):
                raise BadValue(f"profile {where}: [plant.{key}] {role!r} must be a finite number, not 0")
            out[role] = v
        missing = [r for r in required if r not in out]
        if missing:
            raise BadValue(f"profile {where}: [plant.{key}] needs {', '.join(missing)} (each joint's)")
        return out

    inputs = table("inputs", INPUT_ROLES, REQUIRED_INPUTS)
    outputs = table("outputs", OUTPUT_ROLES, REQUIRED_OUTPUTS)
    start = table("start", START_ROLES)
    scale = table("scale", {**INPUT_ROLES, **{r: u for r, (u, _, _) in OUTPUT_ROLES.items()}}, values=float)
    parameters = d.get("parameters", {})
    if not isinstance(parameters, dict):
        raise BadValue(f"profile {where}: [plant.parameters] must be a table of FMU parameter = value")
    for name, v in parameters.items():
        if not isinstance(v, (bool, int, float, str)) or (isinstance(v, float) and not math.isfinite(v)):
            raise BadValue(f"profile {where}: [plant.parameters] {name} = {v!r}: a number, true/false or a string")
    named = [*inputs.values(), *outputs.values(), *start.values()]
    twice = sorted({n for n in named if named.count(n) > 1} | (set(parameters) & set(named)))
    if twice:
        raise BadValue(f"profile {where}: [plant] maps FMU variable {', '.join(twice)} twice")
    return FmuPlantSpec(fmu=fmu, inputs=inputs, outputs=outputs, start=start, parameters=dict(parameters),
                        scale=scale, profile=where)
