"""An FMI 2.0 or 3.0 co-simulation FMU as the bench's plant, through fmpy: the second implementation of
plant_server.plant_model.PlantModel.

    desc = describe_fmu(path)                      # fmpy's model description, checked (plant_server/fmu_description.py)
    plant = FmuPlant(spec, sensors=..., parameters={}, strokes=...)   # spec: the profile's [plant] (exhil_lib/plant_spec.py)
    state = plant.reset(positions)                 # [plant.start] parameters set, initialised at t = 0
    state = plant.step(0.001, spools, loads)       # set the inputs, DoStep(t, dt), get the outputs

`FmuPlant(spec, ...)` gives the FMU's version's implementation: `Fmi2Plant` (fmi2SetReal, fmi2DoStep,
fmi2GetReal) or `Fmi3Plant` (fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64). FMI 1.0, model exchange and
scheduled execution are refused.

Everything the user got wrong is found before a run and said in one line naming the FMU and the
variable or the call (a BadValue: exit 2; the FMU's description and the mapping are checked in
plant_server/fmu_description.py, the calls here): a file that is not an FMU, FMI 1.0, model exchange or
scheduled execution only, no binary for this platform, a mapped variable that does not exist, has the
wrong causality or type or a unit that does not match its role, an instantiation or initialisation
that fails. During a run, a DoStep that returns discard, error or fatal, an FMI 3.0 DoStep that asks to
stop the simulation, asks for Event Mode or returns early where that was not allowed, or an output
that is NaN or infinite, raises PlantModelFailed (the FMU, the call's status, the simulated time, the
FMU's last log message). An FMI 3.0 FMU whose modelDescription says mightReturnEarlyFromDoStep may
return early: the period is then finished with more DoSteps from where it stopped.

The period's path is three ctypes calls on buffers made once, through prototypes bound here to the
FMU's own library (fmpy loads and instantiates it); `exhil benchmark --profile` measures what the adapter
adds to the FMU's own DoStep.
"""

from __future__ import annotations

import ctypes
import math
from ctypes import byref, c_bool, c_double, c_int, c_size_t, c_uint, c_uint32, c_void_p

import numpy as np

from exhil_lib.errors import BadValue
from exhil_lib.plant_spec import FmuPlantSpec
from plant_server.fmu_description import N_STATE, Mapping, describe_fmu, extracted
from plant_server.plant_model import PlantModel, PlantModelFailed, PlantState

STATUS = ("fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal", "fmi2Pending")
STATUS3 = ("fmi3OK", "fmi3Warning", "fmi3Discard", "fmi3Error", "fmi3Fatal")

# The arrays and flags are passed as addresses (ints, taken once from buffers that live as long as the
# plant): ctypes converts an int to void* faster than it checks an array or a pointer against POINTER(T)
_setReal = ctypes.CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p)
_getReal = ctypes.CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p)
_doStep = ctypes.CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_int)
# FMI 3.0: the typed calls take the number of values too; fmi3DoStep gives three flags and a time back
_setFloat64 = ctypes.CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p, c_size_t)
_getFloat64 = ctypes.CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t, c_void_p, c_size_t)
_doStep3 = ctypes.CFUNCTYPE(c_int, c_void_p, c_double, c_double, c_bool, c_void_p, c_void_p, c_void_p, c_void_p)
_reset = ctypes.CFUNCTYPE(c_int, c_void_p)


def _status(code: int, names: tuple = STATUS) -> str:
    return names[code] if 0 <= code < len(names) else f"status {code}"


# ---------------------------------------------------------------------------- the plant
class FmuPlant(PlantModel):
    """An FMI co-simulation FMU behind the bench's sensor and valve nodes. `FmuPlant(spec, ...)` gives
    the implementation for the FMU's version: Fmi2Plant or Fmi3Plant, which differ only in their calls."""

    fmi_version = 0
    #: the calls of the period and of set-up, by role (messages, `exhil fmu check`, `exhil benchmark`)
    calls: dict = {}
    STATUS: tuple = STATUS

    def __new__(cls, spec: FmuPlantSpec, **kw):
        if cls is FmuPlant:
            cls = Fmi3Plant if describe_fmu(spec.fmu).fmiVersion.startswith("3.") else Fmi2Plant
        return super().__new__(cls)

    def __init__(self, spec: FmuPlantSpec, *, sensors, parameters: dict | None = None, strokes=None):
        self.fmu = None
        self.spec = spec
        self.name = spec.name
        self.description = f"FMU {spec.name}"
        self._sensors = sensors
        self.strokes = strokes
        self.md = describe_fmu(spec.fmu)
        self.map = Mapping(spec, self.md, parameters)
        self.can_vary_step = bool(self.md.coSimulation.canHandleVariableCommunicationStepSize)
        self.messages: list[str] = []        # the FMU's log messages of status warning or worse (the last few)
        self._instantiated = False
        self._initialised = False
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
        self._in_vr_at, self._in_val_at = ctypes.addressof(self._in_vr), ctypes.addressof(self._in_val)
        self._out_vr_at, self._out_val_at = ctypes.addressof(self._out_vr), ctypes.addressof(self._out_val)
        self._dest = np.array([i for _, i, _, _ in m.outputs])
        self._scale = np.array([f for _, _, f, _ in m.outputs])
        self._unit_scale = bool(np.all(self._scale == 1.0))
        self._template = np.full(N_STATE, math.nan)     # what the FMU does not give stays NaN
        self._u6 = [0.0] * 6
        self._dt = -1.0
        self._t_base = 0.0
        self._steps = 0
        self._time = 0.0
        self.state = None
        self._load(extracted(spec.fmu))
        self._instantiate()

    @property
    def sensors(self):
        return self._sensors

    @property
    def time(self) -> float:
        return self._time

    # ---------------------------------------------------------------------------- what each version does
    def _load(self, unzipped: str) -> None:
        """fmpy's slave on the extracted FMU, the logger, the period's prototypes bound to its library."""
        raise NotImplementedError

    def _instantiate(self) -> None:
        raise NotImplementedError

    def _initialise(self) -> None:
        """From instantiated (parameters and start values set) to stepping at t = 0."""
        raise NotImplementedError

    def _set_floats(self, vr, n: int, values) -> int:
        raise NotImplementedError

    def _get_floats(self, vr, n: int, values) -> int:
        raise NotImplementedError

    def _free_instance(self) -> None:
        raise NotImplementedError

    # ---------------------------------------------------------------------------- set-up
    def _log(self, status: int, message) -> None:
        """The FMU's log: messages of status warning or worse kept (the last ten), to quote on failure."""
        if status >= 1:
            text = message.decode("utf-8", "replace") if message else ""
            del self.messages[:-9]
            self.messages.append(f"{_status(status, self.STATUS)}: {' '.join(text.split())}")

    def _fail(self, call: str, code: int | None = None, exc: Exception | None = None) -> BadValue:
        said = (f" returned {_status(code, self.STATUS)}" if code is not None else
                (f" failed: {' '.join(str(exc).split())}" if exc is not None else " failed"))
        last = f" ({self.messages[-1]})" if self.messages else ""
        return BadValue(f"FMU {self.name}: {call}{said}{last}")

    def _call(self, call: str, code) -> None:
        code = int(code) if code is not None else 0
        if code > 1:
            raise self._fail(call, code)

    def _new_library_error(self, exc: Exception) -> BadValue:
        return BadValue(f"FMU {self.name}: its library does not load: {' '.join(str(exc).split())}")

    def reset(self, positions) -> PlantState:
        """Initialised at t = 0 with [plant.parameters] and the [plant.start] parameters at `positions`
        (m), inputs at 0 (valves centred, no load): the state the FMU gives at t = 0."""
        from fmpy.fmi1 import FMICallException
        y = np.asarray(positions, dtype=float).reshape(3)
        try:
            if self._initialised:
                code = self._c_reset(self.fmu.component)    # back to instantiated (FMI 2.0 5.1.3, FMI 3.0 fmi3Reset)
                if code > 1:                                # it cannot: a new instance
                    self._free_instance()
                    self._instantiated = False
                    self._instantiate()
                self._initialised = False
            self._set_parameters(y)                     # parameters and inputs: before initialisation
            self._initialise()
        except FMICallException as exc:
            raise self._fail(exc.function, exc.status) from None
        self._initialised = True
        self._steps = 0
        self._time = 0.0
        self._t_base = 0.0
        self._dt = -1.0
        self.state = self._read(0.0, "the initialisation")
        return self.state

    def _set_parameters(self, y: np.ndarray) -> None:
        for vr, kind, value in self.map.parameters:
            setter = self._setters.get(kind)
            if setter is None:
                raise BadValue(f"FMU {self.name}: a parameter of type {kind} cannot be set from [plant.parameters]")
            setter([vr], [value])
        if self.map.start:
            vrs = (c_uint * len(self.map.start))(*[vr for vr, _, _ in self.map.start])
            vals = (c_double * len(self.map.start))(*[float(y[j]) * f for _, j, f in self.map.start])
            self._call(f"{self.calls['set']} (the start parameters)", self._set_floats(vrs, len(vrs), vals))
        if self._n_in:
            for k in range(self._n_in):
                self._in_val[k] = 0.0
            self._call(f"{self.calls['set']} (inputs)", self._set_floats(self._in_vr, self._n_in, self._in_val))

    def _new_step_size(self, dt: float) -> None:
        if self._dt > 0.0 and not self.can_vary_step:
            raise PlantModelFailed(f"FMU {self.name}: a step of {dt} s after steps of {self._dt} s, and its "
                                   f"canHandleVariableCommunicationStepSize is false", self._time)
        self._dt = dt
        self._t_base, self._steps = self._time, 0

    def _stage_inputs(self, spool_commands, external_forces) -> None:
        u = self._u6
        u[0], u[1], u[2] = spool_commands
        if external_forces is None:
            u[3] = u[4] = u[5] = 0.0
        else:
            u[3], u[4], u[5] = external_forces
        vals = self._in_val
        for k, src, f in self._in_src:
            vals[k] = u[src] * f

    def _step_failed(self, call: str, code: int, t: float) -> PlantModelFailed:
        last = f" ({self.messages[-1]})" if self.messages else ""
        return PlantModelFailed(f"FMU {self.name}: {call} at t = {t:.6f} s (simulated) returned "
                                f"{_status(code, self.STATUS)}{last}", t)

    def _read(self, t: float, where: str):
        """The outputs got after set-up (`where`: what they follow), as a PlantState."""
        code = self._get_floats(self._out_vr, self._n_out, self._out_val)
        if code > 1:
            raise self._fail(f"{self.calls['get']} after {where}", code)
        return self._outputs(t, where)

    def _outputs(self, t: float, where: str | None) -> PlantState:
        """The output buffer as a PlantState (SI, NaN where not given); a NaN or infinite output fails:
        a BadValue after set-up (`where`), PlantModelFailed during the run."""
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
        try:
            if self._initialised:
                self._terminate()
            if self._instantiated:
                self._free_instance()
        except Exception:  # noqa: BLE001 - an FMU that fails to terminate is freed all the same
            pass
        finally:
            self.fmu = None
            try:
                fmu.freeLibrary()
            except Exception:  # noqa: BLE001
                pass

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


class Fmi2Plant(FmuPlant):
    """An FMI 2.0 co-simulation FMU: fmi2SetReal, fmi2DoStep, fmi2GetReal each period."""

    fmi_version = 2
    calls = {"set": "fmi2SetReal", "get": "fmi2GetReal", "dostep": "fmi2DoStep", "instantiate": "fmi2Instantiate"}

    def _load(self, unzipped: str) -> None:
        from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
        import fmpy

        def logger(component, instance, status, category, message):
            self._log(status, message)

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
        cs = self.md.coSimulation
        try:
            self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=unzipped, modelIdentifier=cs.modelIdentifier,
                                 instanceName="plant")
        except Exception as exc:  # noqa: BLE001 - fmpy: a library that does not load
            raise self._new_library_error(exc) from None
        lib = self.fmu.dll
        self._c_set = _setReal(("fmi2SetReal", lib))
        self._c_get = _getReal(("fmi2GetReal", lib))
        self._c_step = _doStep(("fmi2DoStep", lib))
        self._c_reset = _reset(("fmi2Reset", lib))
        f = self.fmu
        self._setters = {"Real": f.setReal, "Integer": f.setInteger, "Enumeration": f.setInteger,
                         "Boolean": f.setBoolean, "String": f.setString}

    def _instantiate(self) -> None:
        try:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=False)
        except Exception as exc:  # noqa: BLE001 - fmpy raises a plain Exception when the FMU returns NULL
            raise self._fail("fmi2Instantiate", exc=exc) from None
        self._instantiated = True

    def _set_parameters(self, y: np.ndarray) -> None:
        self.fmu.setupExperiment(startTime=0.0)
        super()._set_parameters(y)

    def _initialise(self) -> None:
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def _set_floats(self, vr, n: int, values) -> int:
        return self._c_set(self.fmu.component, ctypes.addressof(vr), n, ctypes.addressof(values))

    def _get_floats(self, vr, n: int, values) -> int:
        return self._c_get(self.fmu.component, ctypes.addressof(vr), n, ctypes.addressof(values))

    def _terminate(self) -> None:
        self.fmu.fmi2Terminate(self.fmu.component)

    def _free_instance(self) -> None:
        self.fmu.fmi2FreeInstance(self.fmu.component)

    # ---------------------------------------------------------------------------- the period
    def step(self, dt: float, spool_commands, external_forces=None) -> PlantState:
        """fmi2SetReal the inputs, fmi2DoStep(t, dt), fmi2GetReal the outputs: one communication step."""
        if dt != self._dt:
            self._new_step_size(dt)
        self._stage_inputs(spool_commands, external_forces)
        c = self.fmu.component
        t = self._time
        code = self._c_set(c, self._in_vr_at, self._n_in, self._in_val_at)
        if code > 1:
            raise self._step_failed("fmi2SetReal", code, t)
        code = self._c_step(c, t, dt, 1)
        if code > 1:
            raise self._step_failed("fmi2DoStep", code, t)
        self._steps += 1
        self._time = t = self._t_base + self._steps * dt      # as ExcavatorPlant: no drift from summing dt
        code = self._c_get(c, self._out_vr_at, self._n_out, self._out_val_at)
        if code > 1:
            raise self._step_failed("fmi2GetReal", code, t)
        st = self._outputs(t, None)
        self.state = st
        return st

    def dostep_alone(self, dt: float, spool_commands, external_forces) -> tuple[int, int]:
        """The benchmark's baselines (exhil/fmu/cost.py): the FMU's own fmi2DoStep, ctypes call included,
        and its fmi2SetReal + fmi2GetReal calls (what the FMU itself takes to be told and asked: a Python
        FMU's getters, say), each timed alone; ns. The rest of `step` is the adapter's own work."""
        import time
        self._stage_inputs(spool_commands, external_forces)
        c = self.fmu.component
        clock = time.perf_counter_ns
        t0 = clock()
        self._c_set(c, self._in_vr_at, self._n_in, self._in_val_at)
        t1 = clock()
        code = self._c_step(c, self._time, dt, 1)
        t2 = clock()
        self._c_get(c, self._out_vr_at, self._n_out, self._out_val_at)
        t3 = clock()
        if code > 1:
            raise self._step_failed("fmi2DoStep", code, self._time)
        self._time += dt
        return t2 - t1, (t1 - t0) + (t3 - t2)


class Fmi3Plant(FmuPlant):
    """An FMI 3.0 co-simulation FMU: fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64 each period.

    It is instantiated without Event Mode (eventModeUsed false: the bench has no events to give it) and
    with early returns allowed only where its modelDescription says mightReturnEarlyFromDoStep. Its log
    is on (FMI 3.0 gives no message at all otherwise), restricted to the logStatus* categories where it
    declares them. fmi3DoStep's flags are three bytes of one word, read as one: the period pays one
    attribute read for them; what they say is looked at only when one is set."""

    fmi_version = 3
    STATUS = STATUS3
    calls = {"set": "fmi3SetFloat64", "get": "fmi3GetFloat64", "dostep": "fmi3DoStep",
             "instantiate": "fmi3InstantiateCoSimulation"}
    #: early returns in a row the bench follows within one period before it calls the FMU stuck
    MAX_EARLY_RETURNS = 1000

    def _load(self, unzipped: str) -> None:
        from fmpy.fmi3 import FMU3Slave
        cs = self.md.coSimulation
        self.early_return_allowed = bool(cs.mightReturnEarlyFromDoStep)
        self.early_returns = 0               # how many times it returned early (each finished by the bench)
        try:
            self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=unzipped, modelIdentifier=cs.modelIdentifier,
                                 instanceName="plant")
        except Exception as exc:  # noqa: BLE001 - fmpy: a library that does not load
            raise self._new_library_error(exc) from None
        lib = self.fmu.dll
        self._c_set = _setFloat64(("fmi3SetFloat64", lib))
        self._c_get = _getFloat64(("fmi3GetFloat64", lib))
        self._c_step = _doStep3(("fmi3DoStep", lib))
        self._c_reset = _reset(("fmi3Reset", lib))
        # eventHandlingNeeded, terminateSimulation, earlyReturn: bytes 0-2 of one 32-bit word
        self._flags = (c_bool * 4)()
        self._flag_word = c_uint32.from_buffer(self._flags)
        base = ctypes.addressof(self._flags)
        self._p_event, self._p_terminate, self._p_early = base, base + 1, base + 2
        self._last_time = c_double()
        self._p_last = ctypes.addressof(self._last_time)
        f = self.fmu
        self._setters = {"Float64": f.setFloat64, "Float32": f.setFloat32, "Int8": f.setInt8, "UInt8": f.setUInt8,
                         "Int16": f.setInt16, "UInt16": f.setUInt16, "Int32": f.setInt32, "UInt32": f.setUInt32,
                         "Int64": f.setInt64, "UInt64": f.setUInt64, "Enumeration": f.setInt64,
                         "Boolean": f.setBoolean, "String": f.setString}

    def _instantiate(self) -> None:
        try:
            self.fmu.instantiate(visible=False, loggingOn=True, eventModeUsed=False,
                                 earlyReturnAllowed=self.early_return_allowed,
                                 logMessage=lambda env, status, category, message: self._log(status, message))
        except Exception as exc:  # noqa: BLE001 - fmpy raises a plain Exception when the FMU returns NULL
            raise self._fail("fmi3InstantiateCoSimulation", exc=exc) from None
        self._instantiated = True
        wanted = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal")
        categories = [c.name for c in self.md.logCategories if c.name in wanted]
        if categories:                       # its errors, not its debug messages, through Python
            try:
                self.fmu.setDebugLogging(True, categories)
            except Exception:  # noqa: BLE001 - an FMU that cannot narrow its log keeps its default set
                pass

    def _initialise(self) -> None:
        self.fmu.enterInitializationMode(startTime=0.0)
        self.fmu.exitInitializationMode()     # eventModeUsed false: straight into Step Mode

    def _set_floats(self, vr, n: int, values) -> int:
        return self._c_set(self.fmu.component, ctypes.addressof(vr), n, ctypes.addressof(values), n)

    def _get_floats(self, vr, n: int, values) -> int:
        return self._c_get(self.fmu.component, ctypes.addressof(vr), n, ctypes.addressof(values), n)

    def _terminate(self) -> None:
        self.fmu.fmi3Terminate(self.fmu.component)

    def _free_instance(self) -> None:
        self.fmu.fmi3FreeInstance(self.fmu.component)

    # ---------------------------------------------------------------------------- the period
    def step(self, dt: float, spool_commands, external_forces=None) -> PlantState:
        """fmi3SetFloat64 the inputs, fmi3DoStep(t, dt), fmi3GetFloat64 the outputs: one communication step."""
        if dt != self._dt:
            self._new_step_size(dt)
        self._stage_inputs(spool_commands, external_forces)
        c = self.fmu.component
        t = self._time
        n = self._n_in
        code = self._c_set(c, self._in_vr_at, n, self._in_val_at, n)
        if code > 1:
            raise self._step_failed("fmi3SetFloat64", code, t)
        code = self._c_step(c, t, dt, True, self._p_event, self._p_terminate, self._p_early, self._p_last)
        if code > 1:
            raise self._step_failed("fmi3DoStep", code, t)
        if self._flag_word.value:
            self._flagged(c, t, t + dt)
        self._steps += 1
        self._time = t = self._t_base + self._steps * dt      # as ExcavatorPlant: no drift from summing dt
        n = self._n_out
        code = self._c_get(c, self._out_vr_at, n, self._out_val_at, n)
        if code > 1:
            raise self._step_failed("fmi3GetFloat64", code, t)
        st = self._outputs(t, None)
        self.state = st
        return st

    def _flagged(self, c, t: float, t_end: float) -> None:
        """fmi3DoStep from t set a flag. terminateSimulation: the FMU asks to stop, so the plant fails;
        eventHandlingNeeded: the standard forbids it without Event Mode, so it fails too; earlyReturn
        where allowed: the period is finished by DoSteps from its lastSuccessfulTime to t_end."""
        for _ in range(self.MAX_EARLY_RETURNS):
            event, terminate, early = self._flags[0], self._flags[1], self._flags[2]
            self._flag_word.value = 0
            reached = self._last_time.value
            last = f" ({self.messages[-1]})" if self.messages else ""
            at = f"fmi3DoStep at t = {t:.6f} s (simulated)"
            if terminate:
                raise PlantModelFailed(f"FMU {self.name}: {at} asked to stop the simulation "
                                       f"(terminateSimulation){last}", t)
            if event:
                raise PlantModelFailed(f"FMU {self.name}: {at} asked for event handling (eventHandlingNeeded), "
                                       f"which it must not without Event Mode (the bench instantiates it with "
                                       f"eventModeUsed = false){last}", t)
            if not early:
                return
            if not self.early_return_allowed:
                raise PlantModelFailed(f"FMU {self.name}: {at} returned early, at t = {reached:.6f} s, which the "
                                       f"bench did not allow (its modelDescription does not say "
                                       f"mightReturnEarlyFromDoStep){last}", t)
            if not t <= reached <= t_end:
                raise PlantModelFailed(f"FMU {self.name}: {at} returned early at t = {reached!r} s, outside its "
                                       f"step [{t!r}, {t_end!r}] s", t)
            self.early_returns += 1
            rest = t_end - reached
            if rest <= 1e-9 * (t_end - t):
                return                       # (an early return at the end of the step: the step is done)
            t = reached
            code = self._c_step(c, t, rest, True, self._p_event, self._p_terminate, self._p_early, self._p_last)
            if code > 1:
                raise self._step_failed("fmi3DoStep (the rest of the period, after an early return)", code, t)
            if not self._flag_word.value:
                return
        raise PlantModelFailed(f"FMU {self.name}: fmi3DoStep returned early {self.MAX_EARLY_RETURNS} times in one "
                               f"period, at t = {t:.6f} s (simulated): it does not advance", t)

    def dostep_alone(self, dt: float, spool_commands, external_forces) -> tuple[int, int]:
        """The benchmark's baselines (exhil/fmu/cost.py): the FMU's own fmi3DoStep, ctypes call included,
        and its fmi3SetFloat64 + fmi3GetFloat64 calls, each timed alone; ns."""
        import time
        self._stage_inputs(spool_commands, external_forces)
        c = self.fmu.component
        n_in, n_out = self._n_in, self._n_out
        clock = time.perf_counter_ns
        t0 = clock()
        self._c_set(c, self._in_vr_at, n_in, self._in_val_at, n_in)
        t1 = clock()
        code = self._c_step(c, self._time, dt, True, self._p_event, self._p_terminate, self._p_early, self._p_last)
        t2 = clock()
        self._c_get(c, self._out_vr_at, n_out, self._out_val_at, n_out)
        t3 = clock()
        if code > 1:
            raise self._step_failed("fmi3DoStep", code, self._time)
        if self._flag_word.value:
            self._flagged(c, self._time, self._time + dt)
        self._time += dt
        return t2 - t1, (t1 - t0) + (t3 - t2)
