"""Cost of the supervisor's per-frame and per-tick checks and of the E2E counter check:
`python -m exhil.benchmarks.supervisor [--n 20000] [--json F]`.

From Python, as the gateway's node calls them (gateway/inputs.py per position frame, GatewayParts.update per
tick), on the bench profile's supervisor: `Supervisor.on_position_value` (three joints, slowly moving
positions with 10 um steps), `Supervisor.evaluate` (the Measurements' lists, the drive's command array),
`SequenceChecker.check`, and a position frame's checks as gateway/inputs.py makes them (the counter, the
supervisor's counter and value checks: before the kernels three Python calls, now one compiled call). Then the compiled kernels alone (gateway/supervisor.py, dbc/e2e.py), called from
another compiled function in a loop over the same inputs, as the compiled simulation loop calls them:
supervisor_on_position_value, supervisor_evaluate, sequence_check. Each figure is the median of 5 blocks of
`--n` calls, in nanoseconds per call. No fault is raised (the inputs are plausible).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from exhil_lib.machine import JOINTS, load_machine
from exhil_lib.profile import load_profile

BLOCKS = 5


def _inputs(n: int, period: float):
    t = np.arange(n) * period
    pos = 0.2 + 0.05 * np.sin(2 * np.pi * 0.3 * t[:, None] + np.array([0.0, 1.0, 2.0])[None, :])
    return t, np.round(pos / 1e-5) * 1e-5


def _supervisor():
    from gateway.supervisor import Limits, Supervisor
    profile = load_profile("bench")
    machine = load_machine(profile.machine)
    strokes = np.array([machine.cylinders[j].stroke for j in JOINTS])
    return profile, Supervisor(profile.timing, strokes, Limits.from_profile(profile))


def _median_ns(run, n: int) -> float:
    per = []
    for _ in range(BLOCKS):
        t0 = time.perf_counter_ns()
        run()
        per.append((time.perf_counter_ns() - t0) / n)
    return statistics.median(per)


def bench_python(n: int) -> dict:
    from dbc.e2e import SequenceChecker
    profile, sup = _supervisor()
    T = profile.timing.period
    t, pos = _inputs(n, T)
    rows = [[float(v) for v in r] for r in pos]
    times = [float(v) for v in t]
    out: dict[str, float] = {}

    # the positions run on from where the last block left them: each block starts a new time axis
    base = [0.0]

    def values_block():
        f = sup.on_position_value
        b = base[0]
        for k in range(n):
            f(k % 3, rows[k][k % 3], 0, b + times[k])
        base[0] = b + n * T + 1.0
    sup.reset(0.0)
    values_block()                                   # warm
    out["on_position_value_ns"] = _median_ns(values_block, n)

    profile, sup = _supervisor()
    position = [0.2, 0.3, 0.4]
    position_time = [0.0, 0.0, 0.0]
    command = np.zeros(3)
    evaluate = sup.evaluate
    clock = [0.0]

    def ticks():
        now = clock[0]
        for k in range(n):
            now += T
            position_time[0] = position_time[1] = position_time[2] = now
            evaluate(now, position, position_time, ecu_age=0.0, ecu_enabled=True, estop=False,
                     last_command=command, overruns=0)
        clock[0] = now
    ticks()
    out["evaluate_ns"] = _median_ns(ticks, n)
    if sup.fault_code:
        raise SystemExit(f"benchmark inputs raised a fault: {sup.fault_reason}")

    # a position frame, as gateway/inputs.py checks it: the counter, then the value
    profile, sup = _supervisor()
    seq = SequenceChecker(max_delta=profile.timing.max_counter_delta, resync_after=profile.timing.sensor_timeout)
    try:
        from gateway.supervisor import supervisor_position_frame
    except ImportError:                      # the code before the kernels: three Python calls
        supervisor_position_frame = None
    frame_clock, frame_counter = [0.0], [0]

    def frames():
        b, c = frame_clock[0], frame_counter[0]
        if supervisor_position_frame is None:
            check, ok, value = seq.check, sup.position_counter_ok, sup.on_position_value
            for k in range(n):
                c = (c + 1) & 15
                now = b + times[k]
                if ok(0, check(c, now), c, now):
                    value(0, rows[k][0], 0, now)
        else:
            frame_checks, sup_state, seq_state = supervisor_position_frame, sup.kernel_state, seq.kernel_state
            for k in range(n):
                c = (c + 1) & 15
                now = b + times[k]
                r = frame_checks(sup_state, seq_state, 0, True, c, rows[k][0], 0, now)
                if r >> 1 != sup.latches_seen:
                    sup.collect()
        frame_clock[0], frame_counter[0] = b + n * T + 1.0, c
    frames()
    out["position_frame_ns"] = _median_ns(frames, n)
    if sup.fault_code:
        raise SystemExit(f"benchmark inputs raised a fault: {sup.fault_reason}")

    seq = SequenceChecker(max_delta=profile.timing.max_counter_delta, resync_after=profile.timing.sensor_timeout)
    check = seq.check
    counter = [0]

    def checks():
        c, now = counter[0], clock[0]
        for k in range(n):
            c = (c + 1) & 15
            now += T
            check(c, now)
        counter[0], clock[0] = c, now
    checks()
    out["sequence_check_ns"] = _median_ns(checks, n)
    return out


def bench_kernels(n: int) -> dict | None:
    try:
        from dbc.e2e import sequence_check
        from gateway.supervisor import supervisor_evaluate, supervisor_on_position_value
    except ImportError:                      # the code before the kernels
        return None
    from numba import njit
    from dbc.e2e import SequenceChecker

    @njit(nogil=True)
    def values_loop(state, t, pos, base):
        for k in range(t.shape[0]):
            supervisor_on_position_value(state, k % 3, pos[k, k % 3], 0, base + t[k])

    @njit(nogil=True)
    def ticks_loop(state, t, positions, position_time, command, base):
        for k in range(t.shape[0]):
            now = base + t[k]
            position_time[0] = position_time[1] = position_time[2] = now
            supervisor_evaluate(state, now, positions, position_time, 0.0, True, False, command, 0)

    @njit(nogil=True)
    def checks_loop(state, t, base):
        c = 0
        for k in range(t.shape[0]):
            c = (c + 1) & 15
            sequence_check(state, c, base + t[k])

    profile, sup = _supervisor()
    T = profile.timing.period
    t, pos = _inputs(n, T)
    out: dict[str, float] = {}
    base = [0.0]

    def run_values():
        values_loop(sup.kernel_state, t, pos, base[0])
        base[0] += n * T + 1.0
    run_values()
    out["on_position_value_ns"] = _median_ns(run_values, n)
    positions, position_time, command = np.array([0.2, 0.3, 0.4]), np.zeros(3), np.zeros(3)

    def run_ticks():
        ticks_loop(sup.kernel_state, t, positions, position_time, command, base[0])
        base[0] += n * T + 1.0
    run_ticks()
    out["evaluate_ns"] = _median_ns(run_ticks, n)
    if sup.fault_code:
        raise SystemExit(f"benchmark inputs raised a fault: {sup.fault_reason}")
    seq = SequenceChecker(max_delta=profile.timing.max_counter_delta, resync_after=profile.timing.sensor_timeout)

    def run_checks():
        checks_loop(seq.kernel_state, t, base[0])
        base[0] += n * T + 1.0
    run_checks()
    out["sequence_check_ns"] = _median_ns(run_checks, n)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per block (default 20000)")
    ap.add_argument("--json", metavar="F", help="write the figures to F")
    a = ap.parse_args(argv)
    result = {"python_ns": bench_python(a.n), "kernel_in_njit_ns": bench_kernels(a.n)}
    for part, figures in result.items():
        if figures is None:
            print(f"{part}: (no kernels in this code)")
            continue
        print(f"{part}: " + ", ".join(f"{k.removesuffix('_ns')} {v:.0f} ns" for k, v in figures.items()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
