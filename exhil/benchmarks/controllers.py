"""Cost of one controller update() for three joints: median and p99 in microseconds, and of its kernel.

    python -m exhil.benchmarks.controllers [--controller NAME ...] [--n 20000] [--period 0.001] [--compile]

Each installed controller (or the named ones) is built from its default gain file, reset, and fed a
precomputed, realistic error signal (a few mm, slowly varying, with 10 um quantisation); the time of
each update() call alone, from Python as the gateway's node calls it, is measured with perf_counter_ns.
The garbage collector stays enabled, as in the gateway.

For a law with kernels (gateway/controllers/base.py), `kernel` is its kernel_update called from a
compiled loop that takes the kernel as an argument, as the compiled simulation (exhil/running/sim.py)
calls it: the loop's time over the same errors divided by their number, the median of 5 loops.

--compile: the first-call time of each law's kernels (make_controller, which warms them) in a fresh
process with an empty numba cache (NUMBA_CACHE_DIR a new temporary folder), the laws in the order
given: the first pays for the parts they share (the HOSM differentiator).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from numba import njit

from gateway.controllers.base import default_gain_set, list_controllers, load_gains, make_controller


@njit(nogil=True)      # not cached: numba cannot cache a function that takes another as an argument
def _kernel_loop(update, state, errors, out):
    """The compiled simulation's way: the law's kernel_update (a dispatcher argument) once per row."""
    for k in range(errors.shape[0]):
        update(state, errors[k], out)


def _errors(n: int, period: float) -> np.ndarray:
    t = np.arange(n) * period
    rng = np.random.default_rng(1)
    errors = 2e-3 * np.sin(2 * np.pi * np.array([0.3, 0.5, 0.7])[None, :] * t[:, None])
    errors += 5e-4 * rng.standard_normal(errors.shape)
    return np.round(errors / 1e-5) * 1e-5


def bench(name: str, n: int = 20000, period: float = 0.001, warmup: int = 2000) -> dict:
    ctrl = make_controller(name, load_gains(default_gain_set(name)), period)
    errors = _errors(n + warmup, period)
    rows = [errors[k].copy() for k in range(len(errors))]
    ctrl.reset(rows[0])
    for k in range(warmup):
        ctrl.update(rows[k])
    dt = np.empty(n)
    clock = time.perf_counter_ns
    update = ctrl.update
    for k in range(n):
        e = rows[warmup + k]
        t0 = clock()
        update(e)
        dt[k] = clock() - t0
    us = dt / 1000.0
    r = {"name": name, "n": n, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
         "p999_us": float(np.percentile(us, 99.9)), "max_us": float(us.max()), "kernel_us": None}
    kernel = type(ctrl).kernel_update
    if kernel is not None:
        state, out = ctrl.kernel_state, np.zeros(3)
        _kernel_loop(kernel, state, errors[:warmup], out)          # compiles (or loads) the loop
        loops = []
        for _ in range(5):
            ctrl.reset(errors[0])
            t0 = clock()
            _kernel_loop(kernel, state, errors[warmup:], out)
            loops.append((clock() - t0) / 1000.0 / n)
        r["kernel_us"] = float(np.median(loops))
    return r


_COMPILE_PROBE = """
import json, sys, time
t0 = time.perf_counter()
from gateway.controllers.base import default_gain_set, load_gains, make_controller
import gateway.controllers.fo_astsmc, gateway.controllers.pid, gateway.controllers.tsmc, gateway.controllers.afsmc
times = {"import_s": time.perf_counter() - t0}
for name in sys.argv[1:]:
    g = load_gains(default_gain_set(name))
    t0 = time.perf_counter()
    make_controller(name, g, 0.001)
    times[name] = time.perf_counter() - t0
print(json.dumps(times))
"""


def compile_times(names: list[str]) -> dict:
    """make_controller's time per law (the kernels compiled at their first call) with an empty cache."""
    with tempfile.TemporaryDirectory(prefix="exhil-numba-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold = subprocess.run([sys.executable, "-c", _COMPILE_PROBE, *names], env=env, capture_output=True,
                              text=True, check=True)
        warm = subprocess.run([sys.executable, "-c", _COMPILE_PROBE, *names], env=env, capture_output=True,
                              text=True, check=True)
    return {"cold": json.loads(cold.stdout), "cached": json.loads(warm.stdout)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", action="append", help="controller name (default: all registered)")
    ap.add_argument("--n", type=int, default=20000, help="timed updates per controller")
    ap.add_argument("--period", type=float, default=0.001, help="control period, s")
    ap.add_argument("--compile", action="store_true",
                    help="also the kernels' first-call time in a fresh process with an empty numba cache")
    args = ap.parse_args(argv)
    names = args.controller or list_controllers()
    print(f"{'controller':12s} {'median':>9s} {'p99':>9s} {'p99.9':>9s} {'max':>9s} {'kernel':>9s}   (us per update "
          f"from Python, {args.n} calls; kernel: per call from a compiled loop)")
    for name in names:
        r = bench(name, args.n, args.period)
        kernel = "-" if r["kernel_us"] is None else f"{r['kernel_us']:.2f}"
        print(f"{name:12s} {r['median_us']:9.1f} {r['p99_us']:9.1f} {r['p999_us']:9.1f} {r['max_us']:9.1f} {kernel:>9s}")
    if args.compile:
        t = compile_times(names)
        print("first make_controller in a fresh process, s (empty numba cache / cache written):")
        print(f"  {'imports':12s} {t['cold']['import_s']:7.2f} / {t['cached']['import_s']:.2f}")
        for name in names:
            print(f"  {name:12s} {t['cold'][name]:7.2f} / {t['cached'][name]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
