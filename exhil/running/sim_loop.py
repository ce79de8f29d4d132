"""The bus-free simulation's tick as compiled functions, and its whole loop as one compiled call.

The tick is the one exhil/running/sim.py describes, in the same order, with the same parts' own kernels
over the parts' own arrays (each part's `kernel_state`): the sensor model (plant_server/sensor_model.py),
the E2E counter check (dbc/e2e.py), the supervisor (gateway/supervisor.py), the drive chain
(gateway/drive.py), the control law (its `kernel_update` / `kernel_reset`), the plant's period
(plant_server/model.py `plant_kernel_step`), the loads (exhil_lib/scenario.py `loads_at`) and the bus's
quantisation (dbc/quantise.py). Nothing here is a rule of its own: a node and the simulation compute
each rule with the same function.

    sense(sim, parts_state, k)                 # plant tick k: the sensors' frames reach the gateway
    gateway_tick(sim, parts_state, k) -> code  # gateway tick k: supervise, drive, record
    run(sim, parts_state, plant_state)         # the whole loop, the built-in plant stepped in it

A plant without compiled kernels (an FMU) steps between `sense` and `gateway_tick` from Python, once a
period (exhil/running/sim.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dbc.e2e import sequence_check
from dbc.quantise import quantise
from exhil_lib.scenario import loads_at
from gateway.drive import drive_begin, drive_finish
from gateway.supervisor import (supervisor_enabled, supervisor_evaluate, supervisor_fault_code,
                                supervisor_may_move, supervisor_nonfinite_output, supervisor_on_position_value,
                                supervisor_position_counter_ok)
from plant_server.model import plant_kernel_step
from plant_server.sensor_model import sensor_readings

# what gateway_tick returns
TICK_NEUTRAL, TICK_DRIVING, TICK_FAULT, TICK_DONE = 0, 1, 2, 3
# sim.ints
I_NO_FRAMES_BEFORE, I_STATUS_EVERY, I_ROWS, I_LAST_TICK, I_TICKS, I_FAILED = range(6)
# sim.floats
F_PERIOD, F_CLOCK_OFFSET, F_CLOCK_LAST = range(3)
# sim's arrays
(S_INTS, S_FLOATS, S_Q_POS, S_Q_CMD, S_Q_CYCLE_TIME, S_CAL, S_HAS_COUNTER, S_LOADS, S_COUNTERS, S_MEASURED,
 S_MEASURED_TIME, S_APPLIED, S_LOAD, S_TRUE, S_OUT_SENSOR, S_OUT_VALUE, S_OUT_LOST, S_REC) = range(18)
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
            rec)


@njit(cache=True, nogil=True)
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
        gain = cal[i, C_SIGN] * cal[i, C_SCALE]
        raw = quantise(q_pos[i], plant_positions_signal(out_value[r], gain, cal[i, C_OFFSET]))
        measured[i] = gain * (raw - cal[i, C_OFFSET])
        measured_time[i] = t
        supervisor_on_position_value(sup, i, measured[i], 0, t)


@njit(cache=True, nogil=True)
def plant_positions_signal(position, gain, offset):
    """The sensor's signal for a position (Calibration.to_signal)."""
    return position / gain + offset
