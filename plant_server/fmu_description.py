"""An FMU read and checked before it is stepped (plant_server/fmu_plant.py steps it): fmpy's model
description (FMI 2.0 or 3.0, co-simulation, a binary for this platform), the units of its variables
against their roles', and the profile's [plant] tables mapped onto its variables (`Mapping`: value
references and scales); the extracted copy of each FMU file a process steps. Every mistake is a
BadValue (or NotFound) of one line naming the FMU and the variable.
"""

from __future__ import annotations

import atexit
import math
import os
import shutil
import tempfile
import zipfile
from functools import lru_cache
from pathlib import Path
from xml.etree import ElementTree

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import JOINTS
from exhil_lib.plant_spec import (BASE_UNIT_EXPONENTS, INPUT_ROLES, OUTPUT_ROLES, START_ROLES, UNIT_FACTORS,
                                  FmuPlantSpec)

#: PlantState's layout as a flat vector (as plant_server.hydraulics' outputs): field -> first index
STATE_LAYOUT = {"positions": 0, "velocities": 3, "joint_angles": 6, "cap_pressures": 9, "rod_pressures": 12,
           "spools": 15, "supply_pressure": 18, "pump_flow": 19, "relief_flow": 20, "pump_speed": 21,
           "payload": 22, "digging_force": 23}
N_STATE = 24


# ---------------------------------------------------------------------------- reading an FMU
def describe_fmu(path, *, platform: bool = True):
    """fmpy's model description of the FMU at `path`, checked to be something the bench can step:
    FMI 2.0 or 3.0, co-simulation and (platform) a binary for this machine. Raises NotFound / BadValue."""
    path = Path(path)
    if not path.is_file():
        raise NotFound(f"FMU {path}: no such file")
    st = path.stat()
    return _describe(str(path.resolve()), st.st_mtime_ns, st.st_size, platform)


@lru_cache(maxsize=32)
def _describe(path: str, mtime_ns: int, size: int, platform: bool):
    """describe_fmu's work, once per file version (a plant, its campaign's samples and `exhil fmu` ask
    again and again)."""
    import fmpy
    from fmpy import read_model_description

    name = Path(path).name
    if not zipfile.is_zipfile(path):
        raise BadValue(f"FMU {name}: not an FMU (an FMU is a zip archive with a modelDescription.xml)")
    with zipfile.ZipFile(path) as zf:
        if "modelDescription.xml" not in zf.namelist():
            raise BadValue(f"FMU {name}: not an FMU (the zip archive has no modelDescription.xml)")
        text = zf.read("modelDescription.xml")
    try:                                 # the version first: fmpy reads FMI 1.0 otherwise, or fails on it
        version = ElementTree.fromstring(text).get("fmiVersion")
        md = read_model_description(path, validate=False) if _steppable_version(version) else None
    except Exception as exc:  # noqa: BLE001 - fmpy raises plain Exceptions on a malformed description
        raise BadValue(f"FMU {name}: its modelDescription.xml cannot be read: {' '.join(str(exc).split())}") from None
    if md is None:
        raise BadValue(f"FMU {name}: FMI {version}; the bench steps FMI 2.0 and 3.0 co-simulation FMUs "
                       f"(docs/fmu.md, what is not supported)")
    if md.coSimulation is None:
        have = [k for k, i in (("model exchange", md.modelExchange),
                               ("scheduled execution", getattr(md, "scheduledExecution", None))) if i is not None]
        raise BadValue(f"FMU {name}: {' and '.join(have) or 'no interface'} only; the bench needs a co-simulation FMU "
                       f"(one that brings its own solver and is stepped by fmi{md.fmiVersion[0]}DoStep): export it "
                       f"for co-simulation")
    if platform:
        here = fmpy.platform if md.fmiVersion == "2.0" else fmpy.platform_tuple
        if here not in fmu_platforms(path, md):
            have = fmu_platforms(path, md)
            raise BadValue(f"FMU {name}: no binary for this platform ({here}); it has {', '.join(have) or 'none'}")
    return md


def _steppable_version(version) -> bool:
    return version == "2.0" or str(version).startswith("3.")


def fmu_platforms(path, md) -> list[str]:
    """The platforms the FMU has a binary for, named as its FMI version names them: FMI 2.0's linux64,
    win64, ... (fmpy's supported_platforms); FMI 3.0's platform tuples (x86_64-linux, ...), each only
    where binaries/<tuple>/ holds the co-simulation library; "c-code" for sources."""
    from fmpy import sharedLibraryExtension, supported_platforms
    if md.fmiVersion == "2.0":
        return supported_platforms(str(path))
    lib = md.coSimulation.modelIdentifier if md.coSimulation is not None else None
    out = []
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
    for n in names:
        parts = n.split("/")
        if len(parts) == 3 and parts[0] == "binaries" and parts[2].endswith((".so", ".dll", ".dylib")):
            if lib is not None and parts[1] == _this_tuple() and parts[2] != lib + sharedLibraryExtension:
                continue                   # not the library fmpy loads
            if parts[1] not in out:
                out.append(parts[1])
    if any(n.startswith("sources/") and n.endswith(".c") for n in names):
        out.append("c-code")
    return out


def _this_tuple() -> str:
    import fmpy
    return fmpy.platform_tuple


def variable_unit(v) -> str | None:
    """A variable's unit: its own, else its declared type's; None if it declares none."""
    unit = getattr(v, "unit", None)
    if unit is None and getattr(v, "declaredType", None) is not None:
        unit = getattr(v.declaredType, "unit", None)
    return unit


def unit_quantity(md, unit: str) -> tuple[str, float] | None:
    """The unit as (the role SI unit it measures, SI per unit): from the FMU's own <UnitDefinitions>
    (its <BaseUnit> exponents and factor) where it defines the unit, else by its name (UNIT_FACTORS);
    None: not known. A quantity no role has is given as its base-unit exponents."""
    for u in getattr(md, "unitDefinitions", None) or ():
        if u.name == unit and u.baseUnit is not None:
            b = u.baseUnit
            if b.offset:
                return f"{unit} (an offset of {b.offset:g})", float(b.factor)
            exps = (b.kg, b.m, b.s, b.A, b.K, b.mol, b.cd, b.rad)
            for si, e in BASE_UNIT_EXPONENTS.items():
                if tuple(int(x) for x in exps) == e:
                    return si, float(b.factor)
            parts = [f"{k}^{v}" if v != 1 else k for k, v in zip(("kg", "m", "s", "A", "K", "mol", "cd", "rad"), exps) if v]
            return " ".join(parts), float(b.factor)
    return UNIT_FACTORS.get(unit)


def check_unit(name: str, what: str, var, role: str, si_unit: str, spec: FmuPlantSpec, md=None) -> None:
    """The FMU variable's unit against its role's SI unit: equal, or converted by [plant.scale]."""
    unit = variable_unit(var)
    scale = spec.scale.get(role)
    if unit is None:
        return                        # no unit declared: taken as the role's (exhil fmu check says so)
    known = unit_quantity(md, unit)
    if known is None:
        if scale is None and unit != si_unit:
            raise BadValue(f"FMU {name}: {what} {var.name} is in {unit!r}, role {role} is in {si_unit}: give "
                           f"[plant.scale] \"{role}\" = (SI {si_unit} per {unit}) in the profile")
        return
    dim, factor = known
    if dim == "1" and si_unit == "rad":
        dim = "rad"                   # an angle is a ratio: a unit defined without exponents measures it
    if dim != si_unit:
        raise BadValue(f"FMU {name}: {what} {var.name} is in {unit}, role {role} is in {si_unit}: not the same "
                       f"quantity (map another variable)")
    if scale is None and factor != 1.0:
        raise BadValue(f"FMU {name}: {what} {var.name} is in {unit}, role {role} is in {si_unit}: "
                       f"[plant.scale] \"{role}\" = {factor:g} in the profile says so")
    if scale is not None and not math.isclose(scale, factor, rel_tol=1e-9):
        raise BadValue(f"FMU {name}: [plant.scale] \"{role}\" = {scale:g} does not turn {unit} ({what} "
                       f"{var.name}) into {si_unit} (that is {factor:g})")


class Mapping:
    """The profile's [plant] tables resolved against the FMU's variables: value references, scales."""

    def __init__(self, spec: FmuPlantSpec, md, parameters: dict | None = None):
        name = spec.name
        by_name = {v.name: v for v in md.modelVariables}
        real_type = "Real" if md.fmiVersion == "2.0" else "Float64"     # what the period's calls exchange

        def var(what: str, vname: str, causalities: tuple, real: bool = True):
            v = by_name.get(vname)
            if v is None:
                raise BadValue(f"FMU {name}: no variable {vname!r} ({what} in the profile's [plant])")
            if v.causality not in causalities:
                raise BadValue(f"FMU {name}: {vname} has causality {v.causality}; {what} needs "
                               f"{' or '.join(causalities)}")
            if getattr(v, "dimensions", None):
                raise BadValue(f"FMU {name}: {vname} is an array; {what} needs a scalar")
            if real and v.type != real_type:
                raise BadValue(f"FMU {name}: {vname} is a{'n' if v.type[0] in 'AEIOU' else ''} {v.type}; {what} "
                               f"needs a{'n' if real_type[0] in 'AEIOU' else ''} {real_type}")
            return v

        self.inputs = []              # (vr, index in [spool x3, load x3], SI -> FMU factor)
        for role, vname in spec.inputs.items():
            v = var(f"input {role}", vname, ("input",))
            check_unit(name, "input", v, role, INPUT_ROLES[role], spec, md)
            joint, _, kind = role.partition(".")
            self.inputs.append((v.valueReference, JOINTS.index(joint) + (3 if kind == "load" else 0),
                                1.0 / spec.factor(role)))
        self.outputs = []             # (vr, index in the state vector, FMU -> SI factor, variable name)
        for role, vname in spec.outputs.items():
            v = var(f"output {role}", vname, ("output",))
            si, field, i = OUTPUT_ROLES[role]
            check_unit(name, "output", v, role, si, spec, md)
            self.outputs.append((v.valueReference, STATE_LAYOUT[field] + (i or 0), spec.factor(role), vname))
        self.start = []               # (vr, joint index, SI -> FMU factor)
        for role, vname in spec.start.items():
            v = var(f"start {role}", vname, ("parameter",))
            check_unit(name, "start parameter", v, role, START_ROLES[role], spec, md)
            self.start.append((v.valueReference, JOINTS.index(role.partition(".")[0]), 1.0 / spec.factor(role)))
        self.parameters = []          # (vr, type, value)
        for pname, value in {**spec.parameters, **(parameters or {})}.items():
            v = var(f"parameter {pname}", pname, ("parameter",), real=False)
            self.parameters.append((v.valueReference, v.type, _typed(name, v, value)))
        self.mapped_names = {vname for *_, vname in self.outputs}


def _typed(name: str, v, value):
    if v.type in ("Real", "Float64", "Float32"):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadValue(f"FMU {name}: parameter {v.name} is a {v.type}; {value!r} is not a finite number")
        return float(value)
    if v.type in ("Integer", "Enumeration") or v.type.startswith(("Int", "UInt")):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
            raise BadValue(f"FMU {name}: parameter {v.name} is an {v.type}; {value!r} is not a whole number")
        return int(value)
    if v.type == "Boolean":
        if not isinstance(value, bool):
            raise BadValue(f"FMU {name}: parameter {v.name} is a Boolean; give true or false, not {value!r}")
        return value
    if v.type == "String":
        return str(value)
    raise BadValue(f"FMU {name}: parameter {v.name} is a {v.type}, which [plant.parameters] cannot set")


# one extraction per FMU file and process (a campaign's worker runs hundreds of samples on one FMU)
_EXTRACTED: dict = {}


def extracted(path: Path) -> str:
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    folder = _EXTRACTED.get(key)
    if folder is None or not os.path.isdir(folder):
        from fmpy import extract
        folder = str(extract(str(path), tempfile.mkdtemp(prefix="exhil-fmu-")))
        _EXTRACTED[key] = folder
    return folder


@atexit.register
def _remove_extracted() -> None:
    for folder in _EXTRACTED.values():
        shutil.rmtree(folder, ignore_errors=True)
