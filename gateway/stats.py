"""Loop statistics of the gateway: compute time per tick, periods, overruns, frames in and out.

Samples go into preallocated arrays (no allocation in the loop); `summary()` turns them into figures.
"""

from __future__ import annotations

import numpy as np

from exhil_lib.clock import jitter_stats_us
from exhil_lib.metrics import percentiles_us


class LoopStats:
    def __init__(self, period: float, capacity: int):
        self.period = period
        self.compute = np.zeros(capacity)    # s, per tick: read + update + write
        self.to_valves = np.zeros(capacity)  # s, per tick: from its deadline to its valve frame sent (real
                                             # time; lockstep: from the tick's start)
        self.n = 0
        self.ticks = 0
        self.neutral_ticks = 0               # ticks with the valves commanded to neutral
        self.last = float("nan")             # s: the last tick's compute (telemetry reads it)

    def add(self, compute: float, to_valves: float) -> None:
        self.last = compute
        n = self.n
        if n < self.compute.size:
            self.compute[n] = compute
            self.to_valves[n] = to_valves
            self.n = n + 1

    def summary(self, clock, inbox, frames_out: int, send_errors: int) -> dict:
        out = {
            "ticks": self.ticks,
            "period_s": self.period,
            "compute_us": percentiles_us(self.compute[: self.n]),
            "tick_us": percentiles_us(self.to_valves[: self.n]),
            "overruns": int(clock.overruns),
            "skipped_deadlines": int(clock.skipped),
            "frames_in": int(inbox.frames_in),
            "frames_out": int(frames_out),
            "unknown_frames": int(inbox.unknown_frames),
            "send_errors": int(send_errors),
            "receive_errors": int(inbox.receive_errors),
            "neutral_ticks": int(self.neutral_ticks),
            "clock": clock.kind,
            # a late join: the frames that queued before the loop began, dropped unread as stale, and
            # what the kernel dropped at the socket before the loop and in it; frames read past a deadline
            "stale_discarded": int(inbox.discarded),
            "kernel_drops": inbox.drop_counts(),
            "caught_up_frames": int(inbox.caught_up),
            "receive_times": bool(inbox.receive_times),
        }
        wakes = getattr(clock, "wakes", None)
        if wakes is not None and wakes.n > 1:
            periods = wakes.periods()
            out["period_us"] = {"mean": float(periods.mean() * 1e6), "min": float(periods.min() * 1e6),
                                "max": float(periods.max() * 1e6)}
            out["jitter_us"] = jitter_stats_us(periods, self.period)
        if hasattr(clock, "schedule_period"):
            out["deadline_period_us"] = float(clock.schedule_period() * 1e6)
        return out
