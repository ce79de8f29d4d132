"""Benchmark of ExcavatorPlant.step: median and p99 wall time per control period, in microseconds.

    python -m exhil.benchmarks.plant [--steps 20000] [--dt 0.001] [--machine realistic]
                                       [--scheme trapezoidal] [--max-substep 1e-4]
    python -m exhil.benchmarks.plant --nonidealities [--rounds 12]

Runs the plant with changing random commands (a busy hydraulic state, not a resting one) after a
warm-up that triggers compilation (or loads it from numba's cache); --scheme and --max-substep set the
machine's integration (its [integration] table). --nonidealities measures what
each non-ideality costs: the paper's machine with that one on (plant_server/nonidealities.py), and the
realistic machine, interleaved in short blocks (this machine's load drifts), medians per step.

`kernel_replay` times the compiled kernel alone over a recorded command history (the plant accuracy
study and `exhil campaign --benchmark` use it).
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np

from exhil_lib.machine import load_machine, with_plant_overrides
from plant_server import hydraulics as hy
from plant_server.model import ExcavatorPlant
from plant_server.nonidealities import one_at_a_time
from plant_server.sensor_model import SensorModel


def kernel_replay(plant: ExcavatorPlant, dt: float, commands, forces, repeats: int = 1,
                  clock=time.process_time) -> dict:
    """The compiled kernel alone (`hydraulics.advance`, one call a period, the arguments `step` would
    pass it, built beforehand) over the command history commands / forces ((n, 3) each) from the state
    of a plant just reset (its valve drivers' delay line empty), `repeats` times from that state. CPU
    time of each repetition (`clock`), s, and the state it ends in (equal to what `step` gives over the
    same history: the callers check it). The plant itself is left as it was."""
    commands = np.ascontiguousarray(commands, dtype=np.float64)
    forces = np.ascontiguousarray(forces, dtype=np.float64)
    n = len(commands)
    probe = copy.deepcopy(plant)
    probe._set_dt(dt)
    zero = np.zeros(3)
    if probe._history is None:
        applied = [commands[k].copy() for k in range(n)]
        previous, n_prev = applied, 0
    else:       # the valve drivers' delay, as step() applies it from its command history
        m = probe._delay_periods
        applied = [commands[k - m].copy() if k >= m else zero for k in range(n)]
        previous = [commands[k - m - 1].copy() if k >= m + 1 else zero for k in range(n)]
        n_prev = probe._delay_substeps
    loads = [forces[k].copy() for k in range(n)]
    z0, par0 = probe._z.copy(), probe._par.copy()
    cyl, g, out, nsub, h = probe._cyl, probe._g, probe._out, probe._nsub, probe._h
    advance = hy.advance
    cpu = []
    for _ in range(repeats):
        z, par = z0.copy(), par0.copy()
        t0 = clock()
        for k in range(n):
            advance(z, cyl, par, g, applied[k], previous[k], n_prev, loads[k], nsub, h, out)
        cpu.append(clock() - t0)
    return {"cpu_s": cpu, "periods": n, "substeps": nsub, "state": z}


def run(steps: int = 20000, dt: float = 0.001, seed: int = 0, machine=None) -> dict:
    t0 = time.perf_counter()
    plant = ExcavatorPlant(machine or load_machine())
    t_build = time.perf_counter() - t0
    strokes = plant.strokes
    plant.reset(0.5 * strokes)
    rng = np.random.default_rng(seed)
    # commands: a new random level every 0.2 s, with a simple position keeper to stay mid-stroke
    levels = rng.uniform(-1.0, 1.0, size=(steps // 200 + 2, 3))
    fext = np.zeros(3)
    u = np.zeros(3)
    for _ in range(200):  # warm-up
        plant.step(dt, u, fext)
    samples = np.empty(steps)
    st = plant.state
    clock = time.perf_counter_ns
    for k in range(steps):
        u[:] = levels[k // 200]
        u += 4.0 * (0.5 * strokes - st.positions) / strokes
        np.clip(u, -1.0, 1.0, out=u)
        t = clock()
        st = plant.step(dt, u, fext)
        samples[k] = clock() - t
    us = samples / 1000.0
    return {"build_s": t_build, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "substeps": plant.substeps, "steps": steps,
            "realtime_factor": dt * 1e6 / float(np.mean(us))}


def nonideality_costs(rounds: int = 12, block: int = 400, dt: float = 0.001, seed: int = 0) -> list[dict]:
    """Median step time of the paper's machine with each non-ideality on alone, and of the realistic
    machine, measured in interleaved blocks of `block` steps, `rounds` times."""
    paper = load_machine()
    realistic = load_machine("realistic")
    cases = [("paper's machine", paper)]
    cases += [(ni.label, with_plant_overrides(paper, ni.overrides)) for _, ni in one_at_a_time(realistic)]
    cases.append(("realistic machine (all on)", realistic))
    rng = np.random.default_rng(seed)
    levels = rng.uniform(-1.0, 1.0, size=(block // 100 + 2, 3))
    plants = []
    for _, m in cases:
        p = ExcavatorPlant(m)
        p.reset(0.5 * p.strokes)
        for _ in range(100):
            p.step(dt, np.zeros(3))
        plants.append(p)
    samples = [[] for _ in cases]
    clock = time.perf_counter_ns
    fext = np.zeros(3)
    u = np.zeros(3)
    for _ in range(rounds):
        for c, p in enumerate(plants):
            st = p.reset(0.5 * p.strokes)
            for k in range(block):
                u[:] = levels[k // 100]
                u += 4.0 * (0.5 * p.strokes - st.positions) / p.strokes
                np.clip(u, -1.0, 1.0, out=u)
                t = clock()
                st = p.step(dt, u, fext)
                samples[c].append(clock() - t)
    base = float(np.median(samples[0])) / 1000.0
    return [{"case": name, "median_us": float(np.median(s_)) / 1000.0,
             "extra_us": float(np.median(s_)) / 1000.0 - base} for (name, _), s_ in zip(cases, samples)]


def sensor_costs(ticks: int = 20000, dt: float = 0.001) -> list[dict]:
    """SensorModel.readings per tick (called by the plant node and the bus-free simulation, in Python)."""
    import dataclasses
    realistic = load_machine("realistic").sensors
    cases = [("ideal sensors (the paper's machine)", dataclasses.replace(realistic, noise_rms=0.0, bandwidth=0.0,
                                                                       clock_drift=(0.0,) * 3, phase=(0.0,) * 3,
                                                                       latency=0.0, latency_jitter=0.0)),
             ("noise only (scenario S3)", dataclasses.replace(realistic, bandwidth=0.0, clock_drift=(0.0,) * 3,
                                                              phase=(0.0,) * 3, latency=0.0, latency_jitter=0.0)),
             ("the realistic machine's sensors", realistic)]
    out = []
    y = np.array([0.3, 0.3, 0.3])
    for name, cfg in cases:
        model = SensorModel(cfg, dt)
        t0 = time.perf_counter()
        for k in range(ticks):
            y[0] = 0.3 + 1e-5 * k
            model.readings(y)
        out.append({"case": name, "us_per_tick": (time.perf_counter() - t0) / ticks * 1e6})
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--dt", type=float, default=0.001)
    ap.add_argument("--nonidealities", action="store_true", help="what each non-ideality costs (see above)")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--machine", help="a machine name or file (default: the paper's machine)")
    ap.add_argument("--scheme", choices=hy.SCHEMES, help="the integration scheme (default: the machine's)")
    ap.add_argument("--max-substep", type=float, help="the largest substep, s (default: the machine's)")
    a = ap.parse_args(argv)
    if a.nonidealities:
        rows = nonideality_costs(a.rounds, dt=a.dt)
        print(f"ExcavatorPlant.step (dt = {a.dt * 1e3:g} ms), median per step, interleaved blocks x {a.rounds}:")
        for r in rows:
            print(f"  {r['case']:80s} {r['median_us']:6.1f} us  ({r['extra_us']:+5.1f})")
        print("SensorModel.readings, per tick (Python, in the plant node and the bus-free simulation):")
        for r in sensor_costs(dt=a.dt):
            print(f"  {r['case']:80s} {r['us_per_tick']:6.1f} us")
        return
    machine = load_machine(a.machine)
    integration = {k: v for k, v in (("integration.scheme", a.scheme), ("integration.max_substep", a.max_substep))
                   if v is not None}
    machine = with_plant_overrides(machine, integration)
    r = run(a.steps, a.dt, machine=machine)
    print(f"ExcavatorPlant.step ({machine.name}, dt = {a.dt * 1e3:g} ms, {r['substeps']} substeps, "
          f"{machine.integration.scheme}), {r['steps']} steps: "
          f"median {r['median_us']:.1f} us, p99 {r['p99_us']:.1f} us, max {r['max_us']:.0f} us "
          f"(plant alone {r['realtime_factor']:.0f}x real time; construction + compile/cache load "
          f"{r['build_s']:.2f} s)")


if __name__ == "__main__":
    main()
