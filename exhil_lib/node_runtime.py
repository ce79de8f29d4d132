"""What every node is made of: one bus, the contract, an inbox, one send path, a clock, `run(clock)`.

    class MyNode(NodeRuntime):
        name = "my-node"
        lockstep_waits_for = "what the lockstep trigger reads the bus for"
        def _on_frame(self, frame, msg, now): ...     # each frame the inbox decodes, in arrival order
        def step(self, t): ...                         # one tick
        def lockstep_trigger(self, timeout): ...       # lockstep only: block until the next tick's data

    node.run(clock)            # or, composed by hand (one process, lockstep): node.use_clock(clock); node.step(t)

`run` is one thread, with the garbage collector out of the loop (`frozen_heap`). In real time it waits for each deadline by reading the bus
(`Inbox.read_until`): the frames that arrive between ticks are decoded and handed to the node as they
come, in that thread, so nothing else in the process takes the GIL from the loop and the tick finds them
done. In lockstep the clock's trigger reads the bus. The clock also decides how long a send may wait:
half a period in real time (a frame that cannot leave is counted, never waited for), and long in
lockstep (a full socket buffer delays a frame, never loses it).
"""

from __future__ import annotations

import contextlib
import gc
import logging

import can

from exhil_lib.busio import Inbox, kernel_drops, queue_full, send_frame
from exhil_lib.clock import LOCKSTEP_SEND_TIMEOUT

log = logging.getLogger("exhil.node")

REALTIME_SEND_TIMEOUT = 0.0005      # s: half a period at 1 kHz


@contextlib.contextmanager
def frozen_heap():
    """The collector out of the loop: a full collection, then everything alive moves to the permanent
    generation (gc.freeze) and the collector is off while the loop runs. Reference counting still frees
    the loop's garbage at once (it makes no cycles: hil_tests/test_loop_memory.py); what cyclic garbage
    there is waits for the end of the run, where a collection cannot delay a deadline."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def send_timeout_for(clock) -> float:
    return LOCKSTEP_SEND_TIMEOUT if getattr(clock, "kind", "realtime") == "lockstep" else REALTIME_SEND_TIMEOUT


class NodeRuntime:
    name = "node"
    lockstep_waits_for = "the next tick"
    wake_early = 0.0        # s before each real-time deadline the node polls the bus instead of sleeping
    # Real time: True, the node waits on the bus between ticks and handles each frame as it comes (the
    # gateway: its tick finds the positions decoded). False, it sleeps on a timer and reads what arrived
    # at its tick (the plant, the ECU: they act only at their deadlines). A node blocked on the socket is
    # woken by every frame, and the sender pays for each wake-up inside its send (udp_multicast: ~20 us
    # a sleeping receiver here), so only the node that gains from it waits there.
    reads_between_ticks = False
    read_before_tick = False          # set by `run`: the loop has read the bus up to each deadline

    def __init__(self, bus: can.BusABC, contract, timing):
        self.bus = bus
        self.contract = contract
        self.timing = timing
        self.period = timing.period
        self.inbox = Inbox(bus, contract, self._on_frame)
        self.inbox.on_backlog_dropped = self.resync
        # a frame that came this long after the node's last tick came while it was stalled longer than its
        # valves wait for a command (they are at neutral): its receivers resynchronise (Inbox.stall_after)
        self.inbox.stall_after = timing.valve_timeout
        self.frames_out = 0
        self.send_errors = 0
        self.send_timeout = REALTIME_SEND_TIMEOUT
        self.clock = None
        self.frame_log = None          # exhil.judging.framelog: every frame handled and sent (gateway, --log)
        self._t = 0.0                  # the current tick's time (frame-log stamps)

    # ---------------------------------------------------------------- clock
    def use_clock(self, clock) -> None:
        """Run on `clock` (what `run` does first; compositions that step nodes by hand call it)."""
        self.clock = clock
        self.send_timeout = send_timeout_for(clock)
        # real time: each frame stamped with when it arrived (the kernel's receive time), not when the
        # loop got round to reading it; lockstep: with simulated time (the same frames on the same tick)
        self.inbox.use_receive_times(getattr(clock, "kind", "realtime") == "realtime")
        if self.frame_log is not None and getattr(clock, "kind", "realtime") == "realtime":
            self.frame_log.use_wall_clock()

    def resync(self) -> None:
        """The frames before now were dropped unread (a backlog): every receiver of the node starts a new
        counter sequence with the next frame, as after a silence (E2E's NODATA), not a jump from the last
        frame it read. Nodes with receivers override it."""

    def now(self) -> float:
        """The node's time on its clock (frames read between ticks are stamped with it)."""
        return self.clock.now() if self.clock is not None else 0.0

    def deadline_phase(self) -> float | None:
        """Real time: where this node's deadlines lie on the host's grid of periods (s), or None to tick
        from whenever it starts (the profile's timing.plant_lead places the plant before the gateway)."""
        return None

    # ---------------------------------------------------------------- sending
    def send(self, msg: can.Message) -> bool:
        """One frame out (a full transmit queue is waited for up to the send timeout). A frame that
        cannot leave is counted and reported (`on_send_error`), never raised into the loop."""
        ok = True
        try:
            self.bus.send(msg, self.send_timeout)
        except (can.CanError, OSError) as exc:
            try:
                if not queue_full(exc):
                    raise
                send_frame(self.bus, msg, self.send_timeout)        # a full queue: wait for it
            except (can.CanError, OSError) as exc2:
                self.send_errors += 1
                self.on_send_error(msg, exc2)
                ok = False
        if ok:
            self.frames_out += 1
        if self.frame_log is not None:
            self.frame_log.tx(msg, self._t)
        return ok

    def on_send_error(self, msg: can.Message, exc: Exception) -> None:
        if self.send_errors == 1 or self.send_errors % 1000 == 0:
            log.warning("%s: could not send 0x%X (%d send errors so far): %s: %s", self.name, msg.arbitration_id,
                        self.send_errors, type(exc).__name__, exc)

    # ---------------------------------------------------------------- the loop
    def start(self) -> None:
        """Before the first tick (announce on the bus: peers wait for a first frame)."""

    def before_step(self, t: float) -> None:
        """In `run`, just before each tick (after the clock's wait)."""

    def step(self, t: float) -> None:
        raise NotImplementedError

    def after_step(self, t: float) -> bool:
        """After each tick of `run`: False ends the run."""
        return True

    def finish(self) -> None:
        """On the way out of `run`, whatever ended it."""

    def lockstep_trigger(self, timeout: float):
        raise NotImplementedError

    def run(self, clock, stop=None) -> None:
        """Tick on `clock` until `stop()` or `after_step` says so (one thread; see the module doc)."""
        self.use_clock(clock)
        # what queued up while the node was being built is stale (and a receive buffer that overflowed
        # meanwhile would read as a counter gap): dropped by its receive times (Inbox.discard_pending)
        stale = self.inbox.discard_pending()
        if stale or self.inbox.drops_at_start:
            log.info("%s: %d frames that queued before its loop dropped as stale; the kernel dropped %s at its "
                     "socket meanwhile", self.name, stale, self.inbox.drops_at_start)
        self.start()
        idle = None
        if clock.kind == "realtime":
            from exhil_lib.rt import minimal_timer_slack
            minimal_timer_slack()          # wake at the deadline, not up to 50 us after it
        if clock.kind == "realtime" and self.reads_between_ticks:
            wall, now, inbox = clock.wall, clock.now, self.inbox
            poll = self.wake_early
            idle = lambda deadline: inbox.read_until(deadline, wall, now, poll)  # noqa: E731
            # what arrived before the deadline is handled: a read at the tick would find nothing but
            # cost a syscall (a frame a few us late is read after the tick, as one that came later)
            self.read_before_tick = True
        try:
            with frozen_heap():
                clock.start()
                self.inbox.last_tick = clock.now()      # the loop's start, as its tick -1
                if self.frame_log is not None and clock.kind == "realtime":
                    self.frame_log.align(clock.wall_epoch())     # its stamps: wall times from now on
                inbox = self.inbox
                while stop is None or not stop():
                    t = clock.wait(idle)
                    self.before_step(t)
                    self.step(t)
                    # frames that come long after this tick came while the node stalled (the gateway reads
                    # them between ticks, the plant and the ECU at their next tick)
                    inbox.last_tick = t
                    if not self.after_step(t):
                        break
        finally:
            self.read_before_tick = False
            self.inbox.drops_at_end = kernel_drops(self.bus)
            self.finish()
