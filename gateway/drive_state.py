"""The layout of the drive chain's kernel state (issue 24): ONE tuple of five arrays, made once by the
Sequencer (gateway/sequencer.py) and shared, the same objects, as `kernel_state` by the sequencer, the
START interlock (gateway/interlock.py) and the drive (gateway/drive.py), so a compiled loop passes one
tuple and a call from Python unboxes five arrays:

    state = (ints i8[N_I], floats f8[N_F], vectors f8[N_V, 3], table position f8[n, 3], table velocity f8[n, 3])

The slots of each part are disjoint ranges, named here. The feedforward's and the output stage's constants
(gateway/feedforward.py, their own arrays) are copied into rows V_FF.. and V_OS.. by the drive when it is built.
"""

from __future__ import annotations

import math

import numpy as np

from exhil_lib.jit_cache import forget_stale_caches  # noqa: F401 - the drive chain's modules take it from here

S_INTS, S_FLOATS, S_VECTORS, S_TABLE_POSITION, S_TABLE_VELOCITY = range(5)

# ---------------------------------------------------------------- ints (state[0])
# the sequencer: the phase (PH_* of gateway/sequencer.py), the cycle done, why the last abort (a WHY_* code,
# 0: none) and its fault code, a hold pose set, the events of the last call (bits), the cycles begun and the
# aborts so far (counters)
SI_PHASE, SI_CYCLE_DONE, SI_ABORT_WHY, SI_ABORT_FAULT, SI_HAS_HOLD, SI_EVENTS, SI_CYCLES_BEGUN, SI_ABORTS = range(8)
# the interlock: armed; the cycle sequence taken (run, or found at joining) and whether there is one; a
# START seen, not yet begun, and whether there is one; why disarmed (WHY_*) and its fault code; the disarms
# so far (a counter); the events of the last call (bits); the START that armed it
(II_ARMED, II_CYCLE_SEQ, II_HAS_CYCLE_SEQ, II_START_REQUEST, II_HAS_START_REQUEST, II_WHY, II_WHY_FAULT,
 II_DISARMS, II_EVENTS, II_ARMED_BY) = range(8, 18)
# the drive's record and flags: this tick's cycle index, the phase after it, driving; a non-finite command
# (for supervisor.nonfinite_output, cleared by the caller); a jog drives (gateway/jog.py)
DI_INDEX, DI_PHASE, DI_DRIVING, DI_NONFINITE, DI_JOG = range(18, 23)
N_I = 23

# ---------------------------------------------------------------- floats (state[1])
# the sequencer: the cycle start (NaN: none yet), the start delay, the approach's start, end and duration,
# the table's duration and period, the approach tolerance, the approach's peak speed
(SF_CYCLE_START, SF_START_DELAY, SF_APPROACH_T0, SF_APPROACH_T_END, SF_APPROACH_DURATION, SF_DURATION,
 SF_PERIOD, SF_APPROACH_TOLERANCE, SF_PEAK_SPEED) = range(9)
# the drive's record: this tick's cycle time, and what the status frame carries (the cycle time in a cycle, else 0)
DF_CYCLE_TIME, DF_REPORTED_CYCLE_TIME = range(9, 11)
N_F = 11

# ---------------------------------------------------------------- vectors (state[2], rows of 3)
# the sequencer: the hold pose, the approach's quintic coefficients c0..c5 (rows SV_C0..SV_C0 + 5), its
# Python wrapper's reference and reference velocity
SV_HOLD, SV_C0, SV_REF, SV_VEL = 0, 1, 7, 8
V_FF = 9            # 3 rows: the feedforward's (gateway/feedforward.py FF_*)
V_OS = 12           # 4 rows: the output stage's (gateway/feedforward.py OS_*)
# the drive: this tick's command, reference, reference velocity, the error for the controller, the shared
# feedforward of the command, zeros (a jog's feedback)
DV_COMMAND, DV_REFERENCE, DV_REF_VELOCITY, DV_ERROR, DV_FEEDFORWARD, DV_ZERO = range(16, 22)
N_V = 22


def new_state(table_position: np.ndarray, table_velocity: np.ndarray) -> tuple:
    """The tuple, zeroed (the cycle start NaN), with copies of the cycle table's arrays (C-contiguous,
    writeable float64 whatever the table's are: one type of state, so the warm-up compiles what the ticks call)."""
    floats = np.zeros(N_F)
    floats[SF_CYCLE_START] = math.nan
    return (np.zeros(N_I, dtype=np.int64), floats, np.zeros((N_V, 3)),
            np.array(table_position, dtype=np.float64, order="C", copy=True),
            np.array(table_velocity, dtype=np.float64, order="C", copy=True))
