"""An FMI 2.0 co-simulation FMU as the bench's plant, through fmpy: the second implementation of
plant_server.plant_model.PlantModel.

    desc = describe_fmu(path)                      # fmpy's model description, checked: co-simulation, this platform
    plant = FmuPlant(spec, sensors=..., parameters={}, strokes=...)   # spec: the profile's [plant] (exhil_lib/plant_spec.py)
    state = plant.reset(positions)                 # [plant.start] parameters set, initialised at t = 0
    state = plant.step(0.001, spools, loads)       # fmi2SetReal inputs, fmi2DoStep(t, dt), fmi2GetReal outputs

Everything the user got wrong is found before a run and said in one line naming the FMU and the
variable or the call (a BadValue: exit 2): a file that is not an FMU, FMI 1.0, model exchange only, no
binary for this platform, a mapped variable that does not exist, has the wrong causality or type or a
unit that does not match its role, an instantiation or initialisation that fails. During a run, a
DoStep that returns discard, error or fatal, or an output that is NaN or infinite, raises
PlantModelFailed (the FMU, the call's status, the simulated time, the FMU's last log message).

The period's path is three ctypes calls on buffers made once (fmi2SetReal, fmi2DoStep, fmi2GetReal),
through prototypes bound here to the FMU's own library (fmpy loads and instantiates it); `exhil bench
--profile` measures what the adapter adds to the FMU's own DoStep.
"""

from __future__ import annotations

import atexit
import ctypes
import math
import os
import shutil
import tempfile
import zipfile
from ctypes import POINTER, byref, c_double, c_int, c_size_t, c_uint, c_void_p
from pathlib import Path

import numpy as np

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import JOINTS
from exhil_lib.plant_spec import INPUT_ROLES, OUTPUT_ROLES, START_ROLES, UNIT_FACTORS, FmuPlantSpec
from plant_server.plant_model import PlantModel, PlantModelFailed, PlantState

STATUS = ("fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal", "fmi2Pending")
#: PlantState's layout as a flat vector (as plant_server.hydraulics' outputs): field -> first index
_LAYOUT = {"positions": 0, "velocities": 3, "joint_angles": 6, "cap_pressures": 9, "rod_pressures": 12,
           "spools": 15, "supply_pressure": 18, "pump_flow": 19, "relief_flow": 20, "pump_speed": 21,
           "payload": 22, "digging_force": 23}
_N_STATE = 24

_setReal = ctypes.CFUNCTYPE(c_int, c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double))
_getReal = ctypes.CFUNCTYPE(c_int, c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double))
_doStep = ctypes.CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_int)


def _status(code: int) -> str:
    return STATUS[code] if 0 <= code < len(STATUS) else f"status {code}"


# ---------------------------------------------------------------------------- reading an FMU
def describe_fmu(path, *, platform: bool = True):
    """fmpy's model description of the FMU at `path`, checked to be something the bench can step:
    FMI 2.0, co-simulation and (platform) a binary for this machine. Raises NotFound / BadValue."""
    import fmpy
    from fmpy import read_model_description, supported_platforms

    path = Path(path)
    name = path.name
    if not path.is_file():
        raise NotFound(f"FMU {path}: no such file")
    if not zipfile.is_zipfile(path):
        raise BadValue(f"FMU {name}: not an FMU (an FMU is a zip archive with a modelDescription.xml)")
    with zipfile.ZipFile(path) as zf:
        if "modelDescription.xml" not in zf.namelist():
            raise BadValue(f"FMU {name}: not an FMU (the zip archive has no modelDescription.xml)")
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # noqa: BLE001 - fmpy raises plain Exceptions on a malformed description
        raise BadValue(f"FMU {name}: its modelDescription.xml cannot be read: {' '.join(str(exc).split())}") from None
    if md.fmiVersion != "2.0":
        raise BadValue(f"FMU {name}: FMI {md.fmiVersion}; the bench steps FMI 2.0 co-simulation FMUs "
                       f"(docs/fmu.md, what is not supported)")
    if md.coSimulation is None:
        raise BadValue(f"FMU {name}: model exchange only; the bench needs a co-simulation FMU (one that "
                       f"brings its own solver): export it for co-simulation")
    if platform:
        have = supported_platforms(str(path))
        if fmpy.platform not in have:
            raise BadValue(f"FMU {name}: no binary for this platform ({fmpy.platform}); it has "
                           f"{', '.join(have) or 'none'}")
    return md


def variable_unit(v) -> str | None:
    """A variable's unit: its own, else its declared type's; None if it declares none."""
    unit = getattr(v, "unit", None)
    if unit is None and getattr(v, "declaredType", None) is not None:
        unit = getattr(v.declaredType, "unit", None)
    return unit


def check_unit(name: str, what: str, var, role: str, si_unit: str, spec: FmuPlantSpec) -> None:
    """The FMU variable's unit against its role's SI unit: equal, or converted by [plant.scale]."""
    unit = variable_unit(var)
    scale = spec.scale.get(role)
    if unit is None:
        return                        # no unit declared: taken as the role's (exhil fmu check says so)
    known = UNIT_FACTORS.get(unit)
    if known is None:
        if scale is None and unit != si_unit:
            raise BadValue(f"FMU {name}: {what} {var.name} is in {unit!r}, role {role} is in {si_unit}: give "
                           f"[plant.scale] \"{role}\" = (SI {si_unit} per {unit}) in the profile")
        return
    dim, factor = known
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

        def var(what: str, vname: str, causalities: tuple, real: bool = True):
            v = by_name.get(vname)
            if v is None:
                raise BadValue(f"FMU {name}: no variable {vname!r} ({what} in the profile's [plant])")
            if v.causality not in causalities:
                raise BadValue(f"FMU {name}: {vname} has causality {v.causality}; {what} needs "
                               f"{' or '.join(causalities)}")
            if real and v.type not in ("Real", "Float64"):
                raise BadValue(f"FMU {name}: {vname} is a {v.type}; {what} needs a Real")
            return v

        self.inputs = []              # (vr, index in [spool x3, load x3], SI -> FMU factor)
        for role, vname in spec.inputs.items():
            v = var(f"input {role}", vname, ("input",))
            check_unit(name, "input", v, role, INPUT_ROLES[role], spec)
            joint, _, kind = role.partition(".")
            self.inputs.append((v.valueReference, JOINTS.index(joint) + (3 if kind == "load" else 0),
                                1.0 / spec.factor(role)))
        self.outputs = []             # (vr, index in the state vector, FMU -> SI factor, variable name)
        for role, vname in spec.outputs.items():
            v = var(f"output {role}", vname, ("output",))
            si, field, i = OUTPUT_ROLES[role]
            check_unit(name, "output", v, role, si, spec)
            self.outputs.append((v.valueReference, _LAYOUT[field] + (i or 0), spec.factor(role), vname))
        self.start = []               # (vr, joint index, SI -> FMU factor)
        for role, vname in spec.start.items():
            v = var(f"start {role}", vname, ("parameter",))
            check_unit(name, "start parameter", v, role, START_ROLES[role], spec)
            self.start.append((v.valueReference, JOINTS.index(role.partition(".")[0]), 1.0 / spec.factor(role)))
        self.parameters = []          # (vr, type, value)
        for pname, value in {**spec.parameters, **(parameters or {})}.items():
            v = var(f"parameter {pname}", pname, ("parameter",), real=False)
            self.parameters.append((v.valueReference, v.type, _typed(name, v, value)))
        self.mapped_names = {vname for *_, vname in self.outputs}


def _typed(name: str, v, value):
    if v.type in ("Real", "Float64", "Float32"):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadValue(f"FMU {name}: parameter {v.name} is a Real; {value!r} is not a finite number")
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


def _extracted(path: Path) -> str:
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


# ---------------------------------------------------------------------------- the plant
class FmuPlant(PlantModel):
    """An FMI 2.0 co-simulation FMU behind the bench's sensor and valve nodes."""

    def __init__(self, spec: FmuPlantSpec, *, sensors, parameters: dict | None = None, strokes=None):
        from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
        import fmpy

        self.spec = spec
        self.name = spec.name
        self.description = f"FMU {spec.name}"
        self._sensors = sensors
        self.strokes = strokes
        self.md = describe_fmu(spec.fmu)
        self.map = Mapping(spec, self.md, parameters)
        self.can_vary_step = bool(self.md.coSimulation.canHandleVariableCommunicationStepSize)
        self.messages: list[str] = []        # the FMU's log messages of status warning or worse (the last few)

        def logger(component, instance, status, category, message):
            if status >= 1:
                text = message.decode("utf-8", "replace") if message else ""
                del self.messages[:-9]
                self.messages.append(f"{_status(status)}: {' '.join(text.split())}")

        self._callbacks = fmi2CallbackFunctions()
        self._logger = fmi2CallbackLoggerTYPE(logger)           # kept: C holds the pointer
        self._callbacks.logger = self._logger
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        try:
            from fmpy.logging import addLoggerProxy    # formats the FMU's printf-style messages in C
            addLoggerProxy(byref(self._callbacks))
        except (ImportError, OSError, AttributeError):
            pass
        unzipped = _extracted(spec.fmu)
        cs = self.md.coSimulation
        try:
            self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=unzipped, modelIdentifier=cs.modelIdentifier,
                                 instanceName="plant")
        except Exception as exc:  # noqa: BLE001 - fmpy: a library that does not load
            raise BadValue(f"FMU {self.name}: its library does not load: {' '.join(str(exc).split())}") from None
        self._instantiated = False
        self._initialised = False
        lib = self.fmu.dll
        self._c_set = _setReal(("fmi2SetReal", lib))
        self._c_get = _getReal(("fmi2GetReal", lib))
        self._c_step = _doStep(("fmi2DoStep", lib))
        self._c_reset = ctypes.CFUNCTYPE(c_int, c_void_p)(("fmi2Reset", lib))
        # the period's buffers, made once
        m = self.map
        n_in, n_out = len(m.inputs), len(m.outputs)
        self._in_vr = (c_uint * n_in)(*[vr for vr, _, _ in m.inputs])
        self._in_val = (c_double * max(n_in, 1))()
        self._in_src = [(k, src, f) for k, (_, src, f) in enumerate(m.inputs)]
        self._out_vr = (c_uint * n_out)(*[vr for vr, _, _, _ in m.outputs])
        self._out_val = (c_double * n_out)()
        self._out_np = np.ctypeslib.as_array(self._out_val)
        self._n_in, self._n_out = n_in, n_out
        self._dest = np.array([i for _, i, _, _ in m.outputs])
        self._scale = np.array([f for _, _, f, _ in m.outputs])
        self._unit_scale = bool(np.all(self._scale == 1.0))
        self._template = np.full(_N_STATE, math.nan)     # what the FMU does not give stays NaN
        self._u6 = [0.0] * 6
        self._dt = -1.0
        self._steps = 0
        self._time = 0.0
        self.state = None
        self._instantiate()

    @property
    def sensors(self):
        return self._sensors

    @property
    def time(self) -> float:
        return self._time

    # ---------------------------------------------------------------------------- set-up
    def _fail(self, call: str, code: int | None = None, exc: Exception | None = None) -> BadValue:
        said = f" returned {_status(code)}" if code is not None else (f" failed: {' '.join(str(exc).split())}"
                                                                       if exc is not None else " failed")
        last = f" ({self.messages[-1]})" if self.messages else ""
        return BadValue(f"FMU {self.name}: {call}{said}{last}")

    def _instantiate(self) -> None:
        try:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=False)
        except Exception as exc:  # noqa: BLE001 - fmpy raises a plain Exception when the FMU returns NULL
            raise self._fail("fmi2Instantiate", exc=exc) from None
        self._instantiated = True

    def _call(self, call: str, code) -> None:
        code = int(code) if code is not None else 0
        if code > 1:
            raise self._fail(call, code)

    def reset(self, positions) -> PlantState:
        """Initialised at t = 0 with [plant.parameters] and the [plant.start] parameters at `positions`
        (m), inputs at 0 (valves centred, no load): the state the FMU gives at t = 0."""
        from fmpy.fmi1 import FMICallException
        y = np.asarray(positions, dtype=float).reshape(3)
        fmu = self.fmu
        try:
            if self._initialised:
                code = self._c_reset(fmu.component)     # back to instantiated (FMI 2.0 5.1.3)
                if code > 1:                            # it cannot: a new instance
                    fmu.fmi2FreeInstance(fmu.component)
                    self._instantiated = False
                    self._instantiate()
                self._initialised = False
            fmu.setupExperiment(startTime=0.0)
            self._set_parameters(y)                     # parameters and inputs: before initialisation
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
        except FMICallException as exc:
            raise self._fail(exc.function, exc.status) from None
        self._initialised = True
        self._steps = 0
        self._time = 0.0
        self.state = self._read(0.0, "the initialisation")
        return self.state

    def _set_parameters(self, y: np.ndarray) -> None:
        fmu = self.fmu
        for vr, kind, value in self.map.parameters:
            if kind in ("Real", "Float64", "Float32"):
                fmu.setReal([vr], [value])
            elif kind == "Boolean":
                fmu.setBoolean([vr], [value])
            elif kind == "String":
                fmu.setString([vr], [value])
            else:
                fmu.setInteger([vr], [value])
        for vr, joint, f in self.map.start:
            fmu.setReal([vr], [float(y[joint]) * f])
        if self._n_in:
            for k in range(self._n_in):
                self._in_val[k] = 0.0
            self._call("fmi2SetReal (inputs)", self._c_set(fmu.component, self._in_vr, self._n_in, self._in_val))

    # ---------------------------------------------------------------------------- the period
    def step(self, dt: float, spool_commands, external_forces=None) -> PlantState:
        """fmi2SetReal the inputs, fmi2DoStep(t, dt), fmi2GetReal the outputs: one communication step."""
        if dt != self._dt:
            if self._dt > 0.0 and not self.can_vary_step:
                raise PlantModelFailed(f"FMU {self.name}: a step of {dt} s after steps of {self._dt} s, and its "
                                       f"canHandleVariableCommunicationStepSize is false", self._time)
            self._dt = dt
            self._t_base, self._steps = self._time, 0
        u = self._u6
        u[0], u[1], u[2] = spool_commands
        if external_forces is None:
            u[3] = u[4] = u[5] = 0.0
        else:
            u[3], u[4], u[5] = external_forces
        vals = self._in_val
        for k, src, f in self._in_src:
            vals[k] = u[src] * f
        c = self.fmu.component
        t = self._time
        code = self._c_set(c, self._in_vr, self._n_in, vals)
        if code > 1:
            raise self._step_failed("fmi2SetReal", code, t)
        code = self._c_step(c, t, dt, 1)
        if code > 1:
            raise self._step_failed("fmi2DoStep", code, t)
        self._steps += 1
        self._time = self._t_base + self._steps * dt       # as ExcavatorPlant: no drift from summing dt
        st = self._read(self._time, None)
        self.state = st
        return st

    def dostep_alone(self, dt: float, spool_commands, external_forces) -> tuple[int, int]:
        """The benchmark's baselines (exhil/fmu/cost.py): the FMU's own fmi2DoStep, ctypes call included,
        and its fmi2SetReal + fmi2GetReal calls (what the FMU itself takes to be told and asked: a Python
        FMU's getters, say), each timed alone; ns. The rest of `step` is the adapter's own work."""
        import time
        u = self._u6
        u[0], u[1], u[2] = spool_commands
        u[3], u[4], u[5] = external_forces
        for k, src, f in self._in_src:
            self._in_val[k] = u[src] * f
        c = self.fmu.component
        clock = time.perf_counter_ns
        t0 = clock()
        self._c_set(c, self._in_vr, self._n_in, self._in_val)
        t1 = clock()
        code = self._c_step(c, self._time, dt, 1)
        t2 = clock()
        self._c_get(c, self._out_vr, self._n_out, self._out_val)
        t3 = clock()
        if code > 1:
            raise self._step_failed("fmi2DoStep", code, self._time)
        self._time += dt
        return t2 - t1, (t1 - t0) + (t3 - t2)

    def _step_failed(self, call: str, code: int, t: float) -> PlantModelFailed:
        last = f" ({self.messages[-1]})" if self.messages else ""
        return PlantModelFailed(f"FMU {self.name}: {call} at t = {t:.6f} s (simulated) returned "
                                f"{_status(code)}{last}", t)

    def _read(self, t: float, where: str | None):
        code = self._c_get(self.fmu.component, self._out_vr, self._n_out, self._out_val)
        if code > 1:
            if where is not None:
                raise self._fail(f"fmi2GetReal after {where}", code)
            raise self._step_failed("fmi2GetReal", code, t)
        out = self._out_np
        if not math.isfinite(out.sum()):
            bad = [f"{name} = {v}" for (_, _, _, name), v in zip(self.map.outputs, out.tolist()) if not math.isfinite(v)]
            what = f"output {', '.join(bad)}, not a finite number"
            if where is not None:
                raise BadValue(f"FMU {self.name}: {what} after {where}")
            raise PlantModelFailed(f"FMU {self.name}: {what} at t = {t:.6f} s (simulated)", t)
        c = self._template.copy()
        c[self._dest] = out if self._unit_scale else out * self._scale
        return PlantState(t, c[0:3], c[3:6], c[6:9], c[9:12], c[12:15], c[15:18],
                          c.item(18), c.item(19), c.item(20), c.item(21), c.item(22), c.item(23))

    def close(self) -> None:
        fmu = getattr(self, "fmu", None)
        if fmu is None:
            return
        self.fmu = None
        try:
            if self._initialised:
                fmu.fmi2Terminate(fmu.component)
            if self._instantiated:
                fmu.fmi2FreeInstance(fmu.component)
        except Exception:  # noqa: BLE001 - an FMU that fails to terminate is freed all the same
            pass
        finally:
            try:
                fmu.freeLibrary()
            except Exception:  # noqa: BLE001
                pass

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
