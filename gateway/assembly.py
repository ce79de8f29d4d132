"""The gateway's parts, built in one place: `GatewayNode` (gateway/node.py) wires them to a bus, the
bus-free simulation (exhil/running/sim.py) ticks them without frames. Both call `build_parts`, and both tick
them with `GatewayParts.update`.

    parts = build_parts(profile, contract, machine, controller, table, feedforward, start_delay=0.1)
    parts.measurements                  # the record the inputs (or the simulation) write (records.py)
    parts.update(t, ecu_age, ecu_enabled, estop, overruns)   # supervise, then the drive: True if driving
    parts.verdict, parts.command        # this tick's records: the supervisor's, the drive's
    parts.inputs, parts.outputs         # the frames in and out (frames=True): gateway/inputs.py, outputs.py

The parts meet through the records and through three sinks, set up here: the supervisor (every check
latches its fault there as it is read), the ECU's cycle sequence for the START interlock
(`on_ecu_cycle`), and the ECU's RESET (`on_ecu_reset`: the fault cleared, the START interlock disarmed).
No part holds the node.
"""

from __future__ import annotations

import numpy as np

from dbc.e2e import SequenceChecker
from exhil_lib import roles
from exhil_lib.machine import JOINTS
from gateway.core import ControlCore
from gateway.drive import Drive
from gateway.feedforward import ValveOutputStage, VelocityFeedforward
from gateway.inputs import GatewayInputs
from gateway.interlock import StartInterlock
from gateway.machine_adapter import gateway_adapter
from gateway.outputs import GatewayOutputs, status_every
from gateway.records import Measurements
from gateway.sequencer import CycleTable, Sequencer
from gateway.drive_state import DI_NONFINITE, II_EVENTS, SI_EVENTS
from gateway.supervisor import Limits, Supervisor
from exhil_lib.array_table import address_table, layout
from gateway.tick import DRIVE_LAYOUT, IO_LAYOUT, SUPERVISOR_LAYOUT, update_for


def counter_checks(contract, timing) -> dict:
    """The E2E counter check of each message, by name. A sender silent for longer than its timeout starts
    a new sequence (a sensor or an ECU that restarted); the plant's tick frame, the lockstep clock, is
    always compared with the last tick."""
    resync = {contract.message_for_role(r): timing.sensor_timeout for r in roles.POSITION}
    if contract.has_role(roles.ECU_MODE):
        resync[contract.message_for_role(roles.ECU_MODE)] = timing.heartbeat_timeout
    return {name: SequenceChecker(max_delta=timing.max_counter_delta, resync_after=resync.get(name))
            for name in contract.codecs}


class GatewayParts:
    __slots__ = ("supervisor", "sequencer", "interlock", "core", "drive", "adapter", "strokes", "measurements",
                 "verdict", "command", "status_every", "counter_checks", "inputs", "outputs", "_fused", "_fused_law", "_fused_layout",
                 "_fused_states", "_table", "_positions", "_position_time", "_feedback")

    def update(self, t: float, ecu_age: float, ecu_enabled: bool, estop: bool, overruns: int = 0) -> bool:
        """Supervise (the verdict), then the drive (the command): True if the valves follow it. A shipped
        law's tick is one compiled call (gateway/tick.py); a jog, or a law of another package, goes through
        the parts' methods (`update_by_parts`), which compute the same."""
        fused = self._fused
        law = self.core.controller
        if fused is None or self.drive.jog is not None or law is not self._fused_law:
            return self.update_by_parts(t, ecu_age, ecu_enabled, estop, overruns)
        meas, sup = self.measurements, self.supervisor
        states = self._fused_states      # the table is of these: a part that made new state, a new table
        if sup.kernel_state is not states[0] or self.drive.kernel_state is not states[1] or \
                law.kernel_state is not states[2] or meas.tick_position is not states[3]:
            if not self._make_table():
                return self.update_by_parts(t, ecu_age, ecu_enabled, estop, overruns)
        sup.raise_pending(t)
        p, pt = self._positions, self._position_time
        p[0], p[1], p[2] = meas.position
        pt[0], pt[1], pt[2] = meas.position_time
        driving = fused(self._table, float(t), float(ecu_age), bool(ecu_enabled), bool(estop), int(overruns))
        self.verdict = verdict = sup.current_verdict()
        di = states[1][0]
        if di[II_EVENTS] or di[SI_EVENTS]:
            self.interlock.report(t, verdict)        # the log lines, the on_cycle_begin callback
        self.core.feedback = self._feedback
        if di[DI_NONFINITE]:
            di[DI_NONFINITE] = 0
            sup.nonfinite_output(t)
        return driving

    def _make_table(self) -> bool:
        """The compiled update's table of the arrays it ticks (gateway/tick.py), of the parts' state as it is
        now; False (and no compiled update from now on) where a state is not of the layout it is compiled for."""
        law, meas = self.core.controller, self.measurements
        sup_state, drive_state, law_state = self.supervisor.kernel_state, self.drive.kernel_state, law.kernel_state
        io = (self._feedback, self._positions, self._position_time, meas.tick_position)
        arrays = (*sup_state, *drive_state, *io, *law_state)
        if layout(arrays) != SUPERVISOR_LAYOUT + DRIVE_LAYOUT + IO_LAYOUT + self._fused_layout:
            self._fused = None
            return False
        self._table = address_table(arrays)
        self._fused_states = (sup_state, drive_state, law_state, meas.tick_position, arrays)   # (keeps them alive)
        return True

    def update_by_parts(self, t: float, ecu_age: float, ecu_enabled: bool, estop: bool, overruns: int = 0) -> bool:
        """`update` through the parts' methods: the supervisor's evaluate, then the drive's update."""
        meas = self.measurements
        positions = meas.tick_position
        positions[:] = meas.position
        self.verdict = verdict = self.supervisor.evaluate(t, meas.position, meas.position_time, ecu_age=ecu_age,
                                                          ecu_enabled=ecu_enabled, estop=estop,
                                                          last_command=self.command.command, overruns=overruns)
        return self.drive.update(t, verdict, positions)

    def on_ecu_cycle(self, cycle_seq, cycle_request: bool, rejoined: bool) -> None:
        """The ECU's cycle sequence and request, from each of its status frames (gateway/interlock.py)."""
        self.interlock.on_ecu(cycle_seq, cycle_request, rejoined)

    def on_ecu_reset(self, now: float) -> None:
        """The ECU's reset sequence moved on: the latched fault cleared, the START interlock disarmed."""
        self.supervisor.reset(now)
        self.interlock.on_reset(now)

    def position_counter_check(self, contract, idx: int):
        """The counter check of sensor `idx`'s position frame; None: its frame carries no counter."""
        codec = contract.codec_for_role(roles.POSITION[idx])
        return self.counter_checks[codec.name] if codec.e2e.counter_signal else None


def build_parts(profile, contract, machine, controller, table: CycleTable,
                feedforward: VelocityFeedforward | None = None, *, start_delay: float, on_cycle_begin=None,
                frames: bool = True, dry_run: bool = False) -> GatewayParts:
    """The gateway's parts for `profile`; `frames`: with the inputs and outputs that read and write them
    (the bus-free simulation has none); `on_cycle_begin`: called when a dig cycle begins (the recording)."""
    p = GatewayParts()
    p.strokes = np.array([machine.cylinders[j].stroke for j in JOINTS])
    p.supervisor = Supervisor(profile.timing, p.strokes, Limits.from_profile(profile))
    p.sequencer = Sequencer(table, start_delay, on_cycle_begin=on_cycle_begin)
    # motion needs a START seen after joining and after the last RESET (gateway/interlock.py)
    p.interlock = StartInterlock(p.sequencer)
    p.core = ControlCore(controller, feedforward or VelocityFeedforward(machine, "velocity"),
                         ValveOutputStage(profile.valves))
    p.drive = Drive(p.supervisor, p.sequencer, p.interlock, p.core, p.strokes)
    p.adapter = gateway_adapter(profile, contract)          # the machine's kind (gateway/machine_adapter.py)
    p.measurements = Measurements()
    p.verdict = None
    p.command = p.drive.out
    p.status_every = status_every(contract, profile.timing.period)   # ticks between status frames
    p.counter_checks = counter_checks(contract, profile.timing)
    p._positions, p._position_time, p._feedback = np.full(3, np.nan), np.full(3, -np.inf), np.zeros(3)
    p._fused, p._fused_law = None, controller          # (a law swapped in later: by parts)
    compiled = update_for(controller)
    if compiled is not None:
        p._fused, p._fused_layout = compiled
        if p._make_table():
            _warm_up(p._fused, p._fused_states[4])
    p.inputs = p.outputs = None
    if frames:
        p.inputs = GatewayInputs(contract, profile, p.supervisor, p.measurements, p.counter_checks,
                                 on_ecu_cycle=p.on_ecu_cycle, on_ecu_reset=p.on_ecu_reset,
                                 adapter=p.adapter, dry_run=dry_run)
        p.outputs = GatewayOutputs(contract, profile.timing.period)
    return p


def _warm_up(fused, arrays) -> None:
    """numba loads the compiled update from its cache (or compiles it) at its first call: here, on copies of
    the arrays (the parts' own are left as they are)."""
    copies = [a.copy() for a in arrays]
    fused(address_table(copies), 0.0, 0.0, True, False, 0)
