"""Composition: build the plant, the ECU and the gateway on one bus and one kind of clock, and run a
scenario. Nodes only wire math to I/O; this module only wires nodes together.

- embedded (python-can `virtual` bus, one process): lockstep runs the three nodes in turn, tick by tick
  (deterministic); realtime runs each node in its own thread on its own absolute-deadline clock.
- separate processes (any bus that crosses processes: socketcan, udp_multicast, ...): the plant and the
  ECU run as `exhil plant` / `exhil ecu` child processes, the gateway in this one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbc.codec import BusContract
from ecu_sim.node import EcuNode
from exhil_lib.busio import IN_PROCESS, open_bus
from exhil_lib.errors import BadValue
from exhil_lib.clock import LockstepClock, LockstepStalled, RealTimeClock
from exhil_lib.enable_chain import enable_output, valve_supply
from exhil_lib.linkage import Linkage
from exhil_lib.machine import load_machine, with_plant_overrides
from exhil_lib.node_runtime import frozen_heap
from exhil_lib.profile import Profile, load_profile
from exhil_lib.scenario import load_scenario
from exhil_lib.trajectory import DigCycle
from gateway.controllers.base import controller_class, default_gain_set, load_gains, make_controller
from gateway.feedforward import VelocityFeedforward
from gateway.node import GatewayNode
from gateway.sequencer import CycleTable
from gateway.supervisor import Limits
from exhil.running.run_result import judge
from exhil_lib import roles
from plant_server.machine_adapter import plant_adapter_class
from plant_server.node import PlantNode
from plant_server.plant_factory import is_fmu_profile, make_plant_model
from plant_server.plant_model import PlantModelFailed

log = logging.getLogger("exhil.running.run")

START_DELAY = 0.1     # s of holding the start pose before the cycle (differentiator settles)


@dataclass
class RunConfig:
    scenario: str = "s1"
    controller: str = "fo-astsmc"
    gains: str | dict | None = None       # gain file name or path (or a parsed dict); default gains/<controller>.toml
    mode: str = "lockstep"                # lockstep | realtime
    profile: str | None = None            # profile name or path; default bench
    bus: str | None = None                # INTERFACE:CHANNEL, overrides the profile
    processes: str = "auto"               # auto | single | multi
    feedforward: str = "velocity"
    gain_overrides: dict = field(default_factory=dict)
    timing_overrides: dict = field(default_factory=dict)
    log: list[str] = field(default_factory=list)   # frame logs of the gateway (.log, .asc, .blf): exhil replay
    gateway_mode: str = "normal"                   # normal | listen-only | dry-run (bring-up)
    stall_timeout: float = 30.0


def resolve_profile(cfg: RunConfig) -> Profile:
    profile = load_profile(cfg.profile).with_bus(cfg.bus)
    if cfg.timing_overrides:
        try:
            timing = dataclasses.replace(profile.timing, **cfg.timing_overrides)
        except BadValue as exc:
            given = " ".join(f"{k}={v}" for k, v in cfg.timing_overrides.items())
            raise BadValue(f"--timing {given} on profile {profile.name}: {exc}") from None
        profile = dataclasses.replace(profile, timing=timing)
    return profile


def check_config(cfg: RunConfig, *, bus: bool = True) -> Profile:
    """Everything a run needs that the user named, checked before anything starts: the profile, the
    scenario, the controller and its gains, and (`bus`) a bus that opens. Raises the user's error in
    one line."""
    profile = resolve_profile(cfg)
    Limits.from_profile(profile)                      # a [supervision] table the gateway cannot take
    plant_adapter_class(profile.adapter)              # the machine adapter it names (plant_server/machine_adapter.py)
    machine = load_machine(profile.machine)
    gains = resolve_gains(cfg, profile)
    try:                                              # the law takes its gains (a missing or unknown one)
        make_controller(cfg.controller, gains, profile.timing.period)
    except (KeyError, ValueError, TypeError) as exc:
        if isinstance(exc, BadValue):
            raise
        what = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        raise BadValue(f"{cfg.controller} on gains {gain_set(cfg, profile)}"
                       + (" with --gain " + " ".join(f"{k}={v}" for k, v in cfg.gain_overrides.items())
                          if cfg.gain_overrides else "") + f": {what}") from None
    scenario = load_scenario(cfg.scenario)
    if not is_fmu_profile(profile):                   # its [plant] table names real parameters (an FMU's: check_plant)
        with_plant_overrides(machine, scenario.get("plant"))
    if bus and profile.bus.interface not in IN_PROCESS:
        open_bus(profile.bus).shutdown()
    check_plant(profile, cfg.scenario, own_process=choose_processes(cfg, profile) == "multi")
    return profile


def node_filters(contract: BusContract, roles) -> list[dict]:
    return contract.can_filters([r for r in roles if contract.has_role(r)])


GATEWAY_READS = None     # everything: see open_node_bus
PLANT_READS = [*roles.VALVE_COMMAND, roles.GATEWAY_STATE, roles.ECU_MODE]
ECU_READS = ["sim.tick", "gateway.state", "bench.request"]


# ---------------------------------------------------------------------------- node builders
def build_cycle(scenario: dict, machine) -> DigCycle:
    return DigCycle.from_scenario(scenario, Linkage(machine.linkage_geometry))


def gain_set(cfg: RunConfig, profile: Profile | None = None):
    """The gain file (name or path) a run uses: --gains, else the set tuned with its feedforward on its
    profile's machine (`profile`: the run's, when the caller has it already)."""
    if cfg.gains:
        return cfg.gains
    return default_gain_set(cfg.controller, cfg.feedforward, (profile or load_profile(cfg.profile)).gains)


def resolve_gains(cfg: RunConfig, profile: Profile | None = None) -> dict:
    controller_class(cfg.controller)                  # before its gain file: name the real mistake
    gains = cfg.gains if isinstance(cfg.gains, dict) else load_gains(gain_set(cfg, profile))
    for key, value in cfg.gain_overrides.items():
        section, _, name = key.rpartition(".")
        gains.setdefault(section or "common", {})[name] = value
    return gains


def build_control(profile: Profile, cfg: RunConfig):
    """The gateway's pure math for this run: controller, tabulated cycle, feedforward (shared by the
    gateway node and the bus-free simulation)."""
    machine = load_machine(profile.machine)
    scenario = load_scenario(cfg.scenario)
    controller = make_controller(cfg.controller, resolve_gains(cfg, profile), profile.timing.period)
    table = cycle_table(scenario, machine, profile.timing.period)
    return machine, scenario, controller, table, VelocityFeedforward(machine, cfg.feedforward)


def cycle_table(scenario: dict, machine, period: float) -> CycleTable:
    """The scenario's dig cycle tabulated at the period: computed once per process (40 ms; tuning,
    comparisons, campaign samples and restarted nodes build it again and again), shared read-only. Keyed by
    what the cycle is made of (DigCycle.from_scenario: the start, the phases, via_velocities, name,
    duration), not the file it came from or the plant's settings, which campaign samples change."""
    cycle = {k: scenario.get(k) for k in ("start", "phases", "via_velocities", "name", "duration")}
    key = (json.dumps(cycle, sort_keys=True, default=str), machine.linkage_geometry, period)
    table = _TABLES.get(key)
    if table is None:
        table = CycleTable.from_cycle(build_cycle(scenario, machine), period)
        table.position.flags.writeable = False
        table.velocity.flags.writeable = False
        _TABLES[key] = table
    return table


_TABLES: dict = {}


def build_gateway(bus, profile: Profile, cfg: RunConfig, *, telemetry=None, transmit: bool = True,
                  log_channel: str | None = None) -> GatewayNode:
    """log_channel: the channel the frame log names (default the bus's; an embedded run's is the
    profile's, not the private one the run made of it)."""
    machine, _, controller, table, ff = build_control(profile, cfg)
    contract = BusContract.from_profile(profile)
    gateway = GatewayNode(bus, contract, profile, machine, controller, table, feedforward=ff,
                          start_delay=START_DELAY, transmit=transmit, mode=cfg.gateway_mode,
                          telemetry=telemetry.for_run(cfg, profile) if telemetry is not None else None)
    if cfg.log:
        from exhil.judging.framelog import FrameLog
        meta = {"node": "gateway", "profile": str(profile.source), "timing": dataclasses.asdict(profile.timing),
                "scenario": cfg.scenario, "controller": cfg.controller, "gains": resolve_gains(cfg, profile),
                "feedforward": cfg.feedforward, "mode": cfg.mode, "bus": str(profile.bus)}
        # lockstep: a full ring waits for the writer (nothing lost); real time: never waits
        gateway.attach_log(FrameLog(cfg.log, channel=log_channel or profile.bus.channel, meta=meta,
                                    lossless=cfg.mode == "lockstep"))
    return gateway


def close_gateway_log(gateway: GatewayNode) -> None:
    if gateway.frame_log is not None:
        gateway.frame_log.close(overrun_log=gateway.overrun_log, ticks=gateway.stats.ticks)


def build_plant(bus, profile: Profile, scenario_name: str, *, faults=None, sim_clock: bool = False,
                telemetry=None, await_start: bool = False) -> PlantNode:
    """faults: a PlantFaults, or fault spec strings (plant_server/faults.py)."""
    adapter = plant_adapter_class(profile.adapter)          # an unknown one: said before anything is built
    if faults:
        adapter.refuse_faults(profile)                       # a machine without the bench's nodes
    machine = load_machine(profile.machine)
    if faults is not None and not hasattr(faults, "on_sensor_values"):
        from plant_server.faults import PlantFaults
        faults = PlantFaults.from_strings(list(faults), machine.strokes, profile.timing.period) if faults else None
    scenario = load_scenario(scenario_name)
    cycle = build_cycle(scenario, machine)
    start = cycle.cylinder_reference(0.0).position
    contract = BusContract.from_profile(profile)
    # the real machine may differ from the gateway's: the scenario's [plant] table, or the profile's FMU
    model = make_plant_model(profile, machine, scenario.get("plant"))
    # the first step loads the compiled kernels (about 10 ms): here, not in the first ticks of a real-time
    # run, where it would stall the sensors past their timeout. PlantNode resets the model to `start`.
    model.reset(start)
    first_step(model, profile.timing.period)
    return PlantNode(bus, contract, profile, machine, scenario, model, start, faults=faults,
                     sim_clock=sim_clock, telemetry=telemetry, await_start=await_start,
                     supply=valve_supply(profile))


def first_step(model, period: float) -> None:
    """One period from the reset pose, valves centred: a model that cannot take it (an FMU whose first
    DoStep fails) is the user's to fix, said before the run (exit 2)."""
    try:
        model.step(period, np.zeros(3), np.zeros(3))
    except PlantModelFailed as exc:
        model.close()
        raise BadValue(f"{exc} (its first step, before the run)") from None


def check_plant(profile: Profile, scenario_name: str, *, own_process: bool) -> None:
    """The profile's FMU plant built, initialised at the scenario's start and stepped once, before a run:
    each mistake in one line. own_process: in a child process, which a crashing FMU takes down alone."""
    if not is_fmu_profile(profile):
        return
    if own_process:
        from exhil.fmu import probe_in_child
        probe_in_child(profile, scenario_name)
        return
    machine = load_machine(profile.machine)
    scenario = load_scenario(scenario_name)
    model = make_plant_model(profile, machine, scenario.get("plant"))
    try:
        model.reset(build_cycle(scenario, machine).cylinder_reference(0.0).position)
        first_step(model, profile.timing.period)
    finally:
        model.close()


def build_ecu(bus, profile: Profile, *, autostart: bool = True, paced_by_plant: bool = False,
              telemetry=None, mute: tuple[float, float] | None = None) -> EcuNode:
    return EcuNode(bus, BusContract.from_profile(profile), profile, autostart=autostart,
                   paced_by_plant=paced_by_plant, telemetry=telemetry, mute=mute,
                   enable_output=enable_output(profile))


def make_clock(node, mode: str, *, capacity_s: float = 0.0, stall_timeout: float = 30.0, peers_alive=None):
    """The clock a node runs on. lockstep: simulated time, advanced by the node's own trigger (what it
    waits for on the bus), and sends that may wait rather than lose a frame; realtime: absolute deadlines
    (`capacity_s` of wake-up times kept for the jitter figures)."""
    period = node.timing.period
    if mode == "lockstep":
        return LockstepClock(period, node.lockstep_trigger, stall_timeout=stall_timeout, what=node.lockstep_waits_for,
                             peers_alive=peers_alive)
    return RealTimeClock(period, capacity=int(capacity_s / period) if capacity_s else 0, phase=node.deadline_phase())


def open_node_bus(profile: Profile, roles, contract: BusContract | None = None):
    """A node's bus, filtered to the frames it reads; roles None: unfiltered (the gateway watches
    the whole bus, so that a flood of unknown frames is seen, not silently dropped by a filter). The
    plant also reads what its machine adapter's devices read (plant_server/machine_adapter.py)."""
    if roles is None:
        return open_bus(profile.bus)
    contract = contract or BusContract.from_profile(profile)
    filters = node_filters(contract, roles)
    if roles is PLANT_READS:
        known = {f["can_id"] for f in filters if not f["extended"]}
        filters += [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                    for i in plant_adapter_class(profile.adapter).frames_read(profile) if i not in known]
    return open_bus(profile.bus, can_filters=filters)


def bring_up_embedded(plant: PlantNode, gateway: GatewayNode) -> None:
    """One process: the gateway's bring-up of the machine's devices (in wall time), the plant's adapter
    answering it on a thread meanwhile (nothing to bring up on a plain CAN machine)."""
    if gateway.transmit:
        with plant.adapter.answering_bring_up():
            gateway.bring_up()


def bring_up_over_bus(gateway: GatewayNode, timeout: float, alive=None) -> None:
    """A gateway process: wait (up to `timeout`) until every node its adapter brings up has been heard on
    the bus (a plant process still starting up is not yet a missing node), then bring them up. A node
    still unheard is then the bring-up's to find, or to refuse (naming it)."""
    if not gateway.transmit:
        return
    peers = gateway.adapter.peers_before_bring_up()
    if peers:
        _heard_on_bus(gateway.bus, peers, lambda msg: msg.arbitration_id, timeout, alive)
    gateway.bring_up()


def _heard_on_bus(bus, want: set, key, timeout: float, alive=None) -> set:
    """Read frames straight off `bus` until `key(frame)` has given every item of `want` (None: a frame
    that counts for nothing), `timeout` s have passed or `alive()` says a peer is gone; returns what
    was not heard."""
    missing = set(want)
    end = time.monotonic() + timeout
    while missing and time.monotonic() < end and (alive is None or alive()):
        msg = bus.recv(0.05)
        if msg is not None:
            missing.discard(key(msg))
    return missing


# ---------------------------------------------------------------------------- results
def result_dict(cfg: RunConfig, profile: Profile, gateway: GatewayNode, clock, wall: float, *,
                processes: str) -> dict:
    """The run's result: `completed` and the tracking figures of the whole cycle; or, for a run with no
    whole cycle (a fault, no START, stopped), `completed` False and `why` in one line."""
    why = gateway.why_no_result()
    sup = gateway.supervisor
    out = {
        "scenario": cfg.scenario,
        "controller": cfg.controller,
        "mode": cfg.mode,
        "bus": {"interface": profile.bus.interface, "channel": profile.bus.channel},
        "processes": processes,
        "profile": profile.name,
        "feedforward": cfg.feedforward,
        "completed": why is None,
        "loop": gateway.loop_summary(clock),
        "wall_time_s": wall,
        "cycle_duration_s": gateway.table.duration,
        "speed_x_realtime": (gateway.stats.ticks * profile.timing.period) / wall if wall > 0 else None,
        "gains": gain_set(cfg, profile),
    }
    if why is None:
        metrics = gateway.metrics()
        out.update(joints=metrics["joints"], average=metrics["average"], samples=metrics["samples"])
    else:
        out.update(why=why, fault={"code": sup.fault.name, "joint": sup.fault_joint, "reason": sup.fault_reason,
                                   "t": sup.fault_time if sup.fault_code else None},
                   phase=gateway.sequencer.phase)
        if sup.fault_code and gateway.record.samples:
            # the cycle up to the fault: not a result, but what a campaign's row of this sample holds
            metrics = gateway.metrics()
            out["until_fault"] = {"joints": metrics["joints"], "average": metrics["average"],
                                  "samples": metrics["samples"]}
    return judge(out, profile.timing.period)


# ---------------------------------------------------------------------------- embedded runs
def _embedded_channel(profile: Profile) -> Profile:
    # a private virtual channel per run, so that runs in one process never hear each other
    return profile.with_bus(dataclasses.replace(profile.bus, channel=f"{profile.bus.channel}-{uuid.uuid4().hex[:8]}"))


def run_embedded_lockstep(cfg: RunConfig, profile: Profile, *, telemetry=None, plant_faults=None,
                          on_tick=None, max_time: float | None = None, on_start=None):
    """The three nodes in one process on python-can's virtual bus, in simulated time: deterministic.
    on_start(plant, ecu, gateway): called once the nodes are built, before any bring-up or handshake."""
    return _run_embedded(cfg, profile, lambda period, n: LockstepClock(period, lambda timeout: True),
                         telemetry=telemetry, plant_faults=plant_faults, on_tick=on_tick, max_time=max_time,
                         on_start=on_start)


def run_embedded_realtime(cfg: RunConfig, profile: Profile, *, telemetry=None, plant_faults=None,
                          on_tick=None, max_time: float | None = None):
    """The same, on the wall clock: one scheduler thread runs the plant's, the ECU's and the gateway's
    work at each deadline, in that order (no node waits for another's thread or its GIL)."""
    return _run_embedded(cfg, profile, lambda period, n: RealTimeClock(period, capacity=n),
                         telemetry=telemetry, plant_faults=plant_faults, on_tick=on_tick, max_time=max_time)


def _run_embedded(cfg: RunConfig, profile: Profile, make, *, telemetry, plant_faults, on_tick, max_time,
                  on_start=None):
    user_channel = profile.bus.channel
    profile = _embedded_channel(profile)
    contract = BusContract.from_profile(profile)
    buses = [open_node_bus(profile, r, contract) for r in (PLANT_READS, ECU_READS, GATEWAY_READS)]
    try:
        plant = build_plant(buses[0], profile, cfg.scenario, faults=plant_faults, telemetry=telemetry)
        ecu = build_ecu(buses[1], profile, telemetry=telemetry)
        gateway = build_gateway(buses[2], profile, cfg, telemetry=telemetry, log_channel=user_channel)
        limit = max_time if max_time is not None else START_DELAY + gateway.table.duration + 2.0
        clock = make(profile.timing.period, int(limit / profile.timing.period) + 10)
        for node in (plant, ecu, gateway):
            node.use_clock(clock)
        if on_start is not None:
            on_start(plant, ecu, gateway)
        bring_up_embedded(plant, gateway)
        gateway.start()
        ecu.start()
        # the start handshake, before time begins: the gateway hears the ECU (and takes its cycle
        # count), the ECU hears that it has and starts the cycle, which the gateway sees at tick 0
        for _ in range(2):
            gateway.announce()
            ecu.start()
        try:
            with frozen_heap():           # the collector out of the loop (exhil_lib/node_runtime.py)
                t_wall = time.perf_counter()
                clock.start()             # after the collection: the first deadline is the loop's own
                while True:
                    t = clock.wait()
                    plant.step(t)
                    ecu.step(t)
                    gateway.before_step(t)
                    gateway.step(t)
                    if on_tick is not None:
                        on_tick(t, plant, ecu, gateway)
                    # a run of one cycle ends with it, or with a fault that no one here will reset; a run
                    # of max_time lasts that long whatever happens (the tests that drive a sequence)
                    if t >= limit or (max_time is None and (gateway.sequencer.cycle_done or gateway.sequencer.cycle_aborted
                                                            or gateway.supervisor.fault_code)):
                        break
        finally:
            gateway.finish()
            ecu.finish()                  # its enable output off (the wire of this run's bus goes)
        wall = time.perf_counter() - t_wall
        close_gateway_log(gateway)
        return gateway, clock, wall, {"plant": plant, "ecu": ecu}
    finally:
        for b in buses:
            b.shutdown()


# ---------------------------------------------------------------------------- separate processes
def run_multiprocess(cfg: RunConfig, profile: Profile, *, log_dir: Path | None = None, telemetry=None,
                     before_gateway=None, after_gateway=None, until_cycle_done: bool = True):
    """Plant and ECU as child processes on the shared bus, the gateway here.

    before_gateway / after_gateway: called with the children running, just before and after the
    gateway's run (the benchmark measures the machine's floor there)."""
    from exhil.running import launch
    log_dir = Path(log_dir or Path(os.environ.get("TMPDIR", "/tmp")) / f"exhil-run-{uuid.uuid4().hex[:8]}")
    log_dir.mkdir(parents=True, exist_ok=True)
    common = ["--profile", str(profile.source), "--bus", str(profile.bus), "--mode", cfg.mode]
    timing = [f"--timing={k}={v}" for k, v in cfg.timing_overrides.items()]
    tel = telemetry.child_args() if telemetry is not None else []       # exhil/telemetry: same machine, same Zenoh
    contract = BusContract.from_profile(profile)
    # first the bus and the gateway: a bus that cannot open, or a scenario, controller or gain set that
    # does not exist, is said once, here, before any child starts
    bus = open_node_bus(profile, GATEWAY_READS, contract)
    children = launch.Group(log_dir)
    try:
        gateway = build_gateway(bus, profile, cfg, telemetry=telemetry)
        # lockstep: tick 0 waits for the ECU's autostart, so that every layout starts on the same tick
        await_start = ["--await-start"] if cfg.mode == "lockstep" else []
        children.start("plant", ["plant", "--scenario", cfg.scenario, *await_start, *common, *timing, *tel])
        children.start("ecu", ["ecu", "run", "--autostart", *common, *timing, *tel])
        peers_alive = lambda: children.first_exit() is None  # noqa: E731
        clock = make_clock(gateway, cfg.mode, capacity_s=START_DELAY + gateway.table.duration + 10.0,
                           stall_timeout=cfg.stall_timeout, peers_alive=peers_alive)
        t_wall = time.perf_counter()
        try:
            bring_up_over_bus(gateway, cfg.stall_timeout, alive=peers_alive)      # the machine adapter's devices
            if cfg.mode == "realtime":
                _wait_for_peers(gateway, timeout=cfg.stall_timeout, alive=peers_alive)
            if before_gateway is not None:
                before_gateway()
                _wait_for_peers(gateway, timeout=cfg.stall_timeout, alive=peers_alive)   # drop what queued meanwhile
            t_wall = time.perf_counter()
            # a bound in either mode: a cycle that never starts (a fault before it) must not hang the run
            gateway.run(clock, until_cycle_done=until_cycle_done,
                        max_time=START_DELAY + gateway.table.duration + (5.0 if until_cycle_done else 0.0))
        except (LockstepStalled, PeerFailed) as exc:
            raise PeerFailed(children.first_exit() or str(exc)) from None
        wall = time.perf_counter() - t_wall
        close_gateway_log(gateway)
        if after_gateway is not None:
            after_gateway()
        # a node process that ended during the run (a plant whose FMU crashed it), and a plant model
        # that failed (its log says what and when): the run's account names them
        return gateway, clock, wall, {"log_dir": str(log_dir), "exited": children.first_exit(),
                                      "plant_failure": _logged_plant_failure(log_dir / "plant.log")}
    finally:
        bus.shutdown()
        children.stop_all(timeout=5)


def _logged_plant_failure(path: Path) -> str | None:
    """What a plant process logged when its model failed (plant_server/node.py), else None."""
    marker = "plant model failed: "
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if marker in line:
            return line.split(marker, 1)[1].removesuffix("; the sensors stop").strip()
    return None


class PeerFailed(RuntimeError):
    """A node process of the run exited or stopped answering (the message says which, and why)."""


def _wait_for_peers(gateway: GatewayNode, timeout: float, alive=None) -> None:
    """Realtime start: wait until every position sensor and the ECU's heartbeat are on the bus, then
    drop what queued up. Frames are read straight off the bus here, not through the gateway's inbox:
    its supervisor must not compare the first position of the run with one from seconds earlier."""
    contract, bus = gateway.contract, gateway.bus
    # sensors that send only when the gateway asks (its adapter's) are known to be there from the bring-up
    waited = (*roles.POSITION, roles.ECU_MODE) if gateway.adapter.start_waits_for_positions else (roles.ECU_MODE,)
    def message(msg):
        frame = contract.decode(msg)
        return frame.message if frame is not None and frame.valid else None
    missing = _heard_on_bus(bus, {contract.message_for_role(r) for r in waited}, message, timeout, alive)
    if missing:
        raise PeerFailed("no position frames or ECU heartbeat on the bus: are the plant and the ECU running? "
                         f"missing: {sorted(missing)}")
    while bus.recv(0.0) is not None:            # the backlog
        pass


# ---------------------------------------------------------------------------- entry point
def choose_processes(cfg: RunConfig, profile: Profile) -> str:
    if cfg.processes != "auto":
        return cfg.processes
    return "single" if profile.bus.interface in IN_PROCESS else "multi"


def run(cfg: RunConfig, *, telemetry=None) -> dict:
    profile = resolve_profile(cfg)
    processes = choose_processes(cfg, profile)
    if processes == "single" and profile.bus.interface not in IN_PROCESS:
        raise BadValue("--processes single needs a bus that lives in one process (embedded, virtual)")
    if processes == "multi" and profile.bus.interface in IN_PROCESS:
        raise BadValue(f"the {profile.bus.interface} bus does not cross processes: use udp_multicast or socketcan")
    if telemetry is not None:
        telemetry.for_run(cfg, profile, declared=True)     # what the run is, as its --json will say
    if processes == "single":
        runner = run_embedded_lockstep if cfg.mode == "lockstep" else run_embedded_realtime
        gateway, clock, wall, nodes = runner(cfg, profile, telemetry=telemetry)
    else:
        gateway, clock, wall, nodes = run_multiprocess(cfg, profile, telemetry=telemetry)
    out = result_dict(cfg, profile, gateway, clock, wall, processes=processes)
    plant = nodes.get("plant")                   # embedded runs only: the plant is in this process
    if plant is not None:                        # how much of its time came late
        out["plant"] = {"ticks": plant.ticks, "caught_up_periods": plant.caught_up, "lost_time_s": plant.lost_time}
        plant.plant.close()
    failure = plant.model_failure if plant is not None else nodes.get("plant_failure")
    if failure is not None:
        out["plant_failure"] = failure
    if nodes.get("exited"):
        out["node_exited"] = nodes["exited"]
    judge(out, profile.timing.period)
    return out
