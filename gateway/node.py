"""The gateway node: wires its parts to the bus. Each tick (`step(t)`): read -> supervise -> update ->
write -> observe:
  read       the positions and the ECU's status, decoded as they arrive (inputs.py)
  supervise  fresh, plausible, enabled? (supervisor.py)
  update     the START interlock, the dig cycle's phases, the control math (drive.py: interlock.py,
             sequencer.py, core.py; a jog, jog.py, replaces the controller's command)
  write      the valve command frame (neutral, enable off, when it may not drive) and the status
             frame, its heartbeat (outputs.py)
  observe    the cycle's recording (recording.py), a sample to telemetry (never blocking)
Its parts are built by assembly.py (the bus-free simulation, exhil/running/sim.py, builds the same) and meet
through per-tick records (records.py): the measurements, the verdict, the command, the status. What
differs between kinds of machine is its machine adapter (machine_adapter.py, chosen by the profile).
Its account of itself is account.py. It knows neither its bus nor its clock: `run(clock)` calls `step`
at each tick the clock gives; in lockstep the clock waits on `lockstep_trigger` (the plant's next tick).
"""

from __future__ import annotations

import logging
import math
import time

import can

from dbc.codec import BusContract
from exhil_lib.node_runtime import NodeRuntime
from gateway import account
from gateway.assembly import build_parts
from gateway.feedforward import VelocityFeedforward
from gateway.recording import CycleRecording
from gateway.records import GatewayStatus
from gateway.sequencer import CycleTable
from gateway.stats import LoopStats

log = logging.getLogger("exhil.gateway")


class GatewayNode(NodeRuntime):
    name = "gateway"
    lockstep_waits_for = "position frames from the plant"
    reads_between_ticks = True      # its tick finds the positions decoded (NodeRuntime)

    def __init__(self, bus: can.BusABC, contract: BusContract, profile, machine, controller,
                 table: CycleTable, *, feedforward: VelocityFeedforward | None = None,
                 start_delay: float = 0.1, telemetry=None, max_ticks: int | None = None,
                 transmit: bool = True, mode: str = "normal"):
        super().__init__(bus, contract, profile.timing)
        self.profile, self.controller, self.table, self.start_delay = profile, controller, table, start_delay
        self.telemetry = telemetry.bind(self) if telemetry is not None else None
        # bring-up modes: "normal"; "listen-only" (decode and supervise, never transmit, never drive);
        # "dry-run" (compute the commands as if enabled, run the dig cycle, transmit nothing)
        if mode not in ("normal", "listen-only", "dry-run"):
            raise ValueError(f"gateway mode {mode!r}: normal, listen-only or dry-run")
        self.mode = mode
        self.transmit = transmit and mode == "normal"
        self.wake_early = profile.timing.wake_early      # the gateway's deadlines are the ones that matter
        self.record = CycleRecording(table.n, self.period)
        parts = build_parts(profile, contract, machine, controller, table, feedforward, start_delay=start_delay,
                            on_cycle_begin=self.record.clear, dry_run=mode == "dry-run")
        self.parts = parts
        self.supervisor, self.sequencer, self.interlock = parts.supervisor, parts.sequencer, parts.interlock
        self.core, self.drive, self.adapter = parts.core, parts.drive, parts.adapter
        self.inputs, self.outputs, self.strokes = parts.inputs, parts.outputs, parts.strokes
        self.measurements, self.command = parts.measurements, parts.command     # the tick's records
        self.status_record = GatewayStatus()                                    # what its status frame says
        self._dry_run_started = mode != "dry-run"
        self._ecu_auto = parts.inputs.ecu_auto       # the ECU's mode value that is AUTO
        self._normal, self._update = mode == "normal", parts.update
        # the adapter's per-tick steps, decided now: None where it does nothing (a plain CAN machine)
        self._before_verdict, self._after_commands = self.adapter.tick_steps()
        self._tick = 0
        self.overrun_log: list[tuple[int, int]] = []
        cap = max_ticks if max_ticks is not None else table.n + int(5.0 / self.period)
        self.stats = LoopStats(self.period, cap)
        self.inputs.route(self.inbox)
        # its own transmit identifiers, watched: a frame on one that it did not send is a fault
        if self.transmit:
            self._echo = self.inputs.watch_own(self.inbox, self.own_frames(), self.inbox.echoes_own)

    def own_frames(self) -> list[tuple[int, bool]]:
        """(id, extended) of every frame the gateway sends in its loop: valve commands, its status, the
        machine adapter's frames after the commands (a SYNC)."""
        out = [(codec.frame_id, codec.message.is_extended_frame) for codec, _, _ in self.outputs.valve_frames]
        if self.contract.has_role("gateway.state"):
            codec = self.contract.codec_for_role("gateway.state")
            out.append((codec.frame_id, codec.message.is_extended_frame))
        out += [(m.arbitration_id, m.is_extended_id) for m in self.adapter.frames_after_commands]
        return sorted(set(out))

    _echo = None             # what it sent, by identifier, on a bus that hands it back (watch_own)

    def send(self, msg: can.Message) -> bool:
        echo = self._echo
        if echo is not None:                 # an echoing bus (udp_multicast): what comes back is its own
            sent = echo.get((msg.arbitration_id, msg.is_extended_id))
            if sent is not None:
                sent.append(msg.data)
        return NodeRuntime.send(self, msg)

    # ------------------------------------------------------------------ read (gateway/inputs.py)
    def _on_frame(self, frame, msg, now: float) -> None:
        self.inputs.on_frame(frame, msg, now)

    def resync(self) -> None:
        self.inputs.resync()

    def now(self) -> float:
        """The node's time for stamping frames. In lockstep behind the plant (a gateway that joins a plant
        running on alone, or one that fell behind and takes its newest tick) a frame read after the
        plant's tick k belongs to tick k at least, not to the gateway's own last tick: else the positions
        it reads on its way to the newest tick look as old as the ticks it skipped (a SENSOR_TIMEOUT at
        the join). In step with the plant the two are the same tick, so nothing changes there."""
        t = NodeRuntime.now(self)
        if self.clock is not None and self.clock.kind == "lockstep":
            tick = self.inputs.sim_tick.value * self.period
            if tick > t:
                return tick
        return t

    def lockstep_trigger(self, timeout: float):
        """Block reading the bus until the plant's next tick is complete (its sim.tick frame, sent
        after the positions); returns the tick number. Before the first tick the gateway keeps
        announcing itself: the plant starts once it has heard the gateway and the ECU."""
        inputs = self.inputs
        meas = self.measurements
        ready = lambda: inputs.sim_new and meas.ecu_time > -math.inf  # noqa: E731
        idle = self.start if self._tick == 0 else None
        if not self.inbox.wait(ready, self.now, timeout, idle=idle):
            return False
        # a gateway that joins a plant running on alone finds a backlog: take the newest tick
        self.inbox.drain(self.now())
        inputs.sim_new = False
        return inputs.sim_tick.value

    def deadline_phase(self) -> float | None:
        return 0.0 if self.timing.plant_lead > 0 else None     # the grid the plant leads on

    # ------------------------------------------------------------------ tick
    def step(self, t: float) -> None:
        t_begin = time.perf_counter()
        self._t = t
        if not self.read_before_tick:     # read (in real time the wait for this deadline has read it all)
            self.inbox.drain(t)
        parts, meas, cmd, outputs = self.parts, self.measurements, self.command, self.outputs
        if self._before_verdict is not None:         # ... and the machine's devices' faults latch
            self._before_verdict(t, parts.supervisor)
        if self._normal:                                                   # supervise, update
            driving = self._update(t, t - meas.ecu_time, meas.ecu_mode == self._ecu_auto and meas.ecu_enable,
                                   meas.ecu_estop, self.overruns)
        else:
            if not self._dry_run_started:        # a dry run starts its cycle by itself at its first tick
                self._dry_run_started = True
                parts.interlock.request(meas.ecu_cycle_seq or 0)
            if self.mode == "dry-run":           # it computes as if enabled
                driving = parts.update(t, 0.0, True, False, self.overruns)
            else:
                driving = parts.update(t, t - meas.ecu_time, False, meas.ecu_estop, self.overruns)
        if not driving:
            self.stats.neutral_ticks += 1

        # write. A fault latched (or cleared) goes out in its own tick, not at the next status slot. In
        # lockstep the status goes first (the plant moves on as soon as the command arrives); in real
        # time the valve frame does (the actuation does not wait for a status frame)
        status_due = outputs.status_due(self._tick, parts.supervisor.fault_code)
        if status_due and not self._valves_first:
            self._send_status(cmd.reported_cycle_time)
        self._send_valves(cmd.command if driving else None)
        t_valves = time.perf_counter()
        if status_due and self._valves_first:
            self._send_status(cmd.reported_cycle_time)

        # observe
        if cmd.phase == "cycle":
            self.record.record(cmd.index, cmd.reference, meas.tick_position, cmd.command)
        if self.telemetry is not None:
            self.telemetry.offer(self, t, t_begin, cmd.cycle_time, cmd.reference, cmd.ref_velocity,
                                 cmd.command, driving)
        self._tick += 1
        self.stats.ticks += 1
        # the tick, from its deadline (real time; on perf_counter's scale) to its valve frame sent
        deadline = self._deadline
        self.stats.add(time.perf_counter() - t_begin, t_valves - (deadline if deadline is not None else t_begin))

    def _send_valves(self, command) -> None:
        if self.transmit:
            send = self.send
            for msg in self.outputs.valves(command):
                send(msg)
            if self._after_commands is not None:               # the machine's frames after them (a SYNC)
                self._after_commands(self._t, send)

    def _send_status(self, cycle_time: float) -> None:
        """The node's status frame as it stands: state, latched fault, the cycle time (0 outside a cycle),
        overruns, and the last tick's load in % of the period."""
        sup = self.supervisor
        if not self.transmit:
            self.outputs.status_skipped(sup.fault_code)
            return
        st, stats = self.status_record, self.stats
        st.state, st.fault, st.fault_joint, st.cycle_time = self.state, sup.fault_code, sup.fault_joint, cycle_time
        st.overruns = self.overruns
        st.load = 100.0 * (stats.compute[stats.n - 1] / self.period) if stats.n else 0.0
        st.reset_seq = self.measurements.ecu_reset_seq or 0
        for msg in self.outputs.status_of(st):
            self.send(msg)

    def send_neutral(self) -> None:
        """One neutral, enable-off valve frame (the valves also time out on their own)."""
        self._send_valves(None)

    def bring_up(self) -> None:
        """Before the loop, the machine's devices configured and started by its adapter (a refusal: one
        line with its fault code). A listen-only or dry-run gateway transmits nothing: it brings up
        nothing and configures nothing; the devices stay as they are, and it only watches."""
        if self.transmit and self.adapter.bring_up(self.bus, self.send) is not None:
            self.inbox.discard_pending()          # what a bring-up (its report) left queued

    def finish(self) -> None:
        """On the way out: the last status, with any latched fault, then one neutral valve frame (and the
        machine adapter's shutdown: its devices stopped)."""
        self._send_status(0.0)
        self.send_neutral()
        if self.transmit:
            self.adapter.shutdown(self.bus, self.send)

    def on_send_error(self, msg: can.Message, exc: Exception) -> None:
        self.supervisor.bus_error(exc)          # the supervisor latches BUS_ERROR and says why

    def attach_log(self, frame_log) -> None:
        """Log every frame this node handles and sends (exhil/judging/framelog.py); `exhil replay` reads it."""
        self.frame_log = frame_log
        self.inbox.frame_log = frame_log

    # ------------------------------------------------------------------ what telemetry reads
    @property
    def tick(self) -> int:
        """Ticks run so far; during a tick, that tick's index (from 0)."""
        return self._tick

    @property
    def state(self) -> str:
        """INIT until the ECU has been heard; then FAULT, ACTIVE (JOG) or STANDBY."""
        if self.measurements.ecu_time == -math.inf:
            return "INIT"
        state = self.supervisor.state_name(self.command.driving)
        return "JOG" if state == "ACTIVE" and self.drive.jog is not None else state

    def announce(self) -> None:
        """Before the first tick: read what has arrived (the ECU), then announce the gateway's state."""
        self.inbox.drain(self.now())
        self.start()

    # ------------------------------------------------------------------ run
    overruns = 0

    def start(self) -> None:
        """Announce the gateway on the bus before the first tick (peers wait for a first heartbeat)."""
        self._send_status(0.0)

    def run(self, clock, *, until_cycle_done: bool = True, max_time: float | None = None, stop=None,
            every=None, every_s: float = 1.0) -> None:
        """Tick on `clock` until the cycle is done (or `max_time`, or `stop()`); `every(node, t)` is
        called about every `every_s` of node time, outside the tick (a live view)."""
        self._until_cycle_done, self._max_time = until_cycle_done, max_time
        self._every, self._every_s, self._next_view = every, every_s, 0.0
        super().run(clock, stop)

    _deadline = None

    _valves_first = False      # real time: the valve frame before the status frame (set by use_clock)

    def use_clock(self, clock) -> None:
        super().use_clock(clock)
        self._valves_first = clock.kind == "realtime"

    def before_step(self, t: float) -> None:
        clock = self.clock
        if clock.kind == "realtime":
            self._deadline = clock.deadline_perf()
        if clock.overruns != self.overruns:
            self.overrun_log.append((self._tick, clock.overruns))   # for an exact replay
        self.overruns = clock.overruns

    def after_step(self, t: float) -> bool:
        if self._every is not None and t >= self._next_view:
            self._every(self, t)
            self._next_view = t + self._every_s
        if self.drive.jog is not None and self.drive.jog.done:
            return False
        seq = self.sequencer
        if self._until_cycle_done and (seq.cycle_done or seq.cycle_aborted or self.supervisor.fault_code):
            return False
        return self._max_time is None or t < self._max_time

    # ------------------------------------------------------------------ results (gateway/account.py)
    status = account.status
    config = account.config
    report = account.report
    why_no_result = account.why_no_result

    metrics = account.metrics
    loop_summary = account.loop_summary
    recording = account.recording
