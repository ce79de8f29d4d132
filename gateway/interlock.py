"""Motion needs a START (pure, no I/O): the gateway drives the valves only between a dig-cycle start
request that it saw happen after it joined the bus and the next RESET, E-stop, latched fault or exit
of the ECU from AUTO.

A START is a change of the ECU's cycle sequence, with its cycle request set. The cycle sequence the
gateway first hears is where the count stands, not a request; so is the one after a RESET, and the one
of an ECU that comes back after a silence. A start that a fault met is spent.

    interlock = StartInterlock(sequencer)
    interlock.on_ecu(cycle_seq, cycle_request, rejoined)     # each ECU status frame
    interlock.on_reset(t)                                    # the ECU's reset sequence moved on
    interlock.update(t, verdict)                             # each tick, after the supervisor
    interlock.begin_if_due(t, verdict, positions)            # a START begins its cycle when it may

The rules are the numba kernels `interlock_*` below, over `StartInterlock.kernel_state`: the sequencer's
(gateway/sequencer.py, which the interlock drives), the drive chain's one tuple (gateway/drive_state.py). The
Python methods call them, then log what they did from the event bits (II_EVENTS).
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway import drive_state as _drive_state, sequencer as _sequencer
from gateway.drive_state import forget_stale_caches
from gateway.drive_state import (II_ARMED, II_ARMED_BY, II_CYCLE_SEQ, II_DISARMS, II_EVENTS, II_HAS_CYCLE_SEQ,
                                 II_HAS_START_REQUEST, II_START_REQUEST, II_WHY, II_WHY_FAULT)
from gateway.sequencer import (WHY_FAULT, WHY_NO_START, WHY_NONE, WHY_NOT_ENABLED, WHY_RESET, WHY_TEXT, WHY_TEXTS,
                               sequencer_abort, sequencer_may_start, sequencer_moving, sequencer_start, why_text)

forget_unloadable_caches(__file__)     # a cache written before a class it names moved
forget_stale_caches(__file__, _drive_state.__file__, _sequencer.__file__)     # or older than a module it inlines

log = logging.getLogger("exhil.gateway")

# event bits (II_EVENTS)
EV_ARMED, EV_NEUTRAL, EV_DISARMED = 1, 2, 4


@njit(cache=True, nogil=True)
def interlock_on_ecu(state, seq, cycle_request, rejoined) -> None:
    """The ECU's cycle sequence and request (cleared: the start was withdrawn before it began)."""
    ii = state[0]
    if not ii[II_HAS_CYCLE_SEQ] or rejoined:
        ii[II_CYCLE_SEQ], ii[II_HAS_CYCLE_SEQ] = seq, 1          # where the count stands: no request
        ii[II_HAS_START_REQUEST] = 0
    elif not cycle_request:
        ii[II_HAS_START_REQUEST] = 0
    elif seq != ii[II_CYCLE_SEQ]:
        ii[II_START_REQUEST], ii[II_HAS_START_REQUEST] = seq, 1


@njit(cache=True, nogil=True)
def interlock_request(state, seq) -> None:
    """A START given here (a dry run starts its cycle by itself)."""
    ii = state[0]
    ii[II_START_REQUEST], ii[II_HAS_START_REQUEST] = seq, 1


@njit(cache=True, nogil=True, inline="always")
def interlock_disarm(state, why, fault, t) -> None:
    """To neutral until a new START: an approach or a cycle under way aborts (why: a WHY_* code)."""
    ii = state[0]
    if not sequencer_abort(state, why, fault, t) and ii[II_ARMED]:
        ii[II_EVENTS] |= EV_NEUTRAL
    ii[II_ARMED], ii[II_WHY], ii[II_WHY_FAULT] = 0, why, fault
    ii[II_DISARMS] += 1
    ii[II_EVENTS] |= EV_DISARMED


@njit(cache=True, nogil=True)
def interlock_on_reset(state, t) -> None:
    """The ECU's RESET: disarmed, and the starts before it are spent."""
    interlock_disarm(state, np.int64(WHY_RESET), np.int64(0), t)   # (typed int64: no literal variant)
    ii = state[0]
    ii[II_HAS_CYCLE_SEQ], ii[II_HAS_START_REQUEST] = 0, 0


@njit(cache=True, nogil=True, inline="always")
def interlock_update(state, t, fault, enabled) -> None:
    """A START arms the gateway while the ECU enables it; a fault (its code, 0: none), the ECU leaving
    AUTO (or its heartbeat, or an E-stop) disarms it, and a start that a fault met is spent."""
    ii = state[0]
    if fault:
        if ii[II_ARMED] or sequencer_moving(state):
            interlock_disarm(state, np.int64(WHY_FAULT), fault, t)
        if ii[II_HAS_START_REQUEST]:
            ii[II_CYCLE_SEQ], ii[II_HAS_CYCLE_SEQ] = ii[II_START_REQUEST], 1
            ii[II_HAS_START_REQUEST] = 0
    elif not enabled:
        if ii[II_ARMED]:
            interlock_disarm(state, np.int64(WHY_NOT_ENABLED), np.int64(0), t)
    elif not ii[II_ARMED] and ii[II_HAS_START_REQUEST]:
        ii[II_ARMED], ii[II_WHY], ii[II_WHY_FAULT] = 1, WHY_NONE, 0
        ii[II_ARMED_BY] = ii[II_START_REQUEST]
        ii[II_EVENTS] |= EV_ARMED


@njit(cache=True, nogil=True, inline="always")
def interlock_begin_if_due(state, t, may_move, positions) -> None:
    """The START that armed the gateway begins its cycle (after the start delay, not during one)."""
    ii = state[0]
    if ii[II_ARMED] and ii[II_HAS_START_REQUEST] and may_move and sequencer_may_start(state, t):
        ii[II_CYCLE_SEQ], ii[II_HAS_CYCLE_SEQ] = ii[II_START_REQUEST], 1
        ii[II_HAS_START_REQUEST] = 0
        sequencer_start(state, t, positions)


class StartInterlock:
    def __init__(self, sequencer):
        self.sequencer = sequencer
        self.kernel_state = sequencer.kernel_state
        self._ii = ii = self.kernel_state[0]
        ii[II_WHY] = WHY_NO_START
        self._why_text: tuple[int, str] | None = None      # (disarm count, its text) made by a wrapper
        self._warm_up()

    def _warm_up(self) -> None:
        """numba loads the kernels from its cache (or compiles them) at their first call: here, on copies,
        the ones the node calls from its loop (on the ECU's frames); the tick's are the drive's."""
        st = tuple(a.copy() for a in self.kernel_state)
        interlock_on_ecu(st, 0, False, True)
        interlock_request(st, 1)
        interlock_on_reset(st, 1.0)

    # ---------------------------------------------------------------- the state, as its readers see it
    @property
    def armed(self) -> bool:
        return bool(self._ii[II_ARMED])

    @property
    def cycle_seq(self) -> int | None:
        """The ECU cycle sequence taken: run, or found at joining."""
        ii = self._ii
        return int(ii[II_CYCLE_SEQ]) if ii[II_HAS_CYCLE_SEQ] else None

    @property
    def start_request(self) -> int | None:
        """A START seen, not yet begun."""
        ii = self._ii
        return int(ii[II_START_REQUEST]) if ii[II_HAS_START_REQUEST] else None

    @property
    def disarmed_why(self) -> str:
        ii = self._ii
        own = self._why_text
        return why_text(int(ii[II_WHY]), int(ii[II_WHY_FAULT]),
                        own[1] if own is not None and own[0] == ii[II_DISARMS] else None)

    # ---------------------------------------------------------------- the rules (the kernels)
    def on_ecu(self, seq: int | None, cycle_request: bool, rejoined: bool) -> None:
        """The ECU's cycle sequence and request (cleared: the start was withdrawn before it began)."""
        if seq is None:
            return
        interlock_on_ecu(self.kernel_state, int(seq), bool(cycle_request), bool(rejoined))

    def request(self, seq: int) -> None:
        """A START given here (a dry run starts its cycle by itself)."""
        interlock_request(self.kernel_state, int(seq))

    def on_reset(self, t: float) -> None:
        interlock_on_reset(self.kernel_state, float(t))
        self.report(t)

    def update(self, t: float, verdict) -> None:
        """A START arms the gateway while the ECU enables it; a fault, the ECU leaving AUTO (or its
        heartbeat, or an E-stop) disarms it, and a start that a fault met is spent."""
        interlock_update(self.kernel_state, float(t), int(verdict.fault), bool(verdict.enabled))
        self.report(t, verdict)

    def begin_if_due(self, t: float, verdict, positions) -> None:
        """The START that armed the gateway begins its cycle (after the start delay, not during one)."""
        interlock_begin_if_due(self.kernel_state, float(t), bool(verdict.may_move),
                               np.ascontiguousarray(positions, dtype=np.float64))
        self.report(t, verdict)

    def disarm(self, why: str, t: float) -> None:
        code = next((c for c, text in WHY_TEXTS.items() if text == why), WHY_TEXT)
        interlock_disarm(self.kernel_state, code, 0, float(t))
        self.report(t, why=why)

    def report(self, t: float, verdict=None, why: str | None = None) -> None:
        """What the kernels did, as before them: the log lines (here and the sequencer's, in the order they
        happened); `verdict`: the one a fault disarmed on (its text), `why`: a disarm's text from Python."""
        ii = self._ii
        events = ii[II_EVENTS]
        if events:
            ii[II_EVENTS] = 0
            if events & EV_DISARMED:
                if why is None and verdict is not None and ii[II_WHY] == WHY_FAULT:
                    why = f"{verdict.fault.name}: {verdict.reason}"
                if why is not None:
                    self._why_text = (int(ii[II_DISARMS]), why)
            if events & EV_ARMED:
                log.info("START %d seen at t=%.3f s: the valves may move", ii[II_ARMED_BY], t)
            if events & EV_NEUTRAL:
                log.info("valves to neutral at t=%.3f s until a new START: %s", t, self.disarmed_why)
        self.sequencer.report(t, why)
