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
"""

from __future__ import annotations

import logging

log = logging.getLogger("exhil.gateway")


class StartInterlock:
    def __init__(self, sequencer):
        self.sequencer = sequencer
        self.armed = False
        self.cycle_seq: int | None = None          # the ECU cycle sequence taken: run, or found at joining
        self.start_request: int | None = None      # a START seen, not yet begun
        self.disarmed_why = "no START seen yet"

    def on_ecu(self, seq: int | None, cycle_request: bool, rejoined: bool) -> None:
        """The ECU's cycle sequence and request (cleared: the start was withdrawn before it began)."""
        if seq is None:
            return
        if self.cycle_seq is None or rejoined:
            self.cycle_seq, self.start_request = seq, None      # where the count stands: no request
        elif not cycle_request:
            self.start_request = None
        elif seq != self.cycle_seq:
            self.start_request = seq

    def request(self, seq: int) -> None:
        """A START given here (a dry run starts its cycle by itself)."""
        self.start_request = seq

    def on_reset(self, t: float) -> None:
        self.disarm("ECU reset", t)
        self.cycle_seq, self.start_request = None, None     # starts before it are spent

    def update(self, t: float, verdict) -> None:
        """A START arms the gateway while the ECU enables it; a fault, the ECU leaving AUTO (or its
        heartbeat, or an E-stop) disarms it, and a start that a fault met is spent."""
        if verdict.fault:
            if self.armed or self.sequencer.moving:
                self.disarm(f"{verdict.fault.name}: {verdict.reason}", t)
            if self.start_request is not None:
                self.cycle_seq, self.start_request = self.start_request, None
        elif not verdict.enabled:
            if self.armed:
                self.disarm("the ECU no longer enables the valves (not AUTO, E-stop or heartbeat lost)", t)
        elif not self.armed and self.start_request is not None:
            self.armed, self.disarmed_why = True, ""
            log.info("START %d seen at t=%.3f s: the valves may move", self.start_request, t)

    def begin_if_due(self, t: float, verdict, positions) -> None:
        """The START that armed the gateway begins its cycle (after the start delay, not during one)."""
        if self.armed and self.start_request is not None and verdict.may_move and self.sequencer.may_start(t):
            self.cycle_seq, self.start_request = self.start_request, None
            self.sequencer.start(t, positions)

    def disarm(self, why: str, t: float) -> None:
        if not self.sequencer.abort(why, t) and self.armed:
            log.info("valves to neutral at t=%.3f s until a new START: %s", t, why)
        self.armed, self.disarmed_why = False, why
