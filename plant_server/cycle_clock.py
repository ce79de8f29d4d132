"""The plant's view of the gateway's dig-cycle clock, learnt from the gateway's status frames: the
digging loads follow the cycle the gateway runs, not the plant's own time. The plant node and the
bus-free simulation (exhil/running/sim.py, its compiled loop) both follow it with these two functions
over the clock's array (`CycleClock.kernel_state`: where the cycle began, NaN before the first; the last
cycle time heard)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

CLOCK_OFFSET, CLOCK_LAST = 0, 1


@njit(cache=True, nogil=True)
def cycle_clock_on_status(clock, cycle_time, now):
    """A status frame's cycle time (0: no cycle running), heard at `now`: the first one of a cycle (the
    first > 0, or one that went back: a new cycle) sets where the cycle began."""
    offset = clock[CLOCK_OFFSET]
    if cycle_time > 0.0 and (offset != offset or cycle_time + 1e-6 < clock[CLOCK_LAST]):
        clock[CLOCK_OFFSET] = now - cycle_time
    clock[CLOCK_LAST] = cycle_time


class CycleClock:
    def __init__(self):
        self.kernel_state = np.array([math.nan, 0.0])

    @property
    def offset(self) -> float | None:
        """Plant time at which the gateway's dig cycle began; None before the first was heard."""
        offset = float(self.kernel_state[CLOCK_OFFSET])
        return None if offset != offset else offset

    def on_status(self, cycle_time: float, now: float) -> None:
        cycle_clock_on_status(self.kernel_state, float(cycle_time), float(now))

    def at(self, t: float) -> float | None:
        """The gateway's cycle time at plant time t; None before the first cycle was heard."""
        offset = self.kernel_state[CLOCK_OFFSET]
        return None if offset != offset else t - float(offset)
