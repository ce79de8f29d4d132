"""The gateway node: wires its parts to the bus. Each tick (`step(t)`): read -> supervise -> update ->
write -> observe:
  read       the positions and the ECU's status, decoded as they arrive (inputs.py)
  supervise  fresh, plausible, enabled? (supervisor.py)
  update     the START interlock, the dig cycle's phases, the control math (drive.py: interlock.py,
             sequencer.py, core.py; a jog, jog.py, replaces the controller's command)
  write      the valve command frame (neutral, enable off, when it may not drive) and the status
             frame, its heartbeat (outputs.py)
  observe    the cycle's recording (recording.py), a sample to telemetry (never blocking)
Its account of itself is account.py. It knows neither its bus nor its clock: `run(clock)` calls `step`
at each tick the clock gives; in lockstep the clock waits on `lockstep_trigger` (the plant's next tick).
"""

from __future__ import annotations

import logging
import math
import time

import can
import numpy as np

from dbc.codec import BusContract
from exhil_lib.node_runtime import NodeRuntime
from exhil_lib.machine import JOINTS
from gateway import account
from gateway.canopen_loop import CanopenGateway, bring_up_devices
from gateway.core import ControlCore
from gateway.drive import Drive
from gateway.feedforward import ValveOutputStage, VelocityFeedforward
from gateway.inputs import GatewayInputs
from gateway.interlock import StartInterlock
from gateway.outputs import GatewayOutputs
from gateway.recording import CycleRecording
from gateway.sequencer import CycleTable, Sequencer
from gateway.stats import LoopStats
from gateway.supervisor import Limits, Supervisor

log = logging.getLogger("exhil.gateway")


class _AdapterShim:
    # h23g's gateway/machine_adapter.py replaces this at merge: the members exhil/running/run.py calls
    def __init__(self, canopen):
        self._canopen = canopen
        self.name = "can" if canopen is None else "canopen"
        self.start_waits_for_positions = canopen is None     # a CANopen machine's sensors send on SYNC only

    def peers_before_bring_up(self) -> set[int]:
        from dbc.canopen_map import HEARTBEAT_BASE
        return set() if self._canopen is None else {HEARTBEAT_BASE + n.node_id for n in self._canopen.cfg.nodes}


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
        self.strokes = np.array([machine.cylinders[j].stroke for j in JOINTS])
        self.supervisor = Supervisor(profile.timing, self.strokes, Limits.from_profile(profile))
        self.wake_early = profile.timing.wake_early      # the gateway's deadlines are the ones that matter
        self.positions = np.full(3, np.nan)           # measured positions, m (the arrays, per tick)
        self.position_time = np.full(3, -np.inf)      # when each arrived, on the node's clock

        self.record = CycleRecording(table.n, self.period)
        self.sequencer = Sequencer(table, start_delay, on_cycle_begin=self.record.clear)
        # motion needs a START seen after joining and after the last RESET (gateway/interlock.py)
        self.interlock = StartInterlock(self.sequencer)
        self.core = ControlCore(controller, feedforward or VelocityFeedforward(machine, "velocity"),
                                ValveOutputStage(profile.valves))
        self.drive = Drive(self.supervisor, self.sequencer, self.interlock, self.core, self.strokes)
        self.canopen = co = CanopenGateway.for_profile(profile, contract)     # a CANopen machine: canopen_loop.py
        self.adapter = _AdapterShim(co)       # h23g's gateway/machine_adapter.py replaces this at merge
        self.inputs = GatewayInputs(contract, profile, self.supervisor, self.interlock, dry_run=mode == "dry-run",
                                    canopen=co)
        self.outputs = GatewayOutputs(contract, self.period, self, co.after_commands() if co else ())
        self._tick = 0
        self.overrun_log: list[tuple[int, int]] = []
        cap = max_ticks if max_ticks is not None else table.n + int(5.0 / self.period)
        self.stats = LoopStats(self.period, cap)
        self.inputs.route(self.inbox)
        # its own transmit identifiers, watched: a frame on one that it did not send is a fault
        if self.transmit:
            self._echo = self.inputs.watch_own(self.inbox, self.own_frames(), self.inbox.echoes_own)

    def own_frames(self) -> list[tuple[int, bool]]:
        """(id, extended) of every frame the gateway sends in its loop: valve commands (a CANopen machine's
        set-point RPDOs), its status, a CANopen SYNC."""
        out = [(codec.frame_id, codec.message.is_extended_frame) for codec, _, _ in self.outputs.valve_frames]
        if self.contract.has_role("gateway.state"):
            codec = self.contract.codec_for_role("gateway.state")
            out.append((codec.frame_id, codec.message.is_extended_frame))
        out += [(m.arbitration_id, m.is_extended_id) for m in self.outputs.after_valves]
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
        ready = lambda: inputs.sim_new and inputs.ecu_time > -math.inf  # noqa: E731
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
        if self.canopen is not None:      # ... and the devices' faults latch
            self.canopen.tick(t, self.supervisor)
        inputs, drive, outputs = self.inputs, self.drive, self.outputs
        self.positions[:] = inputs.pos
        self.position_time[:] = inputs.pos_time
        ecu_age, ecu_enabled, estop = inputs.ecu_view(t, self.mode)
        verdict = self.supervisor.evaluate(t, inputs.pos, inputs.pos_time, ecu_age=ecu_age,  # supervise
                                           ecu_enabled=ecu_enabled, estop=estop, last_command=drive.command,
                                           overruns=self.overruns)
        driving = drive.update(t, verdict, self.positions)            # update (gateway/drive.py)
        if not driving:
            self.stats.neutral_ticks += 1

        # write. A fault latched (or cleared) goes out in its own tick, not at the next status slot. In
        # lockstep the status goes first (the plant moves on as soon as the command arrives); in real
        # time the valve frame does (the actuation does not wait for a status frame)
        status_due = outputs.status_due(self._tick, self.supervisor.fault_code)
        if status_due and not self._valves_first:
            outputs.send_status(drive.reported_cycle_time)
        self._send_valves(drive.command if driving else None)
        t_valves = time.perf_counter()
        if status_due and self._valves_first:
            outputs.send_status(drive.reported_cycle_time)

        # observe
        if self.sequencer.phase == "cycle":
            self.record.record(drive.index, drive.reference, self.positions, drive.command)
        if self.telemetry is not None:
            self.telemetry.offer(self, t, t_begin, drive.cycle_time, drive.reference, drive.ref_velocity,
                                 drive.command, driving)
        self._tick += 1
        self.stats.ticks += 1
        # the tick, from its deadline (real time; on perf_counter's scale) to its valve frame sent
        deadline = self._deadline
        self.stats.add(time.perf_counter() - t_begin, t_valves - (deadline if deadline is not None else t_begin))

    def _send_valves(self, command) -> None:
        if self.transmit:
            self.outputs.valves(command)

    def send_neutral(self) -> None:
        """One neutral, enable-off valve frame (the valves also time out on their own)."""
        self._send_valves(None)

    bring_up = bring_up_devices        # a CANopen machine's devices started (gateway/canopen_loop.py)

    def finish(self) -> None:
        """On the way out: the last status, with any latched fault, then one neutral valve frame (and a
        CANopen machine's nodes to pre-operational)."""
        self.outputs.send_status(0.0)
        self.send_neutral()
        if self.canopen is not None and self.transmit:
            self.canopen.shutdown(self.bus, self.send)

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
        if self.ecu_time == -math.inf:
            return "INIT"
        state = self.supervisor.state_name(self.drive.driving)
        return "JOG" if state == "ACTIVE" and self.drive.jog is not None else state

    def announce(self) -> None:
        """Before the first tick: read what has arrived (the ECU), then announce the gateway's state."""
        self.inbox.drain(self.now())
        self.start()

    # ------------------------------------------------------------------ run
    overruns = 0

    def start(self) -> None:
        """Announce the gateway on the bus before the first tick (peers wait for a first heartbeat)."""
        self.outputs.send_status(0.0)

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
        if self._until_cycle_done and (self.cycle_done or self.cycle_aborted or self.supervisor.fault_code):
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

    # what the drive decided, read by the shell, telemetry and tests (a jog is set here)
    jog = property(lambda self: self.drive.jog, lambda self, jog: setattr(self.drive, "jog", jog))
    driving = property(lambda self: self.drive.driving)           # False: the valves were neutral
    last_command = property(lambda self: self.drive.command)
    last_reference = property(lambda self: self.drive.reference)
    # the sequencer's state
    phase = property(lambda self: self.sequencer.phase)
    cycle_start = property(lambda self: self.sequencer.cycle_start)
    cycle_done = property(lambda self: self.sequencer.cycle_done)
    cycle_aborted = property(lambda self: self.sequencer.cycle_aborted)
    # ... the interlock's
    armed = property(lambda self: self.interlock.armed)
    cycle_seq = property(lambda self: self.interlock.cycle_seq)
    disarmed_why = property(lambda self: self.interlock.disarmed_why)
    # ... and what the inputs last heard from the ECU
    ecu_mode = property(lambda self: self.inputs.ecu_mode)
    ecu_enable = property(lambda self: self.inputs.ecu_enable)
    ecu_time = property(lambda self: self.inputs.ecu_time)
    ecu_cycle_seq = property(lambda self: self.inputs.ecu_cycle_seq)
