"""The plant's view of the gateway's dig-cycle clock, learnt from the gateway's status frames: the
digging loads follow the cycle the gateway runs, not the plant's own time. The plant node and the
bus-free simulation (exhil/running/sim.py) both follow it with this code."""

from __future__ import annotations


class CycleClock:
    def __init__(self):
        self.offset: float | None = None   # plant time at which the gateway's dig cycle began
        self._last = 0.0

    def on_status(self, cycle_time: float, now: float) -> None:
        """A status frame's cycle time (0: no cycle running), heard at `now`: the first one of a
        cycle (the first > 0, or one that went back: a new cycle) sets where the cycle began."""
        if cycle_time > 0.0 and (self.offset is None or cycle_time + 1e-6 < self._last):
            self.offset = now - cycle_time
        self._last = cycle_time

    def at(self, t: float) -> float | None:
        """The gateway's cycle time at plant time t; None before the first cycle was heard."""
        return None if self.offset is None else t - self.offset
