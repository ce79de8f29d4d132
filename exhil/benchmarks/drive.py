"""Cost of the gateway's drive chain per tick (issue 24): from Python as the node calls it, and its kernels
from a compiled loop as the bus-free simulation will.

    python -m exhil.benchmarks.drive [--profile bench] [--controller fo-astsmc] [--repeat 3] [--no-compile]

The gateway's parts are built as the bus-free simulation builds them (gateway/assembly.py build_parts, no
frames), START given at once; each tick the three positions are the cycle table's row plus a few um of
smooth offset (the supervisor's checks pass, the cycle runs from its start pose to its end), written
into the measurements and the supervisor as the inputs would. Figures, per call, medians over the cycle's
ticks (the median of --repeat passes, each on parts built afresh):

  Drive.update          the drive alone (the verdict computed before, untimed)
  GatewayParts.update   the supervisor's evaluate + the drive, as the node's tick calls it
  kernels from njit     drive_begin + a dummy njit controller (a P law) + drive_finish, called from an njit
                        loop over the same ticks (total / ticks); only where the drive has kernels
  compile               the first build of the drive chain's parts in a fresh process with an empty numba
                        cache (NUMBA_CACHE_DIR a new directory), then again with that cache (loaded)

The garbage collector stays enabled, as in the gateway.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np


def _parts(profile_name: str, controller_name: str):
    from dbc.codec import BusContract
    from exhil.running.run import START_DELAY, RunConfig, build_control, resolve_profile
    from gateway.assembly import build_parts
    cfg = RunConfig(profile=profile_name, controller=controller_name)
    profile = resolve_profile(cfg)
    machine, _scenario, controller, table, ff = build_control(profile, cfg)
    contract = BusContract.from_profile(profile)
    parts = build_parts(profile, contract, machine, controller, table, ff, start_delay=START_DELAY, frames=False)
    parts.on_ecu_cycle(0, False, True)     # the lockstep handshake: the ECU heard, then START
    parts.on_ecu_cycle(1, True, False)
    return parts, table, profile.timing.period, START_DELAY


def _ticks(table, period: float, start_delay: float):
    """(times, positions (n, 3)): the cycle's rows from the start delay on, a smooth offset of a few um."""
    k0 = math.ceil(start_delay / period) + 1
    n = k0 + table.n + 50
    k = np.arange(n)
    rows = np.clip(k - k0, 0, table.n - 1)
    offset = 3e-6 * np.sin(2 * np.pi * np.array([0.7, 1.1, 1.3])[None, :] * (k * period)[:, None])
    return k * period, np.ascontiguousarray(table.position[rows] + offset)


def _feed(parts, i_tick: int, t: float, positions: np.ndarray) -> None:
    meas, sup = parts.measurements, parts.supervisor
    for i in range(3):
        meas.position[i] = float(positions[i_tick, i])
        meas.position_time[i] = t
        sup.on_position_value(i, meas.position[i], 0, t)


def python_pass(profile_name: str, controller_name: str) -> dict:
    """Drive.update and GatewayParts.update per call, us (medians over the ticks), on parts built afresh."""
    out = {}
    clock = time.perf_counter_ns
    for what in ("drive", "parts"):
        parts, table, period, delay = _parts(profile_name, controller_name)
        times, positions = _ticks(table, period, delay)
        dt = np.empty(len(times))
        driving = 0
        meas, sup, drive = parts.measurements, parts.supervisor, parts.drive
        for k, t in enumerate(times.tolist()):
            _feed(parts, k, t, positions)
            if what == "drive":
                tick = meas.tick_position
                tick[:] = meas.position
                verdict = sup.evaluate(t, meas.position, meas.position_time, ecu_age=0.0, ecu_enabled=True,
                                       estop=False, last_command=parts.command.command)
                t0 = clock()
                d = drive.update(t, verdict, tick)
                dt[k] = clock() - t0
            else:
                t0 = clock()
                d = parts.update(t, 0.0, True, False)
                dt[k] = clock() - t0
            driving += d
        if sup.fault_code or parts.sequencer.phase != "done":
            raise RuntimeError(f"the benchmark's cycle did not run: {sup.fault}, {parts.sequencer.phase}")
        us = dt / 1000.0
        out[what] = {"p50_us": float(np.median(us)), "mean_us": float(us.mean()), "p99_us": float(np.percentile(us, 99)),
                     "ticks": len(us), "driving_ticks": driving}
    return out


def kernel_pass(profile_name: str, controller_name: str) -> dict | None:
    """drive_begin + a dummy njit controller + drive_finish from an njit loop: us per tick."""
    import gateway.drive as drive_module
    if not hasattr(drive_module, "drive_begin"):
        return None                  # a drive without kernels (the code before issue 24)
    from numba import njit
    from gateway.drive import drive_begin, drive_finish
    from gateway.drive_state import DV_ERROR

    @njit(nogil=True)
    def p_reset(gain, error0):
        pass

    @njit(nogil=True)
    def p_update(gain, error, out):
        for i in range(3):
            out[i] = gain[i] * error[i]

    @njit(nogil=True)
    def loop(state, gain, times, positions, feedback):
        driving = 0
        for k in range(times.shape[0]):
            code = drive_begin(state, times[k], True, 0, True, positions[k])
            if code:
                error = state[2][DV_ERROR]
                if code == 1:
                    p_reset(gain, error)
                p_update(gain, error, feedback)
                driving += drive_finish(state, feedback)
        return driving

    parts, table, period, delay = _parts(profile_name, controller_name)
    times, positions = _ticks(table, period, delay)
    gain, feedback = np.full(3, 20.0), np.zeros(3)
    fresh = [a.copy() for a in parts.drive.kernel_state]
    loop(tuple(a.copy() for a in fresh), gain, times[:10], positions[:10], feedback)       # compile
    state = tuple(a.copy() for a in fresh)
    t0 = time.perf_counter_ns()
    driving = loop(state, gain, times, positions, feedback)
    us = (time.perf_counter_ns() - t0) / 1000.0 / len(times)
    return {"per_tick_us": us, "ticks": len(times), "driving_ticks": int(driving)}


_COMPILE_CHILD = """
import time
t0 = time.perf_counter()
import numpy as np
from exhil.running.run import RunConfig, build_control, resolve_profile
cfg = RunConfig(profile={profile!r})
profile = resolve_profile(cfg)
machine, _s, _c, table, _ff = build_control(profile, cfg)
t1 = time.perf_counter()
from gateway.core import ControlCore
from gateway.drive import Drive
from gateway.feedforward import ValveOutputStage, VelocityFeedforward
from gateway.interlock import StartInterlock
from gateway.sequencer import Sequencer
t2 = time.perf_counter()
seq = Sequencer(table, 0.1)
core = ControlCore(None, VelocityFeedforward(machine), ValveOutputStage(profile.valves))
drive = Drive(None, seq, StartInterlock(seq), core, np.ones(3))
t3 = time.perf_counter()
print(t3 - t2)
"""


def compile_times(profile_name: str) -> dict:
    """s to build the drive chain's parts (their warm-ups: numba compiles or loads the kernels) in a fresh
    process: with an empty cache, then with the cache that run wrote."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="exhil-numba-cache-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for what in ("empty_cache_s", "cached_s"):
            r = subprocess.run([sys.executable, "-c", _COMPILE_CHILD.format(profile=profile_name)], env=env,
                               capture_output=True, text=True, check=True)
            out[what] = float(r.stdout)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="bench")
    ap.add_argument("--controller", default="fo-astsmc")
    ap.add_argument("--repeat", type=int, default=3, help="passes (parts built afresh each); medians of them")
    ap.add_argument("--no-compile", action="store_true", help="leave out the compile-time figure")
    ap.add_argument("--json", help="write the figures as JSON to this file")
    args = ap.parse_args(argv)
    passes = [python_pass(args.profile, args.controller) for _ in range(args.repeat)]
    kernels = [kernel_pass(args.profile, args.controller) for _ in range(args.repeat)]
    res = {"profile": args.profile, "controller": args.controller, "repeat": args.repeat}
    for what, label in (("drive", "Drive.update"), ("parts", "GatewayParts.update")):
        res[what] = {k: statistics.median(p[what][k] for p in passes) for k in ("p50_us", "mean_us", "p99_us")}
        r = res[what]
        print(f"{label:22s} p50 {r['p50_us']:7.2f} us  mean {r['mean_us']:7.2f} us  p99 {r['p99_us']:7.2f} us"
              f"   (per call, {passes[0][what]['ticks']} ticks, median of {args.repeat})")
    if kernels[0] is not None:
        res["kernels_njit_per_tick_us"] = statistics.median(k["per_tick_us"] for k in kernels)
        print(f"{'kernels from njit':22s} {res['kernels_njit_per_tick_us']:7.3f} us per tick (drive_begin + dummy "
              f"controller + drive_finish, {kernels[0]['ticks']} ticks, median of {args.repeat})")
    else:
        print("kernels from njit      (this drive has no kernels)")
    if not args.no_compile:
        c = res["compile"] = compile_times(args.profile)
        print(f"{'compile':22s} {c['empty_cache_s']:7.2f} s with an empty numba cache, {c['cached_s']:.2f} s "
              f"from the cache (the drive chain's parts built in a fresh process)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
