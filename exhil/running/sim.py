"""The closed loop without frames: the same plant, controller and gateway math, no bus.

For tuning and sweeps, where thousands of closed-loop runs are needed. It reproduces what the bus does
to the signals, and nothing else, in the same order as the embedded lockstep run (exhil/running/run.py):
- positions are clamped and quantised exactly as the DBC encodes them (BusContract.quantise), valve
  commands too;
- the spool command applied over [t_k, t_k+1] is the one computed at t_k-1 (one-period delay);
- each sensor frame's E2E counter advances whether or not the frame is lost, and the gateway's
  counter check (dbc/e2e.py) and supervisor (gateway/supervisor.py) judge what arrives, as over the bus;
  the ECU enables the valves throughout and the lockstep handshake's START comes before tick 0;
- the tick's update is the gateway's own (gateway/drive.py: the START interlock, the sequencer that
  holds where the machine stands, runs the cycle after START_DELAY and holds its end pose, the control
  core): it drives from the first tick at which every sensor has delivered a frame, and a fault the
  supervisor latches ends the run there, as it ends a run over the bus (SimResult.fault says which;
  the metrics are those of the rows recorded until then, None if none);
- the plant's load schedule follows the gateway's cycle clock through the status frames, with the
  plant node's own code (plant_server/cycle_clock.py): each status frame, its cycle time quantised as
  the DBC carries it, heard at the plant's next tick.
The gateway's parts are the node's own, built by the same builder (gateway/assembly.py, without the
frames in and out); a machine whose sensors answer only the gateway's request of the tick before (its
machine adapter's `no_positions_before_tick`) has no position at the first ticks.

How it runs: every rule of the tick is a compiled function over its part's own arrays, the one the nodes
call too (exhil/running/sim_loop.py names them), and the loop over the cycle is one compiled call with
the built-in plant (`sim_loop.run`, no Python per tick); a plant that steps only through Python (an FMU)
is stepped once a period between the tick's two compiled halves; a control law without compiled kernels
(a plug-in's) runs the Python loop (`_simulate_python`, the parts' Python methods, which call the same
kernels). numba compiles the loop once per law and caches it on disk (about 10 s the first time). hil_tests
check that it gives the same numbers as the lockstep run over the bus, to the last digit (the bench and
the other machine profiles, an FMU, faults), and that the compiled and the Python loop agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dbc.codec import BusContract
from exhil_lib.machine import JOINTS
from exhil_lib.metrics import tracking_metrics
from exhil.running.run import START_DELAY, RunConfig, build_control, resolve_profile
from exhil_lib.scenario import external_forces
from gateway.assembly import build_parts
from exhil_lib import roles
from plant_server.cycle_clock import CycleClock
from plant_server.plant_factory import make_plant_model
from plant_server.plant_model import PlantModelFailed
from plant_server.sensor_model import SensorModel
from exhil.running import sim_loop
from exhil_lib.scenario import LoadSchedule


@dataclass
class SimResult:
    metrics: dict
    t: np.ndarray             # cycle time of each recorded tick, s
    reference: np.ndarray     # (n, 3) m
    position: np.ndarray      # (n, 3) m, as the gateway measured it
    command: np.ndarray       # (n, 3) valve commands sent
    true_position: np.ndarray  # (n, 3) m, the plant's own state at the same instants
    loads: np.ndarray         # (n, 3) N
    saturated: np.ndarray     # (n, 3) bool: |command| at its limit
    sensor_frames: dict = field(default_factory=dict)   # frames late / lost (plant_server/sensor_model.py)
    fault: dict | None = None  # the fault the supervisor latched: {"fault", "joint", "reason", "t"}; None: none
    plant_failure: str | None = None   # the plant model failed (an FMU's DoStep): what and when


def simulate(cfg: RunConfig, *, profile=None) -> SimResult:
    profile = profile or resolve_profile(cfg)
    machine, scenario, controller, table, ff = build_control(profile, cfg)
    contract = BusContract.from_profile(profile)
    plant = make_plant_model(profile, machine, scenario.get("plant", {}))   # the plant node's, by the profile
    try:
        return _simulate(profile, contract, machine, scenario, controller, table, ff, plant)
    finally:
        plant.close()


def _simulate(profile, contract, machine, scenario, controller, table, ff, plant) -> SimResult:
    if type(controller).kernel_update is None:       # a plug-in law without kernels: the Python loop
        return _simulate_python(profile, contract, machine, scenario, controller, table, ff, plant)
    T = profile.timing.period
    sensors = SensorModel(plant.sensors, T)                  # the plant node's sensor model
    plant.reset(table.position[0])
    parts = build_parts(profile, contract, machine, controller, table, ff, start_delay=START_DELAY, frames=False)
    parts.on_ecu_cycle(0, False, True)     # the lockstep handshake: the ECU heard, then START
    parts.on_ecu_cycle(1, True, False)
    supervisor, law = parts.supervisor, parts.core.controller
    checks = [parts.position_counter_check(contract, i) for i in range(3)]
    calibration = np.array([[float(c.sign), float(c.scale), float(c.offset)]
                            for c in (profile.calibration[j] for j in JOINTS)])
    sim = sim_loop.make_sim(
        table.n, T, parts.adapter.no_positions_before_tick, parts.status_every or 0,
        _last_tick(table, T),
        np.stack([contract.quantiser_params(r) for r in roles.POSITION]),
        np.stack([contract.quantiser_params(r) for r in roles.VALVE_COMMAND]),
        contract.quantiser_params(roles.GATEWAY_CYCLE_TIME), calibration,
        np.array([c is not None for c in checks]), LoadSchedule.from_scenario(scenario).table,
        sensors.frames_capacity)
    unused = next(iter(parts.counter_checks.values()))       # (a frame without a counter: never called)
    counter_states = tuple((c or unused).kernel_state for c in checks)
    clock = CycleClock().kernel_state
    feedback = np.zeros(3)
    kernels = (sim, sensors.kernel_state, sensors.rng, counter_states, supervisor.kernel_state,
               parts.drive.kernel_state, feedback, clock)
    failure = None
    compiled_plant = plant.compiled_step(T)
    if compiled_plant is not None:               # the built-in model: the whole loop in one compiled call
        ticks = sim_loop.run(law, *kernels, compiled_plant)
    else:                                        # an FMU: its own step once a period, the rest compiled
        ticks = _stepped_loop(kernels, plant, T, parts.sequencer, law)
        failure = ticks[1]
        ticks = ticks[0]
    if ticks < 0:
        raise RuntimeError("no whole dig cycle: a sensor's first frame came too late (or never)")
    return _result(profile, supervisor, sensors, *sim[sim_loop.S_REC], int(sim[sim_loop.S_INTS][sim_loop.I_ROWS]),
                   failure)


def _last_tick(table, T: float) -> int:
    """The last tick a whole cycle can need: the start delay, the cycle, 10 s for the first frames."""
    return math.ceil(START_DELAY / T) + table.n + int(round(10.0 / T))


def _result(profile, supervisor, sensors, ref, pos, cmd, true, load, rows: int, failure) -> SimResult:
    """The run's result from its recorded rows (cut at `rows` when a latched fault ended it)."""
    fault = None
    if supervisor.fault_code:
        fault = {"fault": supervisor.fault.name, "joint": supervisor.fault_joint,
                 "reason": supervisor.fault_reason, "t": supervisor.fault_time}
        ref, pos, cmd, true, load = ref[:rows], pos[:rows], cmd[:rows], true[:rows], load[:rows]
    ref, pos, cmd, true, load = (np.ascontiguousarray(a) for a in (ref, pos, cmd, true, load))
    metrics = tracking_metrics(ref, pos) if len(ref) else None
    limit = np.array([profile.valves[j].limit for j in JOINTS])
    return SimResult(metrics, np.arange(len(ref)) * profile.timing.period, ref, pos, cmd, true, load,
                     np.abs(cmd) >= limit - 1e-9, sensors.summary(), fault, failure)


def _stepped_loop(kernels, plant, T, sequencer, law):
    """The loop around a plant model that steps only through Python (an FMU, a recording subclass): the
    tick's work compiled (sim_loop.sense, plant_inputs, gateway_begin, gateway_finish), the model's own step
    and the law's (its Python methods, which call its kernels) once a period."""
    (sim, sensors, rng, counter_states, sup, drive, feedback, clock) = kernels
    ints = sim[sim_loop.S_INTS]
    applied, load = sim[sim_loop.S_APPLIED], sim[sim_loop.S_LOAD]
    error = drive[sim_loop.DS_VECTORS][sim_loop.DV_ERROR]
    state = plant.state
    failure = None
    k = -1
    while sequencer.phase != "done":
        k += 1
        if k > ints[sim_loop.I_LAST_TICK]:
            return -1, failure
        positions = state.positions
        if failure is None:
            sim_loop.sense(sim, sensors, rng, counter_states, sup, positions, k)
        sim_loop.plant_inputs(sim, clock, positions, k)
        if failure is None:
            try:
                state = plant.step(T, applied, load)
            except PlantModelFailed as exc:     # as the plant node: the sensors stop, the gateway times them out
                failure = str(exc)
        action = sim_loop.gateway_begin(sim, sup, drive, k)
        if action:
            if action == 1:
                law.reset(error)
            feedback[:] = law.update(error)
        if sim_loop.gateway_finish(sim, sup, drive, feedback, clock, k, action) == sim_loop.TICK_FAULT:
            break
    return k + 1, failure


def _simulate_python(profile, contract, machine, scenario, controller, table, ff, plant) -> SimResult:
    """The tick in Python, each part through its Python methods (which call the same kernels): for a
    law without compiled kernels (a plug-in's), and the reference the compiled loop is tested against."""
    cal = [profile.calibration[j] for j in JOINTS]
    q_pos = [contract.quantiser(r) for r in roles.POSITION]
    q_cmd = [contract.quantiser(r) for r in roles.VALVE_COMMAND]
    q_cycle_time = contract.quantiser(roles.GATEWAY_CYCLE_TIME)
    timing = profile.timing
    T = timing.period
    sensors = SensorModel(plant.sensors, T)                  # the plant node's sensor model
    state = plant.reset(table.position[0])
    # the gateway's parts, the node's own (no frames in or out)
    parts = build_parts(profile, contract, machine, controller, table, ff, start_delay=START_DELAY, frames=False)
    supervisor, sequencer, meas, cmd = parts.supervisor, parts.sequencer, parts.measurements, parts.command
    parts.on_ecu_cycle(0, False, True)     # the lockstep handshake: the ECU heard, then START
    parts.on_ecu_cycle(1, True, False)
    # the E2E counter check of each position frame that carries a counter (None: no counter to check)
    counter_check = [parts.position_counter_check(contract, i) for i in range(3)]
    counters = [0, 0, 0]                              # each sensor frame's E2E counter, lost or not
    no_frames_before = parts.adapter.no_positions_before_tick
    cycle_clock = CycleClock()
    status_every = parts.status_every
    n = table.n
    rec = {k: np.zeros((n, 3)) for k in ("ref", "pos", "cmd", "true", "load")}
    rows = 0                                          # rows of the cycle recorded so far
    applied = np.zeros(3)
    measured, measured_time = meas.position, meas.position_time      # the inputs' record: what arrived
    neutral = np.zeros(3)
    last_tick = _last_tick(table, T)
    failure = None                                    # the plant model's, once it failed
    k = -1
    while sequencer.phase != "done":
        k += 1
        if k > last_tick:
            raise RuntimeError("no whole dig cycle: a sensor's first frame came too late (or never)")
        t = k * T
        # plant tick k: the valves take the newest command, the sensors sample, the model integrates
        for i, position, lost in (sensors.readings(state.positions) if failure is None else ()):  # read now
            counter, counters[i] = counters[i], (counters[i] + 1) % 16
            if lost or k < no_frames_before or (counter_check[i] is not None and not supervisor.position_counter_ok(
                    i, counter_check[i].check(counter, t), counter, t)):
                continue
            measured[i] = cal[i].to_position(q_pos[i](cal[i].to_signal(position)))
            measured_time[i] = t
            supervisor.on_position_value(i, measured[i], 0, t)
        true_pos = state.positions
        cycle_time = cycle_clock.at(t)
        loads = external_forces(scenario, cycle_time) if cycle_time is not None else np.zeros(3)
        if failure is None:
            try:
                state = plant.step(T, applied, loads)
            except PlantModelFailed as exc:     # as the plant node: the sensors stop, the gateway times them out
                failure = str(exc)
        # gateway tick k: supervise, update (the ECU enables the valves throughout)
        driving = parts.update(t, 0.0, True, False)
        if supervisor.fault_code:
            break                         # the valves to neutral and the run ends, as over the bus
        if not driving:
            applied = neutral             # valves neutral, enable off: no position from every sensor yet
            continue
        command = cmd.command
        applied = np.array([q_cmd[j](float(command[j])) for j in range(3)])
        if cmd.phase == "cycle":
            i = cmd.index
            rec["ref"][i] = cmd.reference
            rec["pos"][i] = meas.tick_position
            rec["cmd"][i] = command
            rec["true"][i] = true_pos
            rec["load"][i] = loads
            rows = i + 1
        if status_every and k % status_every == 0:    # the status frame, heard at the plant's next tick
            cycle_clock.on_status(q_cycle_time(cmd.reported_cycle_time), (k + 1) * T)
    return _result(profile, supervisor, sensors, rec["ref"], rec["pos"], rec["cmd"], rec["true"], rec["load"], rows,
                   failure)
