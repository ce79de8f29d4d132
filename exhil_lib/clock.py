"""Clocks: when a node's next tick runs. One small interface, two kinds.

- `RealTimeClock`: absolute deadlines t0 + k T on the monotonic clock (no drift). A tick whose work
  ends after the next deadline is an overrun: it is counted and the clock realigns to the next
  deadline still ahead, skipping the missed ones; it never runs a burst of late ticks.
- `LockstepClock`: simulated time, advanced by the plant's tick. `wait()` returns once the node's
  trigger (a callable that reads the bus until the data of the next tick is there) says so.

Both return the tick's time in seconds from the start; node code never asks which one it has.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np


# How long a node in lockstep may block in send() (s). In real time a node never waits for the bus (half
# a period at most); in lockstep a full socket buffer (udp_multicast holds the sender's buffer until
# every reader has read: a starved reader process fills it) must delay a frame, never lose it.
LOCKSTEP_SEND_TIMEOUT = 0.5


def sleep_until(deadline: float, clock: Callable[[], float] = time.monotonic) -> None:
    """Sleep to an absolute deadline on `clock` (CPython 3.11 sleeps with clock_nanosleep)."""
    remaining = deadline - clock()
    if remaining > 0:
        time.sleep(remaining)


class WakeLog:
    """Wake-up times of a periodic loop, in a preallocated array (no allocation per tick)."""

    def __init__(self, capacity: int):
        self.times = np.zeros(capacity)
        self.n = 0

    def add(self, t: float) -> None:
        if self.n < self.times.size:
            self.times[self.n] = t
            self.n += 1

    def periods(self) -> np.ndarray:
        return np.diff(self.times[: self.n])


class RealTimeClock:
    """Absolute-deadline periodic clock with overrun counting and realignment."""

    kind = "realtime"

    def __init__(self, period: float, *, capacity: int = 0, clock: Callable[[], float] = time.monotonic,
                 phase: float | None = None):
        self.period = period
        self.phase = phase            # None: the first deadline is the start; else on the grid k*period + phase
        self._clock = clock
        self.wall = clock             # the time source itself (s): where a node's reads wait until a deadline
        self.t0: float | None = None
        self.k = 0                    # index of the next deadline
        self.ticks = 0
        self.overruns = 0             # ticks that ended after the next deadline
        self.skipped = 0              # deadlines skipped by realigning
        self.wakes = WakeLog(capacity)
        self.first_wake: tuple[int, float] | None = None   # (deadline index, wake time)
        self.last_wake: tuple[int, float] | None = None

    def schedule_period(self) -> float:
        """Mean time per deadline from the first wake to the last, skipped deadlines included: equal to the
        period when the deadlines do not drift, however many were skipped (the mean wake-to-wake period is not)."""
        if self.first_wake is None or self.last_wake[0] == self.first_wake[0]:
            return math.nan
        return (self.last_wake[1] - self.first_wake[1]) / (self.last_wake[0] - self.first_wake[0])

    def start(self, t0: float | None = None) -> None:
        if t0 is None:
            t0 = self._clock()
            if self.phase is not None:    # the next grid point at least a period ahead (processes of one host agree)
                t0 = (math.floor((t0 - self.phase) / self.period) + 2) * self.period + self.phase
        self.t0 = t0
        self.k = 0

    def wait(self, idle: Callable[[float], None] | None = None) -> float:
        """The next tick's time, at its deadline. `idle(deadline)`: what the node does until then (the
        gateway reads the bus); it returns at the deadline, and the clock sleeps whatever is left."""
        if self.t0 is None:
            self.start()
        deadline = self.t0 + self.k * self.period
        now = self._clock()
        if now > deadline and self.ticks > 0:
            # the previous tick ran past this deadline: count it, realign to the next one ahead
            self.overruns += 1
            next_k = math.floor((now - self.t0) / self.period) + 1
            self.skipped += next_k - self.k
            self.k = next_k
            deadline = self.t0 + self.k * self.period
        if idle is not None:
            idle(deadline)
        sleep_until(deadline, self._clock)
        woke = self._clock()
        self._deadline = deadline
        if self.first_wake is None:
            self.first_wake = (self.k, woke)
        self.last_wake = (self.k, woke)
        self.wakes.add(woke)
        t = self.k * self.period
        self.k += 1
        self.ticks += 1
        return t

    _deadline = None

    def deadline_perf(self) -> float | None:
        """The current tick's deadline on time.perf_counter's scale (what a node times its tick from)."""
        if self._deadline is None:
            return None
        return self._deadline - self._clock() + time.perf_counter()

    def wall_epoch(self) -> float:
        """The wall time (time.time(), the kernel's receive timestamps' clock) of this clock's time 0."""
        return time.time() - self.now()

    def now(self) -> float:
        """Time since start on this clock's scale, for stamping frames between ticks."""
        return self._clock() - (self.t0 if self.t0 is not None else self._clock())


class TickFollower:
    """The plant's 16-bit lockstep tick number (the SIM_TICK frame) as an ever-growing tick index.

    The frame is the lockstep nodes' clock, so a tick is taken only where it is plausible: after the
    first, each frame must advance the tick by 1 .. max_step (the plant sends one per tick). `follow`
    returns None for a tick taken, or why it is not plausible (the tick is then still taken when
    `resync`, so that a lockstep that lost frames goes on, its receiver having said so)."""

    def __init__(self, bits: int = 16, max_step: int = 1):
        self.modulo = 1 << bits
        self.max_step = max(1, int(max_step))
        self.last_raw: int | None = None
        self.value = -1

    def follow(self, raw: int, *, resync: bool = True) -> str | None:
        raw = int(raw) % self.modulo
        if self.last_raw is None:
            self.last_raw, self.value = raw, raw
            return None
        step = (raw - self.last_raw) % self.modulo
        if 1 <= step <= self.max_step:
            self.last_raw, self.value = raw, self.value + step
            return None
        why = (f"sim tick {raw} repeats the last one" if step == 0 else
               f"sim tick {raw} after {self.last_raw}: a step of {step if step < self.modulo // 2 else step - self.modulo:+d}")
        if resync and step != 0 and step < self.modulo // 2:
            self.last_raw, self.value = raw, self.value + step
        return why


class LockstepClock:
    """Simulated time: tick k happens at k T once `trigger(timeout)` reports the tick's data arrived.

    The trigger returns False on a stall, True for "the next tick", or the tick's index when it knows
    it (nodes that follow the plant's SIM_TICK frame)."""

    kind = "lockstep"

    def __init__(self, period: float, trigger: Callable[[float], bool], *, stall_timeout: float = 30.0,
                 what: str = "the next tick", peers_alive: Callable[[], bool] | None = None):
        self.period = period
        self.trigger = trigger
        self.stall_timeout = stall_timeout
        self.what = what
        self.peers_alive = peers_alive     # checked each second of a wait: a peer that died ends it at once
        self.k = 0
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0

    def start(self, t0: float | None = None) -> None:
        self.k = 0

    def wait(self, idle=None) -> float:
        """The next tick's time, once the trigger says its data is there (`idle` is for real time only:
        in lockstep the trigger itself reads the bus)."""
        if self.peers_alive is None:
            r = self.trigger(self.stall_timeout)
        else:
            end = time.monotonic() + self.stall_timeout
            while True:
                r = self.trigger(max(0.0, min(1.0, end - time.monotonic())))
                if (r is not False and r is not None) or time.monotonic() >= end:
                    break
                if not self.peers_alive():
                    raise LockstepStalled(f"lockstep stalled: no {self.what}, and a peer has gone")
        if r is False or r is None:
            raise LockstepStalled(f"lockstep stalled: no {self.what} for {self.stall_timeout:.0f} s (wall clock)")
        if r is not True:
            self.k = int(r)
        t = self.k * self.period
        self.k += 1
        self.ticks += 1
        return t

    def now(self) -> float:
        return self.k * self.period


class LockstepStalled(RuntimeError):
    """A lockstep peer stopped answering."""


def jitter_stats_us(periods: np.ndarray, period: float) -> dict:
    """p50 / p99 / p99.9 / max of |period - T| in microseconds."""
    if periods.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None, "n": 0}
    dev = np.abs(periods - period) * 1e6
    return {"p50": float(np.percentile(dev, 50)), "p99": float(np.percentile(dev, 99)),
            "p999": float(np.percentile(dev, 99.9)), "max": float(dev.max()), "n": int(dev.size)}


def floor_periods(period: float, duration: float) -> tuple[np.ndarray, int]:
    """The machine's own floor, as cyclictest measures it: an empty loop on the same absolute deadlines
    and the same sleep as `RealTimeClock`. Returns the periods (s) and the overrun count."""
    clock = RealTimeClock(period, capacity=int(duration / period) + 2)
    clock.start()
    for _ in range(int(duration / period)):
        clock.wait()
    return clock.wakes.periods(), clock.overruns
