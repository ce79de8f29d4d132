"""The excavator on the bus: the plant model behind its sensor nodes and valve nodes.

One tick (`step(t)`):
  sensors each position sensor sends its frame (quantised by the DBC's scale) for the state at t; first,
          since nothing read at t changes that state (a CANopen machine's sensors answer the SYNC: after)
  read    drain the bus: valve commands (checked by each valve node), the gateway's status (cycle time,
          which the load schedule of a scenario follows)
  valves  each valve node holds its last good command, and goes to neutral on its own when commands
          stop for `valve_timeout`, fail the E2E check, come with the valve enable off (as CAN valves do),
          or come from two senders at once (interleaved counters); and no valve opens without its supply,
          which the ECU's enable output switches through the machine's hardwired enable chain
          (exhil_lib/enable_chain.py: not a CAN frame)
  plant   integrate the model over one period with those spool commands and the scenario's loads
  status  each valve's status frame at its DBC cycle time

The spool command a valve applies over [t, t + T] is the newest one it holds at t: in lockstep that is
the answer to the positions sent at t - T, i.e. a one-period transport delay, as on a real bus.
Faults can be injected on the sensor and valve side (`plant_server/faults.py`).
"""

from __future__ import annotations

import logging
import math

import can
import numpy as np

from dbc.codec import BusContract, choice_table
from dbc.e2e import SequenceChecker, SequenceStatus
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.node_runtime import NodeRuntime
from exhil_lib.scenario import LoadSchedule
from exhil_lib import roles
from plant_server.canopen_side import CanopenPlantSide
from plant_server.cycle_clock import CycleClock
from plant_server.plant_model import PlantModelFailed
from plant_server.sensor_model import SensorModel

log = logging.getLogger("exhil.plant")

# A real-time plant whose own loop stalled owes the machine the periods it missed. It pays them back one
# extra period per tick: a sensor frame then never shows more than two periods of motion, which the
# gateway's rate and noise checks accept, where one jump of the whole stall would look like a spike.
CATCH_UP_PER_TICK = 1      # extra periods simulated per tick while behind
MAX_BEHIND = 1000          # periods owed at most (1 s at 1 kHz); more is dropped and reported as lost time


class CommandSenders:
    """Tells two senders on one command identifier from one: each sender's frames continue its own
    counter sequence, so frames of two interleave, and each frame continues the sequence of the frame
    before last rather than the last's. One sender's lost or reordered frame switches once or twice;
    two senders switch on most frames. `two` is set once switches come close together (a score that
    gains SWITCH a switch and loses 1 a frame passes FLAG), and clears when the score has decayed (a
    quarter second of frames at 1 kHz with no switch) or the commands went silent (`reset`)."""

    SWITCH, FLAG = 8, 24
    __slots__ = ("modulo", "head", "other", "score", "two", "switches")

    def __init__(self, modulo: int = 16):
        self.modulo = modulo
        self.head: int | None = None       # the counter of the last frame
        self.other: int | None = None      # the last counter of the sequence before it
        self.score = 0
        self.two = False
        self.switches = 0

    def see(self, counter: int) -> bool:
        head, other, m = self.head, self.other, self.modulo
        if head is not None and counter == (head + 1) % m:
            self.head = counter
        elif other is not None and counter == (other + 1) % m:
            self.head, self.other = counter, head           # the other sequence goes on: a switch
            self.switches += 1
            self.score += self.SWITCH
        else:
            self.head, self.other = counter, head           # a jump (lost frames) or a new sender
        if self.score:
            self.score -= 1
        if self.score >= self.FLAG:
            self.two = True
        elif self.score == 0:
            self.two = False
        return self.two

    def reset(self) -> None:
        self.head = self.other = None
        self.score = 0
        self.two = False


class ValveNode:
    """One proportional valve's CAN side: command freshness, E2E, enable, two senders, status."""

    def __init__(self, joint: str, timeout: float, states: dict[str, int]):
        self.joint = joint
        self.timeout = timeout
        self.states = states
        self.command = 0.0
        self.enabled = False
        self.last_good = -math.inf
        self.e2e_error = False
        self.two_senders = False       # frames from two senders on its command identifier (CommandSenders)
        self.state = "NEUTRAL_TIMEOUT"
        self.neutral_events = 0
        self.events: list[tuple[float, str, float]] = []   # (time, new state, time of the last good command)

    def on_command(self, value: float, enabled: bool, valid: bool, now: float) -> None:
        if not valid:
            self.e2e_error = True
            return
        self.e2e_error = False
        self.command = float(value)
        self.enabled = bool(enabled)
        self.last_good = now

    def spool_command(self, now: float) -> float:
        if self.two_senders:
            state = "NEUTRAL_TWO_SENDERS"
        elif self.e2e_error:
            state = "NEUTRAL_E2E"
        elif now - self.last_good > self.timeout + 1e-9:
            state = "NEUTRAL_TIMEOUT"
        elif not self.enabled:
            state = "NEUTRAL_DISABLED"
        else:
            state = "ACTIVE"
        if state != self.state:
            if state != "ACTIVE":
                self.neutral_events += 1
            self.state = state
            if len(self.events) < 10000:
                self.events.append((now, state, self.last_good))
        return self.command if state == "ACTIVE" else 0.0


class PlantNode(NodeRuntime):
    name = "plant"
    lockstep_waits_for = "valve command from the gateway"

    def __init__(self, bus: can.BusABC, contract: BusContract, profile, machine, scenario, plant,
                 start_positions: np.ndarray, *, faults=None, sim_clock: bool = False, telemetry=None,
                 await_start: bool = False, supply=None):
        super().__init__(bus, contract, profile.timing)
        # the valves' supply through the machine's enable chain (exhil_lib.enable_chain.ValveSupply; None:
        # a profile without one, the valves obey their frames alone)
        self.supply = supply
        self._cut_said = False
        self.profile = profile
        self.scenario = scenario
        self.plant = plant
        self.plant.reset(np.asarray(start_positions, dtype=float))
        self.faults = faults
        # lockstep across processes: after the positions of each tick, the sim.tick frame tells every
        # node that tick k is complete (so a lost sensor frame is a lost frame, not a stalled loop)
        self.sim_clock = sim_clock and contract.has_role("sim.tick")
        self._sim_codec = contract.codec_for_role("sim.tick") if self.sim_clock else None
        if faults is not None:
            faults._resigner = contract.reseal
        self.calibration = [profile.calibration[j] for j in JOINTS]
        # a CANopen machine: its emulated devices stand in for the sensor and valve nodes (canopen_side.py)
        self.canopen = CanopenPlantSide.for_profile(profile)
        states = choice_table(contract, roles.VALVE_STATE[0]) if contract.has_role(roles.VALVE_STATE[0]) else {}
        self.valves = [ValveNode(j, profile.timing.valve_timeout, states) for j in JOINTS]
        self._valve_roles = roles.VALVE_COMMAND
        self._valve_sign = [float(profile.valves[j].sign) for j in JOINTS]
        self._enable_roles = [r if contract.has_role(r) else None for r in roles.VALVE_ENABLE]
        # valve command frames: which joints each message carries
        self._valve_messages: dict[str, list[int]] = {}
        for i, r in enumerate(self._valve_roles):
            self._valve_messages.setdefault(contract.message_for_role(r), []).append(i)
        # a valve that timed out takes the next command frame as a new start (a restarted gateway begins
        # its counter anywhere), as E2E's receiver does after NODATA
        self._seq = {m: SequenceChecker(max_delta=profile.timing.max_counter_delta,
                                        resync_after=profile.timing.valve_timeout) for m in contract.codecs}
        self._senders = {m: CommandSenders() for m in self._valve_messages}
        self._gateway_message = contract.message_for_role("gateway.state") if contract.has_role("gateway.state") else None
        self._status_every = None
        if contract.has_role(roles.VALVE_STATE[0]):
            ct = contract.cycle_time(roles.VALVE_STATE[0]) or 0.02
            self._status_every = max(1, int(round(ct / self.period)))
        # each sensor is its own node with its own frame: (position role, status role, codec)
        self._sensor_roles = [(pos, status, contract.codec_for_role(pos))
                              for pos, status in zip(roles.POSITION, roles.SENSOR_STATUS)]
        self.cycle_clock = CycleClock()           # the gateway's dig-cycle clock, from its status frames
        self.ticks = 0
        self._last_t: float | None = None
        self.behind = 0                            # periods owed to the wall clock (real time only)
        self.caught_up = 0                         # periods simulated late, after the loop skipped deadlines
        self.lost_time = 0.0                       # seconds owed beyond MAX_BEHIND, never simulated
        self._new_command = False
        self._commands_seen: set[str] = set()      # valve command messages received since the last tick
        self.state = plant.state
        self.spools = np.zeros(3)
        self.loads = np.zeros(3)
        self._spool_buffer = np.zeros(3)            # this tick's spool commands (filled in place)
        self._no_loads = np.zeros(3)                # the loads before the gateway's cycle begins
        self._loads = np.zeros(3)                   # the scenario's loads at this tick (filled in place)
        self._loads_at = LoadSchedule.from_scenario(self.scenario)
        self._no_loads.flags.writeable = False
        self._gateway_seen = False
        self._ecu_seen = False
        self.trace: list[tuple] = []
        # the position sensors as the plant's machine has them (noise, conditioner, own clocks, frame
        # timing; seeded: lockstep runs stay deterministic), the same model as exhil/sim.py's
        self.sensors = SensorModel(plant.sensors, self.period)
        # the model could not advance (an FMU's DoStep failed): its one-line account; from then on the
        # sensors are silent and the model stands still, so that the gateway times them out and puts the
        # valves to neutral, as on a machine whose sensors died
        self.model_failure: str | None = None
        self.free_running = False
        self._ecu_message = contract.message_for_role("ecu.mode") if contract.has_role("ecu.mode") else None
        # lockstep across processes: the ECU follows the sim.tick frames at its own pace; every ECU
        # status period the plant also waits for one ECU frame, so that a starved ECU process cannot
        # fall behind in simulated time (its heartbeat would look stale to the gateway)
        self._ecu_every = 0
        if self._ecu_message is not None and self.sim_clock:
            self._ecu_every = max(1, int(round((contract.cycle_time("ecu.mode") or 0.01) / self.period)))
        self._ecu_frames = 0             # valid ECU frames received
        self._ecu_frames_checked = 0     # ... at the last ECU check
        self._ecu_absent = False         # it failed to answer once: stop waiting until it speaks again
        # lockstep with an ECU that starts the cycle by itself: tick 0 waits for that start (the ECU's
        # cycle request), so that the gateway sees it at tick 0 in every layout
        self.await_start = await_start
        self._start_seen = False
        self.telemetry = telemetry.bind(self) if telemetry is not None else None   # exhil/telemetry
        # the 1 kHz path (dbc/fastpath.py): compiled encoders for the sensors' frames and the tick, and
        # the valve command frames read on their own route; fault injection needs the general path
        self._sensor_encoders = [codec.encoder([pos_role, status_role], CanFrame.build) for pos_role, status_role, codec
                                 in self._sensor_roles] if self.canopen is None else []
        self._tick_encoder = self._sim_codec.encoder(["sim.tick"], CanFrame.build) if self._sim_codec is not None else None
        # each valve's status roles the contract carries, as (joint index, is the spool feedback)
        status = [(i, role, feedback) for i in range(3)
                  for role, feedback in ((roles.VALVE_STATE[i], False), (roles.SPOOL_FEEDBACK[i], True))
                  if contract.has_role(role)]
        self._valve_status_roles = [role for _, role, _ in status]
        self._valve_status_slots = [(i, feedback) for i, _, feedback in status]
        self._valve_status_values = [0.0] * len(status)
        self._valve_status_encoder = contract.encoder(self._valve_status_roles, CanFrame.build) \
            if self.canopen is None else None
        if self.canopen is not None:
            self._status_every = None                       # the valves send their own status
        elif faults is None:
            for name, joints in self._valve_messages.items():
                self.inbox.route(contract.codecs[name], self._valve_reader(name, joints))

    # ---------------------------------------------------------------- read
    def _valve_reader(self, name: str, joints: list[int]):
        codec = self.contract.codecs[name]
        roles = [self._valve_roles[i] for i in joints]
        enables = [self._enable_roles[i] if self._enable_roles[i] in codec.roles else None for i in joints]
        decode = codec.decoder(roles + [r for r in enables if r is not None])
        slot = {r: 1 + len(roles) + k for k, r in enumerate(r for r in enables if r is not None)}
        check, valves = self._seq[name].check, self.valves
        senders = self._senders[name]
        everything = len(self._valve_messages)

        def read(msg, now: float) -> None:
            r = decode(msg.data)
            valid = r.__class__ is not int
            if valid and r[0] is not None:
                status = check(r[0], now)
                valid = status is not SequenceStatus.REPEATED and status is not SequenceStatus.WRONG_SEQUENCE
                if status is SequenceStatus.INITIAL:
                    senders.reset()                     # a new sequence after a silence: one sender again
                two = senders.see(r[0])
                for i in joints:
                    valves[i].two_senders = two
            for n, i in enumerate(joints):
                if valid:
                    enable = enables[n]
                    valves[i].on_command(r[1 + n], r[slot[enable]] if enable is not None else 1, True, now)
                else:
                    valves[i].on_command(0.0, False, False, now)
            # lockstep: the gateway has answered (valid or not) once every valve command frame is in
            self._commands_seen.add(name)
            if len(self._commands_seen) == everything:
                self._new_command = True
        return read

    def _on_frame(self, frame, msg, now: float) -> None:
        co = self.canopen
        if co is not None and co.receive(msg):              # NMT, SYNC, set points, SDO: the devices'
            self._new_command = self._new_command or co.answered
            return
        if frame is None:
            return
        if self.faults is not None:
            frame = self.faults.on_valve_frame(frame, now)
            if frame is None:
                return
        joints = self._valve_messages.get(frame.message)
        if joints is not None:
            seq = self._seq[frame.message]
            status = seq.check(frame.counter, now) if frame.valid and frame.counter is not None else SequenceStatus.INITIAL
            valid = frame.valid and status not in (SequenceStatus.REPEATED, SequenceStatus.WRONG_SEQUENCE)
            if frame.valid and frame.counter is not None:
                senders = self._senders[frame.message]
                if status is SequenceStatus.INITIAL:
                    senders.reset()
                two = senders.see(frame.counter)
                for i in joints:
                    self.valves[i].two_senders = two
            for i in joints:
                enable_role = self._enable_roles[i]
                enabled = frame.values.get(enable_role, 1) if (valid and enable_role) else valid
                self.valves[i].on_command(frame.values.get(self._valve_roles[i], 0.0), enabled, valid, now)
            # lockstep: the gateway has answered (valid or not) once every valve command frame is in
            self._commands_seen.add(frame.message)
            if len(self._commands_seen) == len(self._valve_messages):
                self._new_command = True
            return
        if frame.message == self._gateway_message and frame.valid:
            self._gateway_seen = True
            self.cycle_clock.on_status(float(frame.values.get("gateway.cycle_time", 0.0)), now)
        elif frame.message == self._ecu_message and frame.valid:
            self._ecu_frames += 1
            if self._ecu_absent:
                # it speaks again: this frame is the one the next ECU period's check waits for (else
                # that check would wait for a frame the ECU can only send after the plant's next tick)
                self._ecu_absent = False
                self._ecu_frames_checked = self._ecu_frames - 1
            # lockstep start: the ECU has heard the gateway (so its own state is settled)
            self._ecu_seen = bool(frame.values.get("ecu.gateway_alive", 1))
            self._start_seen = self._start_seen or bool(frame.values.get("ecu.cycle_request", 1))

    def resync(self) -> None:
        """A backlog dropped unread: each valve takes the next command frame as a new start (it has had
        none for that long: it is at neutral by its own timeout already)."""
        for seq in self._seq.values():
            seq.reset()
        for senders in self._senders.values():
            senders.reset()

    peer_timeout = 2.0       # s (wall clock): a gateway silent this long is gone; the machine runs on

    def lockstep_trigger(self, timeout: float) -> bool:
        """Lockstep: tick 0 runs once the gateway and the ECU have announced themselves; every later
        tick once the gateway has answered the positions just sent.

        A gateway that stops answering (killed, hung) does not stop the world: after `peer_timeout`
        of wall time the plant runs on alone, in simulated time, and its valves time out as they
        would on a machine; it falls back into step as soon as a command arrives again."""
        if self.ticks == 0:
            return self.wait_for_peers(timeout)
        wait = 0.001 if self.free_running else min(timeout, self.peer_timeout)
        if self.inbox.wait(lambda: self._new_command, self.now, wait):
            self._wait_for_ecu()
            if self.free_running:
                log.warning("plant: the gateway answers again at t=%.3f s: back in lockstep", self.now())
                self.free_running = False
            return True
        if not self.free_running:
            log.warning("plant: no valve command for %.1f s (wall): the gateway is gone, the machine runs on "
                        "alone from t=%.3f s", wait, self.now())
            self.free_running = True
        return True

    ecu_wait = 5.0           # s (wall clock): an ECU silent this long on its due tick is muted or gone (a
                             # loaded machine can starve a live ECU process for a good part of a second; in
                             # user-mode Linux beside a loaded host for more than one: at 1 s the plant once
                             # ran on without a live ECU, and the gateway took its heartbeat for lost)

    def _ecu_caught_up(self) -> bool:
        """Lockstep: on every ECU status period, an ECU frame since the previous one (see __init__)."""
        if not self._ecu_every or self._ecu_absent or self.ticks % self._ecu_every:
            return True
        return self._ecu_frames > self._ecu_frames_checked

    def _wait_for_ecu(self) -> None:
        if not self._ecu_caught_up():
            if not self.inbox.wait(self._ecu_caught_up, self.now, self.ecu_wait):
                log.info("plant: no ECU frame for %.1f s (wall): the lockstep goes on without the ECU "
                         "until it speaks again", self.ecu_wait)
                self._ecu_absent = True
        if self._ecu_every and self.ticks % self._ecu_every == 0:
            self._ecu_frames_checked = self._ecu_frames

    @property
    def gateway_seen(self) -> bool:
        """The gateway has announced itself (a valid status frame)."""
        return self._gateway_seen

    def peers_ready(self) -> bool:
        return self._gateway_seen and self._ecu_seen and (self._start_seen or not self.await_start)

    def wait_for_peers(self, timeout: float) -> bool:
        """Lockstep start: tick 0 is sent once the gateway has announced itself and the ECU has heard
        it (so that every node starts from the same state on the same tick)."""
        return self.inbox.wait(self.peers_ready, self.now, timeout)

    # ---------------------------------------------------------------- tick
    def deadline_phase(self) -> float | None:
        lead = self.timing.plant_lead
        return -lead if lead > 0 else None      # before the gateway's deadlines (NodeRuntime)

    def step(self, t: float) -> None:
        # the sensors first: they send the state at t, which no frame read now changes (the valves act
        # on the next step), and a machine's sensor nodes do not wait for its valve nodes. In real time
        # the positions so leave before the plant reads the period's frames (docs/performance.md)
        if self.canopen is None and self.model_failure is None:
            if self.faults is not None:
                for msg in self.faults.release_delayed(t):
                    self.send(msg)
            self._send_positions(t)
        self.inbox.drain(t)
        self._new_command = False
        self._commands_seen.clear()
        # a valve wired the other way round (profile [valves] sign) moves its spool the other way
        spools, sign = self._spool_buffer, self._valve_sign
        if self.canopen is not None:      # the devices answer the gateway's SYNC, read just now
            if self.model_failure is None:
                self._canopen_devices(t, spools)
        else:
            for i, v in enumerate(self.valves):
                spools[i] = v.spool_command(t) * sign[i]
            if self.faults is not None:
                spools = self.faults.on_spools(spools, t)
        supply = self.supply
        if supply is not None and not supply.on(t):
            # the enable chain has cut the valves' supply (pilot pressure, coil power): every spool centres,
            # whatever its command frames say
            if not self._cut_said and (spools[0] or spools[1] or spools[2]):
                self._cut_said = True          # said once a cut: valve frames ask for motion it stops
                log.warning("plant: valve frames command motion at t=%.3f s, but the valves have no supply "
                            "(%s): they stay centred", t, supply.events[-1][2] if supply.events else "no wire")
            spools[0] = spools[1] = spools[2] = 0.0
        elif self._cut_said:
            self._cut_said = False
        self.spools = spools
        if self._tick_encoder is not None:
            self.send(self._tick_encoder(self.ticks & 0xFFFF))
        cycle_time = self.cycle_clock.at(t)
        self.loads = self._loads_at(cycle_time, self._loads) if cycle_time is not None else self._no_loads
        if self.telemetry is not None:
            self.telemetry.offer(self, t)        # the true state at t, and what the valves apply next
        # a machine does not pause while its simulator stalls: deadlines a real-time clock skipped are
        # owed, and simulated a little faster than real time until paid (lockstep never owes any)
        if self._last_t is not None:
            self.behind += max(0, int(round((t - self._last_t) / self.period)) - 1)
            if self.behind > MAX_BEHIND:
                self.lost_time += (self.behind - MAX_BEHIND) * self.period
                self.behind = MAX_BEHIND
        self._last_t = t
        extra = min(self.behind, CATCH_UP_PER_TICK)
        self.behind -= extra
        self.caught_up += extra
        if self.model_failure is None:
            try:
                for _ in range(1 + extra):
                    self.state = self.plant.step(self.period, spools, self.loads)
            except PlantModelFailed as exc:
                self.model_failure = str(exc)
                log.error("plant model failed: %s; the sensors stop", exc)
        if self._status_every and self.ticks % self._status_every == 0:
            self._send_valve_status()
        self.ticks += 1

    def _canopen_devices(self, t: float, spools) -> None:
        """A CANopen machine's devices at t: the set points and SYNC of the gateway's last tick applied,
        the sensors' TPDOs for the positions at t (and heartbeats, EMCY, status words) sent."""
        co = self.canopen
        co.new_tick()
        frames = co.tick(t, self.sensors.readings(self.state.positions), self.state.spools)
        for i, c in enumerate(co.spool_commands):
            spools[i] = c * self._valve_sign[i]
        for msg in frames:
            self.send(msg)

    def _send_positions(self, t: float) -> None:
        faults = self.faults
        if faults is None:
            encoders, cal = self._sensor_encoders, self.calibration
            for i, position, lost in self.sensors.readings(self.state.positions):
                msg = encoders[i](cal[i].to_signal(position), 0)
                if not lost:                   # a lost frame was built (its counter advanced), never arrives
                    self.send(msg)
            return
        for i, position, lost in self.sensors.readings(self.state.positions):
            pos_role, status_role, codec = self._sensor_roles[i]
            values = {pos_role: position, status_role: 0}             # metres: faults act in SI units
            if faults is not None:
                values = faults.on_sensor_values(i, values, t)
                if values is None:
                    continue
            values[pos_role] = self.calibration[i].to_signal(values[pos_role])   # the sensor's own units
            msg = codec.encode(values, CanFrame.build)
            if lost:                       # built (its counter advanced), never arrives
                continue
            if faults is not None:
                msg = faults.on_sensor_frame(i, msg, t)
                if msg is None:
                    continue
            self.send(msg)

    def _send_valve_status(self) -> None:
        values, spools, valves = self._valve_status_values, self.state.spools, self.valves
        for k, (i, feedback) in enumerate(self._valve_status_slots):
            if feedback:
                x = float(spools[i])
                values[k] = -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)
            else:
                v = valves[i]
                values[k] = v.states.get(v.state, 0)
        for msg in self._valve_status_encoder(values):
            self.send(msg)

    def finish(self) -> None:
        if self.supply is not None:
            self.supply.close()

    trace_every = 10         # ticks between two samples of the position trace of `report()` (run only)

    failed_run_on = 1.0      # s of the node's time it goes on, sensors silent, after its model failed

    def after_step(self, t: float) -> bool:
        if self.trace_every and self.ticks % self.trace_every == 0 and len(self.trace) < 200000:
            self.trace.append((t, *self.state.positions.tolist(), *self.spools.tolist()))
        if self.model_failure is not None:      # long enough for the gateway to see the sensors gone
            self._failed_at = t if self._failed_at is None else self._failed_at
            return t - self._failed_at < self.failed_run_on
        return True

    _failed_at: float | None = None

    def status(self) -> dict:
        """The plant's state, as its telemetry status shows it."""
        valves = self.canopen.valve_states() if self.canopen is not None else [v.state for v in self.valves]
        return {"ticks": self.ticks, "valves": valves, "cycle_offset": self.cycle_offset,
                "supply": None if self.supply is None else bool(self.supply.supplied),
                "frames_out": self.frames_out, "send_errors": self.send_errors}

    def config(self) -> dict:
        """Static: telemetry's `info`."""
        return {"period_s": self.period,
                "scenario": self.scenario.get("name") if isinstance(self.scenario, dict) else None,
                "profile": getattr(self.profile, "name", None),
                "bus": {"interface": self.profile.bus.interface, "channel": self.profile.bus.channel}}

    def report(self) -> dict:
        """What the plant saw: valve states over time, injected faults, a position trace."""
        return {
            "ticks": self.ticks,
            "valves": {v.joint: {"events": v.events, "last_good": v.last_good, "neutral_events": v.neutral_events}
                       for v in self.valves},
            "injected": self.faults.injected if self.faults is not None else [],
            "trace_columns": ["t", *roles.POSITION, *roles.per_joint("spool_command")],
            "trace": self.trace,
            "frames_out": self.frames_out, "send_errors": self.send_errors, "caught_up_periods": self.caught_up,
            "lost_time_s": self.lost_time,
            # the valves' supply through the enable chain: (time, supplied, why) at each change
            "supply": None if self.supply is None else {"chain": self.supply.kind, "events": self.supply.events},
            "two_senders_switches": {name: s.switches for name, s in self._senders.items()},
            # a CANopen machine: its emulated devices (the bench valve nodes above are not in its loop)
            "canopen": self.canopen.devices.describe() if self.canopen is not None else None,
        }

    @property
    def cycle_offset(self) -> float | None:
        """Plant time at which the gateway's dig cycle began (None: no cycle heard yet)."""
        return self.cycle_clock.offset
