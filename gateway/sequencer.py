"""What the gateway's reference is, tick by tick: the sequencer of the dig cycle (pure, no I/O).

    seq = Sequencer(table, start_delay)
    if seq.may_start(t): seq.start(t, positions)       # a START that may begin now (the node decides when)
    ref, ref_velocity, i, cycle_time = seq.reference(t)
    ref, ref_velocity = seq.hold_here(positions)      # driving (re)starts: hold where the machine stands
    seq.abort(why)                                    # a fault, a RESET, the ECU leaving AUTO

Phases: "idle" (hold where the machine stood when driving began) -> ["approach" to the start pose ->]
"cycle" -> "done" (the end pose); an abort during an approach or a cycle: "hold", where the machine
stands when driving resumes. A gateway never drives towards a pose it was not asked to go to. The
gateway node and the bus-free simulation (exhil/running/sim.py) both run this code.

The rules are the numba kernels `sequencer_*` below, over `Sequencer.kernel_state` (issue 24): the
drive chain's tuple of arrays (gateway/drive_state.py: ints, floats, vectors, the cycle table's position
and velocity), made here and shared with the interlock and the drive. The Python methods call them and do what numba cannot:
the log lines and the `on_cycle_begin` callback, from the event bits (SI_EVENTS) the kernels leave.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway import drive_state as _drive_state
from gateway.drive_state import forget_stale_caches
from gateway.drive_state import (SF_APPROACH_DURATION, SF_APPROACH_T0, SF_APPROACH_T_END, SF_APPROACH_TOLERANCE,
                                 SF_CYCLE_START, SF_DURATION, SF_PEAK_SPEED, SF_PERIOD, SF_START_DELAY,
                                 SI_ABORT_FAULT, SI_ABORT_WHY, SI_ABORTS, SI_CYCLE_DONE, SI_CYCLES_BEGUN, SI_EVENTS,
                                 SI_HAS_HOLD, SI_PHASE, SV_C0, SV_HOLD, SV_REF, SV_VEL, new_state)

forget_unloadable_caches(__file__)     # a cache written before a class it names moved
forget_stale_caches(__file__, _drive_state.__file__)     # or older than a module it inlines

log = logging.getLogger("exhil.gateway")

PHASES = ("idle", "approach", "cycle", "done", "hold")
PH_IDLE, PH_APPROACH, PH_CYCLE, PH_DONE, PH_HOLD = range(5)

# why an approach or a cycle was aborted, or the interlock disarmed (gateway/interlock.py): codes in the state,
# the text made by the Python wrapper (WHY_FAULT: "<fault name>: <reason>" from the verdict; WHY_TEXT: a
# text given to abort() / disarm() from Python)
WHY_NONE, WHY_NO_START, WHY_RESET, WHY_FAULT, WHY_NOT_ENABLED, WHY_TEXT = range(6)
WHY_TEXTS = {WHY_NO_START: "no START seen yet", WHY_RESET: "ECU reset",
             WHY_NOT_ENABLED: "the ECU no longer enables the valves (not AUTO, E-stop or heartbeat lost)"}

# event bits (SI_EVENTS), in the order the wrapper reports them
EV_ABORTED, EV_APPROACH, EV_CYCLE_BEGAN, EV_CYCLE_DONE = 1, 2, 4, 8

class CycleTable:
    """The dig cycle's cylinder references, tabulated at the control period."""

    def __init__(self, position: np.ndarray, velocity: np.ndarray, period: float):
        self.position = position
        self.velocity = velocity
        self.period = period
        self.n = position.shape[0]
        self.duration = (self.n - 1) * period

    @classmethod
    def from_cycle(cls, cycle, period: float) -> "CycleTable":
        tab = cycle.tabulate(period)
        return cls(np.ascontiguousarray(tab.position), np.ascontiguousarray(tab.velocity), period)

    def index(self, cycle_time: float) -> int:
        return min(max(int(round(cycle_time / self.period)), 0), self.n - 1)


class Approach:
    """A move in cylinder space from where the machine stands to where a cycle starts: one quintic
    per cylinder, at rest at both ends, no faster than `peak_speed` (m/s) at its peak. (The sequencer's
    kernel computes the same quintic, `_approach_begin`; this class is the readable statement of it.)"""

    def __init__(self, start: np.ndarray, goal: np.ndarray, t0: float, peak_speed: float = 0.05):
        from exhil_lib.trajectory import Quintic
        distance = float(np.max(np.abs(goal - start)))
        self.duration = max(0.5, 1.875 * distance / peak_speed)     # quintic peak = 1.875 x mean speed
        z = np.zeros(3)
        self._q = Quintic(t0, t0 + self.duration, start, z, z, goal, z, z)
        self.t_end = t0 + self.duration

    def at(self, t: float):
        p, v, _, _ = self._q.evaluate(min(t, self.t_end))
        return p, v


# ---------------------------------------------------------------- the kernels
@njit(cache=True, nogil=True, inline="always")
def _max_abs_difference(a, b) -> float:
    """max |a - b| over 3 values, NaN if any is (as np.max(np.abs(a - b)))."""
    m = abs(a[0] - b[0])
    for i in range(1, 3):
        d = abs(a[i] - b[i])
        if d != d or d > m:
            m = d
    return m


@njit(cache=True, nogil=True, inline="always")
def _approach_begin(state, t0, start) -> None:
    """Approach(start, table.position[0], t0): its duration and quintic coefficients (exhil_lib/trajectory.py
    quintic_coefficients with zero velocities and accelerations at both ends, the same operations)."""
    sf, sv, tpos = state[1], state[2], state[3]
    x = 1.875 * _max_abs_difference(tpos[0], start) / sf[SF_PEAK_SPEED]
    duration = x if x > 0.5 else 0.5                        # max(0.5, x)
    t1 = t0 + duration
    sf[SF_APPROACH_T0], sf[SF_APPROACH_T_END], sf[SF_APPROACH_DURATION] = t0, t1, duration
    h = t1 - t0
    h2, h3, h4, h5 = h * h, math.pow(h, 3.0), math.pow(h, 4.0), math.pow(h, 5.0)
    v0 = a0 = v1 = a1 = 0.0
    for i in range(3):
        p0, p1 = start[i], tpos[0, i]
        d = p1 - p0
        sv[SV_C0, i] = p0
        sv[SV_C0 + 1, i] = v0
        sv[SV_C0 + 2, i] = 0.5 * a0
        sv[SV_C0 + 3, i] = (20.0 * d - (8.0 * v1 + 12.0 * v0) * h - (3.0 * a0 - a1) * h2) / (2.0 * h3)
        sv[SV_C0 + 4, i] = (-30.0 * d + (14.0 * v1 + 16.0 * v0) * h + (3.0 * a0 - 2.0 * a1) * h2) / (2.0 * h4)
        sv[SV_C0 + 5, i] = (12.0 * d - 6.0 * (v1 + v0) * h + (a1 - a0) * h2) / (2.0 * h5)


@njit(cache=True, nogil=True, inline="always")
def _begin_cycle(state, t) -> None:
    si, sf = state[0], state[1]
    si[SI_PHASE], si[SI_CYCLE_DONE] = PH_CYCLE, 0
    sf[SF_CYCLE_START] = t
    si[SI_CYCLES_BEGUN] += 1
    si[SI_EVENTS] |= EV_CYCLE_BEGAN


@njit(cache=True, nogil=True, inline="always")
def sequencer_moving(state) -> bool:
    """An approach or a cycle is under way."""
    phase = state[0][SI_PHASE]
    return phase == PH_APPROACH or phase == PH_CYCLE


@njit(cache=True, nogil=True, inline="always")
def sequencer_may_start(state, t) -> bool:
    """A START may begin now: after the start delay, not during an approach or a cycle."""
    return t >= state[1][SF_START_DELAY] and not sequencer_moving(state)


@njit(cache=True, nogil=True, inline="always")
def sequencer_start(state, t, positions) -> None:
    """Begin the cycle: at once from its start pose (closer than the approach tolerance), else after an
    approach to it."""
    si, sf = state[0], state[1]
    si[SI_ABORT_WHY] = WHY_NONE
    if _max_abs_difference(positions, state[3][0]) <= sf[SF_APPROACH_TOLERANCE]:
        _begin_cycle(state, t)
    else:
        _approach_begin(state, t, positions)
        si[SI_PHASE] = PH_APPROACH
        si[SI_EVENTS] |= EV_APPROACH


@njit(cache=True, nogil=True, inline="always")
def sequencer_reference(state, t, ref, ref_velocity):
    """This tick's reference position and velocity (written into ref, ref_velocity); returns (cycle
    index, cycle time). An approach that reached its end begins the cycle; a cycle past its table's
    end is done (the end pose, at rest)."""
    si, sf, sv, tpos, tvel = state
    phase = si[SI_PHASE]
    if phase == PH_APPROACH:
        if t >= sf[SF_APPROACH_T_END] - 1e-9:
            _begin_cycle(state, t)
            phase = PH_CYCLE
        else:
            te = sf[SF_APPROACH_T_END]
            tau = (t if t < te else te) - sf[SF_APPROACH_T0]       # min(t, t_end)
            for i in range(3):
                c0, c1, c2 = sv[SV_C0, i], sv[SV_C0 + 1, i], sv[SV_C0 + 2, i]
                c3, c4, c5 = sv[SV_C0 + 3, i], sv[SV_C0 + 4, i], sv[SV_C0 + 5, i]
                ref[i] = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
                ref_velocity[i] = c1 + tau * (2.0 * c2 + tau * (3.0 * c3 + tau * (4.0 * c4 + tau * 5.0 * c5)))
            return 0, 0.0
    n = tpos.shape[0]
    if phase == PH_CYCLE:
        cycle_time = t - sf[SF_CYCLE_START]
        if cycle_time > sf[SF_DURATION] + 1e-9:
            si[SI_PHASE], si[SI_CYCLE_DONE] = PH_DONE, 1
            si[SI_EVENTS] |= EV_CYCLE_DONE
            phase = PH_DONE
        else:
            k = np.int64(np.rint(cycle_time / sf[SF_PERIOD]))    # round(): half to even
            k = min(max(k, 0), n - 1)
            for i in range(3):
                ref[i] = tpos[k, i]
                ref_velocity[i] = tvel[k, i]
            return k, cycle_time
    if (phase == PH_IDLE or phase == PH_HOLD) and si[SI_HAS_HOLD]:
        for i in range(3):
            ref[i] = sv[SV_HOLD, i]
            ref_velocity[i] = 0.0
        return 0, 0.0
    k = n - 1 if phase == PH_DONE else 0
    for i in range(3):
        ref[i] = tpos[k, i]
        ref_velocity[i] = 0.0
    return k, 0.0


@njit(cache=True, nogil=True, inline="always")
def sequencer_hold_here(state, positions) -> bool:
    """Driving (re)starts: idle or after an abort, the reference is where the machine stands (the hold
    pose). False while a phase has its own reference."""
    si = state[0]
    phase = si[SI_PHASE]
    if phase != PH_IDLE and phase != PH_HOLD:
        return False
    sv = state[2]
    for i in range(3):
        sv[SV_HOLD, i] = positions[i]
    si[SI_HAS_HOLD] = 1
    return True


@njit(cache=True, nogil=True, inline="always")
def sequencer_abort(state, why, fault, t) -> bool:
    """An approach or a cycle under way stops: hold. True if one was. why: a WHY_* code (fault: the
    fault's code with WHY_FAULT)."""
    if not sequencer_moving(state):
        return False
    si = state[0]
    si[SI_ABORT_WHY], si[SI_ABORT_FAULT] = why, fault
    si[SI_ABORTS] += 1
    si[SI_PHASE], si[SI_HAS_HOLD] = PH_HOLD, 0
    si[SI_EVENTS] |= EV_ABORTED
    return True


def why_text(code: int, fault: int, text: str | None) -> str:
    """The text of a WHY_* code: `text` where the wrapper made one, else from the code."""
    if text is not None:
        return text
    if code == WHY_FAULT:
        from gateway.supervisor import Fault
        return Fault(fault).name
    return WHY_TEXTS.get(code, "")


class Sequencer:
    approach_tolerance = 0.002      # m: closer than this to the start pose, a cycle starts at once
    peak_speed = 0.05               # m/s: an approach's peak speed

    def __init__(self, table: CycleTable, start_delay: float, on_cycle_begin=None):
        self.table = table
        self.start_delay = start_delay
        self.on_cycle_begin = on_cycle_begin      # called as a cycle begins (the recording starts over)
        self.kernel_state = new_state(table.position, table.velocity)     # shared with the interlock, the drive
        si, sf, sv = self.kernel_state[:3]
        sf[SF_START_DELAY], sf[SF_DURATION], sf[SF_PERIOD] = start_delay, table.duration, table.period
        sf[SF_APPROACH_TOLERANCE], sf[SF_PEAK_SPEED] = self.approach_tolerance, self.peak_speed
        self._sf, self._si, self._sv = sf, si, sv
        self._abort_text: tuple[int, str] | None = None     # (abort count, its text) made by a wrapper
        # no warm-up: the tick calls these rules inside the drive's kernels (warmed there); the Python
        # methods below compile (or load) theirs at their first call, which no loop makes

    # ---------------------------------------------------------------- the state, as its readers see it
    @property
    def phase(self) -> str:
        return PHASES[self._si[SI_PHASE]]

    @property
    def moving(self) -> bool:
        """An approach or a cycle is under way."""
        return self._si[SI_PHASE] in (PH_APPROACH, PH_CYCLE)

    @property
    def cycle_start(self) -> float | None:
        t = float(self._sf[SF_CYCLE_START])
        return None if math.isnan(t) else t

    @property
    def cycle_done(self) -> bool:
        return bool(self._si[SI_CYCLE_DONE])

    @property
    def cycle_aborted(self) -> str | None:
        si = self._si
        if not si[SI_ABORT_WHY]:
            return None
        own = self._abort_text
        return why_text(int(si[SI_ABORT_WHY]), int(si[SI_ABORT_FAULT]),
                        own[1] if own is not None and own[0] == si[SI_ABORTS] else None)

    # ---------------------------------------------------------------- the rules (the kernels)
    def may_start(self, t: float) -> bool:
        """A START may begin now: after the start delay, not during an approach or a cycle."""
        return sequencer_may_start(self.kernel_state, float(t))

    def start(self, t: float, positions: np.ndarray) -> None:
        """Begin the cycle: at once from its start pose, else after an approach to it."""
        sequencer_start(self.kernel_state, float(t), np.ascontiguousarray(positions, dtype=np.float64))
        self.report(t)

    def reference(self, t: float):
        """(reference position, reference velocity, cycle index, cycle time) for this tick."""
        sv = self._sv
        i, cycle_time = sequencer_reference(self.kernel_state, float(t), sv[SV_REF], sv[SV_VEL])
        self.report(t)
        return sv[SV_REF], sv[SV_VEL], i, cycle_time

    def hold_here(self, positions: np.ndarray):
        """Driving (re)starts: idle or after an abort, the reference is where the machine stands.
        Returns (reference, reference velocity) for this tick, or None while a phase has its own."""
        if not sequencer_hold_here(self.kernel_state, np.ascontiguousarray(positions, dtype=np.float64)):
            return None
        return self._sv[SV_HOLD], np.zeros(3)

    def abort(self, why: str, t: float) -> bool:
        """An approach or a cycle under way stops: hold. True if one was."""
        code = next((c for c, text in WHY_TEXTS.items() if text == why), WHY_TEXT)
        aborted = sequencer_abort(self.kernel_state, code, 0, float(t))
        self.report(t, why)
        return aborted

    def report(self, t: float, why: str | None = None) -> None:
        """What the kernels did (SI_EVENTS), as before them: the log lines, the on_cycle_begin callback;
        `why`: the text of an abort (else made from its code)."""
        si = self._si
        events = si[SI_EVENTS]
        if not events:
            return
        si[SI_EVENTS] = 0
        if events & EV_ABORTED:
            if why is not None:
                self._abort_text = (int(si[SI_ABORTS]), why)
            log.warning("dig cycle aborted at t=%.3f s: %s; the valves stay at neutral until a new START", t,
                        self.cycle_aborted)
        if events & EV_APPROACH:
            log.info("approach to the cycle's start pose: %.1f s", self._sf[SF_APPROACH_DURATION])
        if events & EV_CYCLE_BEGAN:
            if self.on_cycle_begin is not None:
                self.on_cycle_begin()
            log.info("dig cycle started at t=%.3f s", t)
        if events & EV_CYCLE_DONE:
            log.info("dig cycle finished at t=%.3f s", t)
