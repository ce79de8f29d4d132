"""The tick's update (pure, no I/O): from the supervisor's verdict to this tick's valve command.

    drive = Drive(supervisor, sequencer, interlock, core, strokes)
    drive.update(t, verdict, positions)       # then its record drive.out (gateway/records.py DriveCommand):
                                              # .command, .reference, .index, .cycle_time, .driving

The valves follow the controller (or a jog, which replaces its command) only while the verdict allows
it and a START armed the gateway; otherwise the command is neutral. When driving begins, or resumes
after a pause, the reference is where the machine stands (the sequencer's hold) and the controller
starts over from that error, so nothing winds up while the valves were neutral. A non-finite command
is a fault, and neutral. The gateway node and the bus-free simulation (exhil/running/sim.py) both tick this.

The rules are numba kernels over `Drive.kernel_state` (issue 24): the drive chain's one tuple of five
arrays (gateway/drive_state.py), the same objects as the sequencer's and the interlock's, with the
feedforward's and the output stage's constants copied in (rows V_FF, V_OS) and the drive's record (DI_*,
DF_*, DV_*: the command, the reference, its velocity, the error for the controller, the feedforward).
A tick is

    code = drive_begin(state, t, may_move, fault_code, enabled, positions)
        # the interlock, the sequencer's reference, the driving decision (the hold on a (re)start); the
        # error (reference - positions) in state[2][DV_ERROR]; 0: neutral this tick (its record written),
        # 1: driving begins (the caller resets the controller with the error, then updates it),
        # 2: driving continues (the caller updates the controller with the error)
    driving = drive_finish(state, feedback)
        # the feedforward + feedback -> the output stage -> the command; a non-finite command: neutral, and
        # state[0][DI_NONFINITE] set (the caller raises supervisor.nonfinite_output(t)); the record

`Drive.update` is that, with the controller's Python reset/update between; a jog replaces the command
(`drive_finish_jog`). The log lines and the on_cycle_begin callback come after the kernels return, from
their event bits (StartInterlock.report).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway import drive_state as _drive_state, feedforward as _feedforward, interlock as _interlock
from gateway import sequencer as _sequencer
from gateway.drive_state import forget_stale_caches
from gateway.drive_state import (DF_CYCLE_TIME, DF_REPORTED_CYCLE_TIME, DI_DRIVING, DI_INDEX, DI_JOG, DI_NONFINITE,
                                 DI_PHASE, DV_COMMAND, DV_ERROR, DV_FEEDFORWARD, DV_REF_VELOCITY, DV_REFERENCE,
                                 DV_ZERO, II_ARMED, II_EVENTS, SI_EVENTS, SI_PHASE, SV_HOLD, V_FF, V_OS)
from gateway.feedforward import output_stage_rows, feedforward_rows
from gateway.interlock import interlock_begin_if_due, interlock_update
from gateway.records import DriveCommand
from gateway.sequencer import PH_CYCLE, sequencer_hold_here, sequencer_reference

forget_unloadable_caches(__file__)     # a cache written before a class it names moved
forget_stale_caches(__file__, _drive_state.__file__, _sequencer.__file__, _interlock.__file__, _feedforward.__file__)     # or older than a module it inlines


@njit(cache=True, nogil=True)
def drive_begin(state, t, may_move, fault_code, enabled, positions) -> int:
    """The interlock (arm, disarm, begin a START that is due), the sequencer's reference, and whether the
    valves follow the controller this tick: 0 neutral (the record written), 1 driving begins (reset the
    controller with the error), 2 driving continues. The error (reference - positions) into DV_ERROR."""
    interlock_update(state, t, fault_code, enabled)
    interlock_begin_if_due(state, t, may_move, positions)
    di, df, dv = state[0], state[1], state[2]
    ref, ref_velocity = dv[DV_REFERENCE], dv[DV_REF_VELOCITY]
    index, cycle_time = sequencer_reference(state, t, ref, ref_velocity)
    di[DI_INDEX], df[DF_CYCLE_TIME] = index, cycle_time
    if may_move and (di[II_ARMED] or di[DI_JOG]):
        code = 2
        if not di[DI_DRIVING]:
            if sequencer_hold_here(state, positions):       # start (or resume) where it stands
                hold = dv[SV_HOLD]
                for i in range(3):
                    ref[i] = hold[i]
                    ref_velocity[i] = 0.0
            code = 1
        error = dv[DV_ERROR]
        for i in range(3):
            error[i] = ref[i] - positions[i]
        return code
    drive_neutral(state)
    return 0


@njit(cache=True, nogil=True, inline="always")
def _record(state) -> None:
    """The phase after this tick, and the cycle time the status frame carries."""
    di, df = state[0], state[1]
    phase = di[SI_PHASE]
    di[DI_PHASE] = phase
    df[DF_REPORTED_CYCLE_TIME] = df[DF_CYCLE_TIME] if phase == PH_CYCLE else 0.0


@njit(cache=True, nogil=True)
def drive_neutral(state) -> None:
    """The record of a neutral tick: the command 0, not driving."""
    command = state[2][DV_COMMAND]
    for i in range(3):
        command[i] = 0.0
    state[0][DI_DRIVING] = 0
    _record(state)


@njit(cache=True, nogil=True, inline="always")
def _checked(state) -> bool:
    """A non-finite command (|command| <= 1, or NaN): neutral, and DI_NONFINITE for the supervisor."""
    command = state[2][DV_COMMAND]
    if not math.isfinite(command[0] + command[1] + command[2]):
        state[0][DI_NONFINITE] = 1
        drive_neutral(state)
        return False
    state[0][DI_DRIVING] = 1
    _record(state)
    return True


@njit(cache=True, nogil=True)
def drive_finish(state, feedback) -> bool:
    """After the controller: the shared feedforward of the reference velocity + its feedback -> the
    output stage -> the command. True if driving (False: the command was not finite)."""
    dv = state[2]
    ff = dv[DV_FEEDFORWARD]
    feedforward_rows(dv, V_FF, dv[DV_REF_VELOCITY], ff)
    output_stage_rows(dv, V_OS, ff, feedback, dv[DV_COMMAND])
    return _checked(state)


@njit(cache=True, nogil=True)
def drive_finish_jog(state, feedback, jog_command) -> bool:
    """drive_finish with a jog's command in place of the controller's (through the output stage alone)."""
    dv = state[2]
    feedforward_rows(dv, V_FF, dv[DV_REF_VELOCITY], dv[DV_FEEDFORWARD])
    output_stage_rows(dv, V_OS, jog_command, dv[DV_ZERO], dv[DV_COMMAND])
    return _checked(state)


class Drive:
    def __init__(self, supervisor, sequencer, interlock, core, strokes: np.ndarray):
        self.supervisor = supervisor
        self.sequencer = sequencer
        self.interlock = interlock
        self.core = core
        self.strokes = strokes
        self.neutral = np.zeros(3)
        self.neutral.flags.writeable = False      # a neutral command
        self.kernel_state = sequencer.kernel_state         # the drive chain's one tuple (gateway/drive_state.py)
        assert interlock.kernel_state is self.kernel_state
        di, df, dv = self.kernel_state[:3]
        dv[V_FF:V_FF + 3] = core.feedforward.kernel_state[0]      # constants: a copy of the parts' own
        dv[V_OS:V_OS + 4] = core.output.kernel_state[0]
        self._di = di
        self._error = dv[DV_ERROR]
        core._feedforward_command = dv[DV_FEEDFORWARD]
        # this tick's decision, the record the others read (views of the state)
        self.out = DriveCommand(di, df, dv[DV_COMMAND], dv[DV_REFERENCE], dv[DV_REF_VELOCITY])
        self._jog = None
        self._warm_up()

    @property
    def jog(self):
        """A JogRequest (gateway/jog.py) drives instead of the controller (None: the controller)."""
        return self._jog

    @jog.setter
    def jog(self, request) -> None:
        self._jog = request
        self._di[DI_JOG] = request is not None

    def _warm_up(self) -> None:
        """numba loads the kernels from its cache (or compiles them) at their first call: here, on copies."""
        st = tuple(a.copy() for a in self.kernel_state)
        p = st[3][0].copy()
        z = np.zeros(3)
        drive_begin(st, 0.0, False, 0, True, p)
        drive_begin(st, 0.0, True, 0, True, p)
        drive_finish(st, z)
        drive_finish_jog(st, z, z)

    def update(self, t: float, verdict, positions: np.ndarray) -> bool:
        """This tick's reference and command; True if the valves follow it (False: neutral)."""
        state = self.kernel_state
        t = float(t)                # the types the kernels were warmed for (an int t would compile anew)
        code = drive_begin(state, t, verdict.may_move, int(verdict.fault), verdict.enabled, positions)
        di = self._di
        if di[II_EVENTS] or di[SI_EVENTS]:
            self.interlock.report(t, verdict)        # the log lines, the on_cycle_begin callback
        if not code:
            return False
        core, error = self.core, self._error
        controller = core.controller
        if code == 1:
            controller.reset(error)
        core.feedback = feedback = controller.update(error)
        if feedback.__class__ is not np.ndarray:
            feedback = np.asarray(feedback, dtype=np.float64)
        if self._jog is None:
            driving = drive_finish(state, feedback)
        else:
            driving = drive_finish_jog(state, feedback, self._jog.command(t, positions, self.strokes))
        if not driving:
            di[DI_NONFINITE] = 0
            self.supervisor.nonfinite_output(t)
        return driving
