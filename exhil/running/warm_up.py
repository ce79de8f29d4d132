"""A first run's wait, said: what numba compiles (the plant model, the cycle's kinematics, the supervisor's
checks, the law's step)
loaded or compiled before the nodes start (`exhil run` calls it; exhil/cli/commands.py)."""

from __future__ import annotations

import time

import numpy as np

from exhil.running.run import RunConfig, cycle_table
from exhil_lib.machine import load_machine
from exhil_lib.profile import Profile
from exhil_lib.scenario import load_scenario
from gateway.supervisor import Supervisor
from plant_server.plant_factory import is_fmu_profile, make_plant_model


def warm_up(cfg: RunConfig, profile: Profile, say=print, *, plant: bool = True, controller: bool = True,
            after_s: float = 1.0) -> float | None:
    """Load (or, on a first run, compile) what numba compiles before the nodes start: the plant model,
    the cycle's kinematics, the law's step. numba caches it next to the code (`__pycache__`, or
    $NUMBA_CACHE_DIR; ~/.cache/numba where the tree is read-only): a later run loads it in well under a
    second. When it takes longer than `after_s` (an empty cache), it says so, then every 10 s, then how
    long it took (returned; None when it said nothing)."""
    import threading
    done = threading.Event()
    t0 = time.perf_counter()
    said = []

    def ticker():
        if done.wait(after_s):
            return
        said.append(True)
        say("compiling the plant model (first run only: numba compiles it once and keeps it in its cache; "
            "about 10 s on a quiet 2-core machine, a minute or more on a busy one) ...")
        while not done.wait(10.0):
            say(f"  still compiling: {time.perf_counter() - t0:.0f} s")
    thread = threading.Thread(target=ticker, name="warm-up", daemon=True)
    thread.start()
    try:
        machine = load_machine(profile.machine)
        scenario = load_scenario(cfg.scenario)
        table = cycle_table(scenario, machine, profile.timing.period)   # the kinematics (kept for the run)
        if plant and not is_fmu_profile(profile):      # an FMU plant has no compiled kernel of ours
            model = make_plant_model(profile, machine, scenario.get("plant"))
            model.reset(table.position[0])
            model.step(profile.timing.period, np.zeros(3), np.zeros(3))
            model.close()
        # the supervisor's and the E2E counter check's kernels: its constructor loads (or compiles) them
        Supervisor(profile.timing, np.ones(3))
        if controller:
            # the law's step, and the gateway's compiled update for it (gateway/tick.py) and its position
            # frames' reader (gateway/inputs.py): the parts load them when built
            from dbc.codec import BusContract
            from exhil.running.run import START_DELAY, build_control
            from gateway.assembly import build_parts
            machine, _, law, table, ff = build_control(profile, cfg)
            law.reset(np.zeros(3))
            law.update(np.zeros(3))
            parts = build_parts(profile, BusContract.from_profile(profile), machine, law, table, ff,
                                start_delay=START_DELAY)
            if parts.inputs is not None:
                parts.inputs.position_reader(0)
    finally:
        done.set()
        thread.join()
    if not said:
        return None
    took = time.perf_counter() - t0
    say(f"compiled in {took:.0f} s; later runs load it from numba's cache")
    return took


def compile_simulation(say=print) -> float:
    """Compile (or load) the bus-free simulation's loop of every shipped law (exhil/running/sim_loop.py)
    and the nodes' kernels, once, with a short cycle: the test command does it before its sessions, so
    that their processes and workers load numba's cache instead of compiling the same code side by side.
    Returns the seconds it took."""
    from exhil.running.engine import scenario_file, shipped_scenario
    from exhil.running.sim import simulate
    from exhil.studies.tune import truncated_scenario
    from gateway.controllers.base import list_controllers

    t0 = time.perf_counter()
    short = scenario_file(shipped_scenario(truncated_scenario(load_scenario("s1"), 0.65, "s1")))
    for law in ("fo-astsmc", "pid", "tsmc", "afsmc"):
        if law in list_controllers():
            simulate(RunConfig(scenario=short, controller=law))
    warm_up(RunConfig(), _bench_profile(), say=lambda line: None)
    took = time.perf_counter() - t0
    say(f"the simulation and the nodes' kernels compiled or loaded in {took:.1f} s (numba's cache)")
    return took


def _bench_profile() -> Profile:
    from exhil.running.run import resolve_profile
    return resolve_profile(RunConfig())


if __name__ == "__main__":
    compile_simulation()
