"""Benchmark of the position sensors' model (plant_server/sensor_model.py): cost per tick.

    python -m exhil.benchmarks.sensors [--ticks 20000] [--rounds 5]

Three sensor configurations: the bench profile's machine (ideal sensors), noise only (scenario S3's
`sensor_noise`) and the realistic machine's (conditioner, own drifting clocks and phases, latency and
jitter). For each, per tick, median over the rounds:
- `SensorModel.readings` called from Python, as the plant node and the bus-free simulation call it
  (the list of (sensor, position, lost) built);
- the kernel `sensor_readings` called from a compiled loop, as the compiled simulation calls it.
Then the kernel's compile time with an empty numba cache, in a fresh process (--no-compile to skip).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from exhil_lib.machine import load_machine

T = 0.001


def cases() -> list[tuple[str, object]]:
    realistic = load_machine("realistic").sensors
    noise_only = dataclasses.replace(realistic, bandwidth=0.0, clock_drift=(0.0,) * 3, phase=(0.0,) * 3,
                                     latency=0.0, latency_jitter=0.0, frame_loss=0.0)
    return [("bench profile (mini_excavator: ideal sensors)", load_machine("mini_excavator").sensors),
            ("noise only (scenario S3)", noise_only),
            ("realistic machine", realistic)]


def _truth(ticks: int) -> np.ndarray:
    k = np.arange(ticks, dtype=float)[:, None]
    return 0.3 + 1e-5 * k * np.array([1.0, -0.5, 0.7])       # moving, so the conditioner has work


def python_us(cfg, ticks: int) -> float:
    from plant_server.sensor_model import SensorModel
    model = SensorModel(cfg, T)
    truth = _truth(ticks)
    rows = [truth[k] for k in range(ticks)]
    t0 = time.perf_counter()
    for y in rows:
        model.readings(y)
    return (time.perf_counter() - t0) / ticks * 1e6


def compiled_us(cfg, ticks: int) -> float | None:
    try:
        from plant_server.sensor_model import sensor_readings
    except ImportError:                 # before the kernel existed
        return None
    from plant_server.sensor_model import SensorModel
    loop = _loop()
    model = SensorModel(cfg, T)
    truth = _truth(ticks)
    cap = model.frames_capacity
    out_sensor, out_value, out_lost = np.zeros(cap, np.int64), np.zeros(cap), np.zeros(cap, np.bool_)
    loop(model.kernel_state, model.rng, truth[:2], out_sensor, out_value, out_lost)   # compile / load
    model = SensorModel(cfg, T)
    t0 = time.perf_counter()
    loop(model.kernel_state, model.rng, truth, out_sensor, out_value, out_lost)
    return (time.perf_counter() - t0) / ticks * 1e6


_LOOP = None


def _loop():
    global _LOOP
    if _LOOP is None:
        from numba import njit
        from plant_server.sensor_model import sensor_readings

        @njit(nogil=True)
        def loop(state, rng, truth, out_sensor, out_value, out_lost):
            frames = 0
            for k in range(truth.shape[0]):
                frames += sensor_readings(state, rng, truth[k], out_sensor, out_value, out_lost)
            return frames
        _LOOP = loop
    return _LOOP


def compile_s() -> tuple[float, float] | None:
    """The kernels' first call (SensorModel's warm-up) in a fresh process whose numba cache directory
    is empty, then in another fresh process that loads them from that cache."""
    code = ("import time, numpy as np\n"
            "from exhil_lib.machine import load_machine\n"
            "import plant_server.sensor_model as sm\n"
            "if not hasattr(sm, 'sensor_readings'): print('none'); raise SystemExit\n"
            "sensors = load_machine('realistic').sensors\n"
            "t0 = time.perf_counter()\n"
            "sm.SensorModel(sensors, 0.001)\n"                                # warms (compiles) in __init__
            "print(time.perf_counter() - t0)\n")
    times = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            text = out.stdout.strip()
            if text == "none":
                return None
            times.append(float(text))
    return times[0], times[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--no-compile", action="store_true", help="skip the compile-time measurement")
    a = ap.parse_args(argv)
    print(f"SensorModel per tick (T = {T * 1e3:g} ms, {a.ticks} ticks, median of {a.rounds} rounds):")
    print(f"  {'case':48s} {'readings (Python)':>18s} {'kernel (njit loop)':>19s}")
    for name, cfg in cases():
        py = float(np.median([python_us(cfg, a.ticks) for _ in range(a.rounds)]))
        jit = [compiled_us(cfg, a.ticks) for _ in range(a.rounds)]
        jit_text = "-" if jit[0] is None else f"{float(np.median(jit)):15.3f} us"
        print(f"  {name:48s} {py:15.2f} us {jit_text:>19s}")
    if not a.no_compile:
        c = compile_s()
        if c is not None:
            print(f"SensorModel's construction (its warm-up compiles the kernels), fresh process: "
                  f"{c[0]:.2f} s with an empty numba cache, {c[1]:.2f} s loading them from it")


if __name__ == "__main__":
    main()
