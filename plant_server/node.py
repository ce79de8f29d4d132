"""The excavator on the bus: the plant model behind its sensor nodes and valve nodes.

What its sensors and valves are on the bus is its machine adapter's (`self.adapter`, chosen by the
profile's `adapter`: plant_server/machine_adapter.py; the bench's nodes are can_adapter.py's).

One tick (`step(t)`):
  sensors the adapter's sensors send their frames for the state at t (the bench's first, since nothing
          read at t changes that state)
  read    drain the bus: valve commands (the adapter's), the gateway's status (cycle time, which the load
          schedule of a scenario follows), the ECU's
  valves  the adapter's valves take the commands read (each neutral on its own when they stop or fail
          their checks); and no valve opens without its supply, which the ECU's enable output switches
          through the machine's hardwired enable chain (exhil_lib/enable_chain.py: not a CAN frame)
  plant   integrate the model over one period with those spool commands and the scenario's loads
  status  the adapter's valve status frames where due

The spool command a valve applies over [t, t + T] is the newest one it holds at t: in lockstep that is
the answer to the positions sent at t - T, i.e. a one-period transport delay, as on a real bus.
Faults can be injected on the sensor and valve side (`plant_server/faults.py`).
"""

from __future__ import annotations

import logging

import can
import numpy as np

from dbc.codec import BusContract
from exhil_lib.frames import CanFrame
from exhil_lib.node_runtime import NodeRuntime
from exhil_lib.scenario import LoadSchedule
from exhil_lib import roles
from plant_server.cycle_clock import CycleClock
from plant_server.machine_adapter import make_plant_adapter
from plant_server.plant_model import PlantModelFailed
from plant_server.sensor_model import SensorModel

log = logging.getLogger("exhil.plant")

# A real-time plant whose own loop stalled owes the machine the periods it missed. It pays them back one
# extra period per tick: a sensor frame then never shows more than two periods of motion, which the
# gateway's rate and noise checks accept, where one jump of the whole stall would look like a spike.
CATCH_UP_PER_TICK = 1      # extra periods simulated per tick while behind
MAX_BEHIND = 1000          # periods owed at most (1 s at 1 kHz); more is dropped and reported as lost time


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
        # its sensors and valves on the bus (plant_server/machine_adapter.py); bound below
        self.adapter = make_plant_adapter(profile, contract)
        self.valves = self.adapter.valves
        self._gateway_message = contract.message_for_role("gateway.state") if contract.has_role("gateway.state") else None
        self.cycle_clock = CycleClock()           # the gateway's dig-cycle clock, from its status frames
        self.ticks = 0
        self._last_t: float | None = None
        self.behind = 0                            # periods owed to the wall clock (real time only)
        self.caught_up = 0                         # periods simulated late, after the loop skipped deadlines
        self.lost_time = 0.0                       # seconds owed beyond MAX_BEHIND, never simulated
        self._state = plant.state
        # the built-in model's step without its checks and its state record (ExcavatorPlant.advance: the
        # state is built when something reads it); every other model (an FMU, a user's, a subclass whose
        # step does more) through its `step`
        self._advance = None
        if getattr(plant, "advance", None) is not None and plant.compiled_step(self.period) is not None:
            self._advance = plant.advance
        # the true positions the sensors read each tick, updated in place by the model (None: the state's)
        self.live_positions = plant.live_positions if self._advance is not None else None
        self.live_spools = plant.live_spools if self._advance is not None else None      # (the same, spools)
        self.spools = np.zeros(3)
        self.loads = np.zeros(3)
        self._spool_buffer = np.zeros(3)            # this tick's spool commands (filled in place)
        self._no_loads = np.zeros(3)                # the loads before the gateway's cycle begins
        self._loads = np.zeros(3)                   # the scenario's loads at this tick (filled in place)
        self._loads_at = LoadSchedule.from_scenario(self.scenario)
        if not len(self._loads_at.table):
            self._loads_at = None                   # no loads: `_loads` stays zeros
        self._no_loads.flags.writeable = False
        self._zero_loads = np.zeros(3)              # the same, writeable: what `advance` takes
        self._gateway_seen = False
        self._ecu_seen = False
        self.trace: list[tuple] = []
        # the position sensors as the plant's machine has them (noise, conditioner, own clocks, frame
        # timing; seeded: lockstep runs stay deterministic), the same model as exhil/running/sim.py's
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
        # the 1 kHz path (dbc/fastpath.py): a compiled encoder for the tick
        self._tick_encoder = self._sim_codec.encoder(["sim.tick"], CanFrame.build) if self._sim_codec is not None else None
        self.adapter.bind(self)
        self._route_status_frames()

    # ---------------------------------------------------------------- read
    def _on_frame(self, frame, msg, now: float) -> None:
        frame = self.adapter.take(frame, msg, now)          # the valves' (and a machine's devices') frames
        if frame is None:
            return
        if frame.message == self._gateway_message and frame.valid:
            self._on_gateway_status(float(frame.values.get("gateway.cycle_time", 0.0)), now)
        elif frame.message == self._ecu_message and frame.valid:
            v = frame.values
            self._on_ecu_status(v.get("ecu.gateway_alive", 1), v.get("ecu.cycle_request", 1))

    def _on_gateway_status(self, cycle_time: float, now: float) -> None:
        self._gateway_seen = True
        self.cycle_clock.on_status(cycle_time, now)

    def _on_ecu_status(self, gateway_alive, cycle_request) -> None:
        self._ecu_frames += 1
        if self._ecu_absent:
            # it speaks again: this frame is the one the next ECU period's check waits for (else
            # that check would wait for a frame the ECU can only send after the plant's next tick)
            self._ecu_absent = False
            self._ecu_frames_checked = self._ecu_frames - 1
        # lockstep start: the ECU has heard the gateway (so its own state is settled)
        self._ecu_seen = bool(gateway_alive)
        self._start_seen = self._start_seen or bool(cycle_request)

    def _route_status_frames(self) -> None:
        """The gateway's and the ECU's status frames on their own fast path (dbc/fastpath.py decoders, no
        dict), where the adapter passes them (`passes`): the same as `_on_frame` does with them."""
        if self._gateway_message is not None and self.adapter.passes(self._gateway_message):
            codec = self.contract.codecs[self._gateway_message]
            self.inbox.route(codec, self._gateway_status_reader(codec))
        if self._ecu_message is not None and self.adapter.passes(self._ecu_message):
            codec = self.contract.codecs[self._ecu_message]
            self.inbox.route(codec, self._ecu_status_reader(codec))

    def _gateway_status_reader(self, codec):
        has_cycle = "gateway.cycle_time" in codec.roles
        decode = codec.decoder(["gateway.cycle_time"] if has_cycle else [])
        on_status = self._on_gateway_status

        def read(msg, now: float) -> None:
            if msg.is_remote_frame:                      # (the contract decodes none: not a status)
                return
            r = decode(msg.data)
            if r.__class__ is not int:                   # BAD_LENGTH, BAD_CRC: not valid
                on_status(float(r[1]) if has_cycle else 0.0, now)
        return read

    def _ecu_status_reader(self, codec):
        wanted = [r for r in ("ecu.gateway_alive", "ecu.cycle_request") if r in codec.roles]
        decode = codec.decoder(wanted)
        alive = 1 + wanted.index("ecu.gateway_alive") if "ecu.gateway_alive" in wanted else None
        request = 1 + wanted.index("ecu.cycle_request") if "ecu.cycle_request" in wanted else None
        on_ecu = self._on_ecu_status

        def read(msg, now: float) -> None:
            if msg.is_remote_frame:
                return
            r = decode(msg.data)
            if r.__class__ is not int:
                on_ecu(r[alive] if alive is not None else 1, r[request] if request is not None else 1)
        return read

    def resync(self) -> None:
        """A backlog dropped unread: the adapter's receivers start new sequences."""
        self.adapter.resync()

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
        if self.inbox.wait(lambda: self.adapter.answered, self.now, wait):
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
        adapter = self.adapter
        running = self.model_failure is None        # (only the model's step below sets it)
        if running:
            adapter.send_sensors(t)
        self.inbox.drain(t)
        # the valves take what was read (a valve wired the other way round, profile [valves] sign, moves
        # its spool the other way)
        spools = adapter.apply_commands(t, self._spool_buffer, running)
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
        encoder = self._tick_encoder
        if encoder is not None:
            self.send(encoder(self.ticks & 0xFFFF))
        cycle_time = self.cycle_clock.at(t)
        if cycle_time is None:
            loads = self._no_loads
        elif self._loads_at is None:              # a scenario without loads: zeros
            loads = self._loads
        else:
            loads = self._loads_at(cycle_time, self._loads)
        self.loads = loads
        if self.telemetry is not None:
            self.telemetry.offer(self, t)        # the true state at t, and what the valves apply next
        # a machine does not pause while its simulator stalls: deadlines a real-time clock skipped are
        # owed, and simulated a little faster than real time until paid (lockstep never owes any)
        period = self.period
        last = self._last_t
        if last is not None:
            owed = int(round((t - last) / period)) - 1
            if owed > 0:
                self.behind += owed
                if self.behind > MAX_BEHIND:
                    self.lost_time += (self.behind - MAX_BEHIND) * period
                    self.behind = MAX_BEHIND
        self._last_t = t
        extra = min(self.behind, CATCH_UP_PER_TICK)
        if extra:
            self.behind -= extra
            self.caught_up += extra
        if running:
            advance = self._advance
            try:
                if advance is not None and spools is self._spool_buffer:
                    f = loads if loads is not self._no_loads else self._zero_loads
                    advance(period, spools, f)
                    for _ in range(extra):
                        advance(period, spools, f)
                else:
                    for _ in range(1 + extra):
                        self._state = self.plant.step(period, spools, loads)
            except PlantModelFailed as exc:
                self.model_failure = str(exc)
                log.error("plant model failed: %s; the sensors stop", exc)
        adapter.after_step(self.ticks)
        self.ticks += 1

    @property
    def state(self):
        """The plant's state at this tick (a PlantState; the model's own, built when read, for the
        built-in model)."""
        return self.plant.state if self._advance is not None else self._state

    def finish(self) -> None:
        if self.supply is not None:
            self.supply.close()

    trace_every = 10         # ticks between two samples of the position trace of `report()` (run only)

    failed_run_on = 1.0      # s of the node's time it goes on, sensors silent, after its model failed

    def after_step(self, t: float) -> bool:
        if self.trace_every and self.ticks % self.trace_every == 0 and len(self.trace) < 200000:
            positions = self.live_positions if self.live_positions is not None else self.state.positions
            self.trace.append((t, *positions.tolist(), *self.spools.tolist()))
        if self.model_failure is not None:      # long enough for the gateway to see the sensors gone
            self._failed_at = t if self._failed_at is None else self._failed_at
            return t - self._failed_at < self.failed_run_on
        return True

    _failed_at: float | None = None

    def status(self) -> dict:
        """The plant's state, as its telemetry status shows it."""
        return {"ticks": self.ticks, "valves": self.adapter.valve_states(), "cycle_offset": self.cycle_offset,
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
            "trace_columns": ["t", *roles.POSITION, *roles.per_joint("spool_command")],
            "trace": self.trace,
            "frames_out": self.frames_out, "send_errors": self.send_errors, "caught_up_periods": self.caught_up,
            "lost_time_s": self.lost_time,
            # the valves' supply through the enable chain: (time, supplied, why) at each change
            "supply": None if self.supply is None else {"chain": self.supply.kind, "events": self.supply.events},
            # the machine adapter's own account (the bench's: injected faults, two senders' switches), and
            # its devices (None: the bench's nodes above are the machine's)
            "adapter": self.adapter.name, **self.adapter.report(),
            "devices": self.adapter.describe(),
        }

    @property
    def cycle_offset(self) -> float | None:
        """Plant time at which the gateway's dig cycle began (None: no cycle heard yet)."""
        return self.cycle_clock.offset
