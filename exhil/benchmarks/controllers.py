"""Cost of one controller update() for three joints: median and p99 in microseconds.

    python -m exhil.benchmarks.controllers [--controller NAME ...] [--n 20000] [--period 0.001]

Each installed controller (or the named ones) is built from its default gain file, reset, and fed a
precomputed, realistic error signal (a few mm, slowly varying, with 10 um quantisation); the time of
each update() call alone is measured with perf_counter_ns. The garbage collector stays enabled, as in
the gateway.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gateway.controllers.base import default_gain_set, list_controllers, load_gains, make_controller


def bench(name: str, n: int = 20000, period: float = 0.001, warmup: int = 2000) -> dict:
    ctrl = make_controller(name, load_gains(default_gain_set(name)), period)
    t = np.arange(n + warmup) * period
    rng = np.random.default_rng(1)
    errors = 2e-3 * np.sin(2 * np.pi * np.array([0.3, 0.5, 0.7])[None, :] * t[:, None])
    errors += 5e-4 * rng.standard_normal(errors.shape)
    errors = np.round(errors / 1e-5) * 1e-5
    rows = [errors[k].copy() for k in range(len(t))]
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
    return {"name": name, "n": n, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "p999_us": float(np.percentile(us, 99.9)), "max_us": float(us.max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", action="append", help="controller name (default: all registered)")
    ap.add_argument("--n", type=int, default=20000, help="timed updates per controller")
    ap.add_argument("--period", type=float, default=0.001, help="control period, s")
    args = ap.parse_args(argv)
    names = args.controller or list_controllers()
    print(f"{'controller':12s} {'median':>9s} {'p99':>9s} {'p99.9':>9s} {'max':>9s}   (us per update, "
          f"{args.n} calls)")
    for name in names:
        r = bench(name, args.n, args.period)
        print(f"{name:12s} {r['median_us']:9.1f} {r['p99_us']:9.1f} {r['p999_us']:9.1f} {r['max_us']:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
