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
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("exhil.gateway")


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
    per cylinder, at rest at both ends, no faster than `peak_speed` (m/s) at its peak."""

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


class Sequencer:
    approach_tolerance = 0.002      # m: closer than this to the start pose, a cycle starts at once

    def __init__(self, table: CycleTable, start_delay: float, on_cycle_begin=None):
        self.table = table
        self.start_delay = start_delay
        self.on_cycle_begin = on_cycle_begin      # called as a cycle begins (the recording starts over)
        self.phase = "idle"
        self.cycle_start: float | None = None
        self.cycle_done = False
        self.cycle_aborted: str | None = None
        self._approach: Approach | None = None
        self._hold: np.ndarray | None = None
        self._velocity = table.velocity.tolist()      # per tick, Python floats for the scalar path
        self._zero3 = [0.0, 0.0, 0.0]

    @property
    def moving(self) -> bool:
        """An approach or a cycle is under way."""
        return self.phase in ("approach", "cycle")

    def may_start(self, t: float) -> bool:
        """A START may begin now: after the start delay, not during an approach or a cycle."""
        return t >= self.start_delay and not self.moving

    def start(self, t: float, positions: np.ndarray) -> None:
        """Begin the cycle: at once from its start pose, else after an approach to it."""
        self.cycle_aborted = None
        start = self.table.position[0]
        if float(np.max(np.abs(positions - start))) <= self.approach_tolerance:
            self._begin_cycle(t)
        else:
            self._approach = Approach(positions.copy(), start, t)
            self.phase = "approach"
            log.info("approach to the cycle's start pose: %.1f s", self._approach.duration)

    def reference(self, t: float):
        """(reference position, reference velocity, cycle index, cycle time) for this tick."""
        table = self.table
        if self.phase == "approach":
            if t >= self._approach.t_end - 1e-9:
                self._begin_cycle(t)
            else:
                p, v = self._approach.at(t)
                return p, v.tolist(), 0, 0.0
        if self.phase == "cycle":
            cycle_time = t - self.cycle_start
            if cycle_time > table.duration + 1e-9:
                self.phase, self.cycle_done = "done", True
                log.info("dig cycle finished at t=%.3f s", t)
            else:
                i = table.index(cycle_time)
                return table.position[i], self._velocity[i], i, cycle_time
        if self.phase in ("idle", "hold") and self._hold is not None:
            return self._hold, self._zero3, 0, 0.0
        i = table.n - 1 if self.phase == "done" else 0
        return table.position[i], self._zero3, i, 0.0

    def hold_here(self, positions: np.ndarray):
        """Driving (re)starts: idle or after an abort, the reference is where the machine stands.
        Returns (reference, reference velocity) for this tick, or None while a phase has its own."""
        if self.phase not in ("idle", "hold"):
            return None
        self._hold = positions.copy()
        return self._hold, self._zero3

    def abort(self, why: str, t: float) -> bool:
        """An approach or a cycle under way stops: hold. True if one was."""
        if not self.moving:
            return False
        self.cycle_aborted = why
        log.warning("dig cycle aborted at t=%.3f s: %s; the valves stay at neutral until a new START", t, why)
        self.phase, self._approach, self._hold = "hold", None, None
        return True

    def _begin_cycle(self, t: float) -> None:
        self.phase, self.cycle_start, self.cycle_done, self._approach = "cycle", t, False, None
        if self.on_cycle_begin is not None:
            self.on_cycle_begin()
        log.info("dig cycle started at t=%.3f s", t)
