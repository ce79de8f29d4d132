"""The bus-free simulation's tick as compiled functions, and its whole loop as one compiled call.

The tick is the one exhil/running/sim.py describes, in the same order, with the same parts' own kernels
over the parts' own arrays (each part's `kernel_state`): the sensor model (plant_server/sensor_model.py),
the E2E counter check (dbc/e2e.py), the supervisor (gateway/supervisor.py), the drive chain
(gateway/drive.py), the control law (its `kernel_update` / `kernel_reset`), the plant's period
(plant_server/model.py `plant_kernel_step`), the loads (exhil_lib/scenario.py `loads_at`) and the bus's
quantisation (dbc/quantise.py). Nothing here is a rule of its own: a node and the simulation compute
each rule with the same function.

    sense(sim, ..., k)                         # plant tick k: the sensors' frames reach the gateway
    plant_inputs(sim, clock, positions, k)     # the loads of the gateway's cycle, the true positions
    driving = gateway_update(law_update, law_reset, sup, drive, ...)   # gateway tick k, the node's own
                                               # compiled update (gateway/tick.py): supervise, drive, law
    gateway_after(sim, sup, drive, clock, k, driving)   # the command as the plant takes it, the record,
                                               # the status frame's cycle time
    run(law, sim, ..., plant)                  # the whole loop, the built-in plant stepped in it

A plant without compiled kernels (an FMU) steps between `plant_inputs` and the gateway's tick from Python,
once a period, and the law through its Python methods: the tick is then
    action = gateway_begin(sim, sup, drive, k) # supervise, the drive's decision
    (the law's Python reset on action 1, update on 1 and 2)
    gateway_finish(sim, ..., k, action)        # drive_finish, then gateway_after (exhil/running/sim.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_stale_caches
from dbc.e2e import sequence_check
from dbc.quantise import quantise
from exhil_lib.scenario import loads_at
from gateway.drive import drive_finish
from gateway.drive_state import (DF_REPORTED_CYCLE_TIME, DI_INDEX, DI_NONFINITE, DI_PHASE, DV_COMMAND,
                                 DV_REFERENCE, SI_PHASE)
from gateway.drive_state import DV_ERROR  # noqa: F401 - sim.py reads it here
from gateway.sequencer import PH_CYCLE, PH_DONE
from gateway.tick import gateway_decide, gateway_update
from gateway.supervisor import (supervisor_fault_code, supervisor_nonfinite_output, supervisor_on_position_value,
                                supervisor_position_counter_ok)
from gateway.controllers.afsmc import afsmc_reset, afsmc_update
from gateway.controllers.fo_astsmc import fo_astsmc_reset, fo_astsmc_update
from gateway.controllers.pid import pid_reset, pid_update
from gateway.controllers.tsmc import tsmc_reset, tsmc_update
from plant_server.cycle_clock import CLOCK_OFFSET, cycle_clock_on_status
from plant_server.model import plant_kernel_step
from plant_server.sensor_model import sensor_readings


def _kernel_modules() -> list[str]:
    """The files of every kernel the loop inlines: the modules imported here, the drive chain's and the
    laws' (each law's kernels are compiled into the loop's specialisation for it)."""
    names = ("dbc.e2e", "dbc.quantise", "exhil_lib.scenario", "plant_server.cycle_clock", "plant_server.hydraulics",
             "plant_server.model", "plant_server.sensor_model")
    files = [sys.modules[n].__file__ for n in names]
    gateway = Path(sys.modules["gateway.drive"].__file__).parent
    return files + [str(p) for p in (*gateway.glob("*.py"), *(gateway / "controllers").glob("*.py"))]


# numba keys each cache on its own file: the loop's, compiled with the kernels of other modules inlined, is
# dropped when one of them is newer (exhil_lib/jit_cache.py)
forget_stale_caches(__file__, *_kernel_modules())

DS_INTS, DS_FLOATS, DS_VECTORS = 0, 1, 2      # the drive chain's state (gateway/drive_state.py)
PLANT_OUT = 4                                 # the plant's outputs in ExcavatorPlant.kernel_state
# what gateway_tick returns
TICK_NEUTRAL, TICK_DRIVING, TICK_FAULT, TICK_DONE = 0, 1, 2, 3
# sim.ints
I_NO_FRAMES_BEFORE, I_STATUS_EVERY, I_ROWS, I_LAST_TICK, I_TICKS, I_FAILED = range(6)
# sim.floats
F_PERIOD, F_CLOCK_OFFSET, F_CLOCK_LAST = range(3)
# sim's arrays
(S_INTS, S_FLOATS, S_Q_POS, S_Q_CMD, S_Q_CYCLE_TIME, S_CAL, S_HAS_COUNTER, S_LOADS, S_COUNTERS, S_MEASURED,
 S_MEASURED_TIME, S_APPLIED, S_LOAD, S_TRUE, S_OUT_SENSOR, S_OUT_VALUE, S_OUT_LOST, S_REC, S_TICK_POSITION) = range(19)
R_REF, R_POS, R_CMD, R_TRUE, R_LOAD = range(5)
# calibration's columns (exhil_lib/profile.py Calibration: position = sign scale (raw - offset))
C_SIGN, C_SCALE, C_OFFSET = range(3)


def make_sim(n_rows: int, period: float, no_frames_before: int, status_every: int, last_tick: int,
             q_pos: np.ndarray, q_cmd: np.ndarray, q_cycle_time: np.ndarray, calibration: np.ndarray,
             has_counter: np.ndarray, loads: np.ndarray, frames_capacity: int) -> tuple:
    """The simulation's own arrays: its constants, the frames of a tick, what the gateway measured, the
    command applied, the cycle clock, the recording."""
    ints = np.array([no_frames_before, status_every, 0, last_tick, 0, 0], dtype=np.int64)
    floats = np.array([period, np.nan, 0.0])
    rec = np.zeros((5, n_rows, 3))                    # reference, position, command, true position, load
    return (ints, floats, q_pos, q_cmd, q_cycle_time, calibration, has_counter, loads,
            np.zeros(3, dtype=np.int64),              # each sensor frame's E2E counter, lost or not
            np.full(3, np.nan), np.full(3, -np.inf),  # the positions measured, when each arrived
            np.zeros(3), np.zeros(3), np.zeros(3),    # the command applied, the loads, the true positions
            np.zeros(frames_capacity, dtype=np.int64), np.zeros(frames_capacity),
            np.zeros(frames_capacity, dtype=np.bool_),
            rec, np.full(3, np.nan))                  # the positions this gateway tick worked on


@njit(cache=True, nogil=True, inline="always")
def sense(sim, sensors, rng, counter_checks, sup, plant_positions, k):
    """Plant tick k: the sensors sample the plant's positions, and the frames that reach the gateway in
    this tick are judged as the gateway's inputs judge them (the E2E counter, then the value), quantised
    as the DBC carries them and calibrated as the gateway reads them (exhil/running/sim.py)."""
    ints, floats = sim[S_INTS], sim[S_FLOATS]
    t = k * floats[F_PERIOD]
    counters, measured, measured_time = sim[S_COUNTERS], sim[S_MEASURED], sim[S_MEASURED_TIME]
    cal, q_pos, has_counter = sim[S_CAL], sim[S_Q_POS], sim[S_HAS_COUNTER]
    out_sensor, out_value, out_lost = sim[S_OUT_SENSOR], sim[S_OUT_VALUE], sim[S_OUT_LOST]
    n = sensor_readings(sensors, rng, plant_positions, out_sensor, out_value, out_lost)
    for r in range(n):
        i = out_sensor[r]
        counter = counters[i]
        counters[i] = (counter + 1) % 16
        if out_lost[r] or k < ints[I_NO_FRAMES_BEFORE]:
            continue
        if has_counter[i] and not supervisor_position_counter_ok(
                sup, i, sequence_check(counter_checks[i], counter, t), counter, t):
            continue
        # the signal the sensor sends (Calibration.to_signal), as the DBC carries it, read back (to_position)
        gain, offset = cal[i, C_SIGN] * cal[i, C_SCALE], cal[i, C_OFFSET]
        measured[i] = gain * (quantise(q_pos[i], out_value[r] / gain + offset) - offset)
        measured_time[i] = t
        supervisor_on_position_value(sup, i, measured[i], 0, t)


@njit(cache=True, nogil=True, inline="always")
def plant_inputs(sim, clock, plant_positions, k):
    """What plant tick k integrates with besides the command: the loads of the gateway's cycle as the plant
    learnt its clock from the status frames (zero before the first), and the true positions it started at."""
    t = k * sim[S_FLOATS][F_PERIOD]
    load, true = sim[S_LOAD], sim[S_TRUE]
    for i in range(3):
        true[i] = plant_positions[i]
    offset = clock[CLOCK_OFFSET]
    if offset == offset:
        loads_at(sim[S_LOADS], t - offset, load)
    else:
        load[0] = load[1] = load[2] = 0.0


@njit(cache=True, nogil=True, inline="always")
def gateway_begin(sim, sup, drive, k):
    """Gateway tick k up to the law (the ECU enables the valves throughout): supervise, then the drive's
    decision: 0 neutral, 1 driving begins (the law is reset with the error), 2 driving continues; the
    error is the drive's (drive_state DV_ERROR)."""
    return gateway_decide(sup, drive, k * sim[S_FLOATS][F_PERIOD], sim[S_MEASURED], sim[S_MEASURED_TIME],
                          sim[S_TICK_POSITION], 0.0, True, False, 0)


@njit(cache=True, nogil=True, inline="always")
def gateway_finish(sim, sup, drive, feedback, clock, k, action):
    """Gateway tick k after the law (its output `feedback`, when `action` drove): the command
    (drive_finish), then `gateway_after`."""
    driving = False
    if action != 0:
        driving = drive_finish(drive, feedback)
    return gateway_after(sim, sup, drive, clock, k, driving)


@njit(cache=True, nogil=True, inline="always")
def gateway_after(sim, sup, drive, clock, k, driving):
    """Gateway tick k once its command is made (`driving`: the valves follow it): what the plant takes from
    it: the command as the DBC carries it (neutral when not driving), the status frame's cycle time heard at
    the plant's next tick. A command that was not finite (drive_state DI_NONFINITE) is the supervisor's
    fault. Returns TICK_FAULT (a fault latched: the run ends), TICK_NEUTRAL or TICK_DRIVING; a driving tick
    of the cycle is recorded at its row."""
    ints, floats = sim[S_INTS], sim[S_FLOATS]
    T = floats[F_PERIOD]
    applied = sim[S_APPLIED]
    di, dv = drive[DS_INTS], drive[DS_VECTORS]
    if di[DI_NONFINITE]:
        di[DI_NONFINITE] = 0
        supervisor_nonfinite_output(sup, k * T)
    if supervisor_fault_code(sup) != 0:
        return TICK_FAULT
    if not driving:
        applied[0] = applied[1] = applied[2] = 0.0
        return TICK_NEUTRAL
    command, positions = dv[DV_COMMAND], sim[S_TICK_POSITION]
    q_cmd = sim[S_Q_CMD]
    for j in range(3):
        applied[j] = quantise(q_cmd[j], command[j])
    if di[DI_PHASE] == PH_CYCLE:
        row = di[DI_INDEX]
        rec = sim[S_REC]
        reference, true, load = dv[DV_REFERENCE], sim[S_TRUE], sim[S_LOAD]
        for j in range(3):
            rec[R_REF, row, j] = reference[j]
            rec[R_POS, row, j] = positions[j]
            rec[R_CMD, row, j] = command[j]
            rec[R_TRUE, row, j] = true[j]
            rec[R_LOAD, row, j] = load[j]
        ints[I_ROWS] = row + 1
    every = ints[I_STATUS_EVERY]
    if every and k % every == 0:      # the status frame, heard at the plant's next tick
        cycle_clock_on_status(clock, quantise(sim[S_Q_CYCLE_TIME], drive[DS_FLOATS][DF_REPORTED_CYCLE_TIME]),
                              (k + 1) * T)
    return TICK_DRIVING


def _loop(law_update, law_reset, sim, sensors, rng, counter_checks, sup, drive, law_state, feedback, clock, plant):
    """The whole loop with the built-in plant (plant_kernel_step over `plant`, ExcavatorPlant.compiled_step(T))
    and the law's kernels: until the cycle is done or a fault ends it. Returns the ticks run; -1: no whole
    cycle by the last tick (a sensor's first frame came too late, or never)."""
    ints, T = sim[S_INTS], sim[S_FLOATS][F_PERIOD]
    plant_positions = plant[PLANT_OUT][0:3]
    di = drive[DS_INTS]
    measured, measured_time, tick_positions = sim[S_MEASURED], sim[S_MEASURED_TIME], sim[S_TICK_POSITION]
    k = -1
    while di[SI_PHASE] != PH_DONE:
        k += 1
        if k > ints[I_LAST_TICK]:
            return -1
        sense(sim, sensors, rng, counter_checks, sup, plant_positions, k)
        plant_inputs(sim, clock, plant_positions, k)
        plant_kernel_step(plant, sim[S_APPLIED], sim[S_LOAD])
        # gateway tick k, as the node's (gateway/tick.py; the ECU enables the valves throughout)
        driving = gateway_update(law_update, law_reset, sup, drive, law_state, feedback, k * T, measured,
                                 measured_time, tick_positions, 0.0, True, False, 0)
        if gateway_after(sim, sup, drive, clock, k, driving) == TICK_FAULT:
            break
    return k + 1


# numba cannot cache a compiled function that takes another as an argument (its cache index pickles the
# argument's function by value, and never finds it again): each shipped law gets a loop of its own, its
# kernels compiled in as constants and cached; a plug-in law's loop is compiled in each process
_inlined_loop = njit(nogil=True, inline="always")(_loop)
_plug_in_loop = njit(nogil=True)(_loop)


@njit(cache=True, nogil=True)
def _run_fo_astsmc(sim, sensors, rng, counter_checks, sup, drive, law_state, feedback, clock, plant):
    return _inlined_loop(fo_astsmc_update, fo_astsmc_reset, sim, sensors, rng, counter_checks, sup, drive, law_state,
                         feedback, clock, plant)


@njit(cache=True, nogil=True)
def _run_pid(sim, sensors, rng, counter_checks, sup, drive, law_state, feedback, clock, plant):
    return _inlined_loop(pid_update, pid_reset, sim, sensors, rng, counter_checks, sup, drive, law_state, feedback,
                         clock, plant)


@njit(cache=True, nogil=True)
def _run_tsmc(sim, sensors, rng, counter_checks, sup, drive, law_state, feedback, clock, plant):
    return _inlined_loop(tsmc_update, tsmc_reset, sim, sensors, rng, counter_checks, sup, drive, law_state, feedback,
                         clock, plant)


@njit(cache=True, nogil=True)
def _run_afsmc(sim, sensors, rng, counter_checks, sup, drive, law_state, feedback, clock, plant):
    return _inlined_loop(afsmc_update, afsmc_reset, sim, sensors, rng, counter_checks, sup, drive, law_state,
                         feedback, clock, plant)


# each shipped law's kernels and loop, by its update kernel
_SHIPPED = {fo_astsmc_update: (fo_astsmc_reset, _run_fo_astsmc), pid_update: (pid_reset, _run_pid),
            tsmc_update: (tsmc_reset, _run_tsmc), afsmc_update: (afsmc_reset, _run_afsmc)}


def run(law, sim, sensors, rng, counter_checks, sup, drive, feedback, clock, plant) -> int:
    """The whole loop (`_loop`) for `law` (a Controller with kernels): a shipped law's own cached loop, else
    the plug-in's, compiled in this process."""
    update, reset = type(law).kernel_update, type(law).kernel_reset
    shipped_reset, shipped_run = _SHIPPED.get(update, (None, None))
    if shipped_run is not None and reset is shipped_reset:
        return shipped_run(sim, sensors, rng, counter_checks, sup, drive, law.kernel_state, feedback, clock, plant)
    return _plug_in_loop(update, reset, sim, sensors, rng, counter_checks, sup, drive, law.kernel_state, feedback,
                         clock, plant)
