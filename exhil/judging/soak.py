"""`python -m exhil.judging.soak`: the robustness checks that take too long for the test command, run with CPU
hogs beside them (a loaded host), each printing its figures.

    python -m exhil.judging.soak late-join [--runs 20] [--hogs 3] [--seconds 3] [--stall 2.0]
        plant and ECU in their own processes over udp_multicast in real time; a gateway started RUNS
        times, each for SECONDS: which latched a fault, how many frames each dropped as stale at its
        start, and how many the kernel dropped (before its loop, in it). --stall: each gateway is
        stopped (SIGSTOP) for that long once it says its bus is open, then continued (SIGCONT).
    python -m exhil.judging.soak lifecycle [--repeat 10] [--hogs 3] [--only TEXT]
        the named lifecycle sequences (exhil/judging/lifecycle.py), REPEAT times in a row.
    python -m exhil.judging.soak faults [--repeat 10] [--hogs 0] [--bus socketcan:vcan0] [--only TEXT]
        cases of the fault matrix (exhil/judging/faults.py), REPEAT times in a row (inside user-mode Linux for
        vcan: python -m exhil.uml --timeout 7200 -- python -m exhil.judging.soak faults --bus socketcan:vcan0 ...).

A hog is `python -c 'while True: pass'`, at the soak's own priority; the hogs are ended by their pids.
Exit 0 when every run passed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the bench's relaxed timeouts of the late-join test (hil_tests/test_sequences.py)
RELAXED = ["--timing=sensor_timeout=0.25", "--timing=valve_timeout=0.1", "--timing=heartbeat_timeout=0.3",
           "--timing=overrun_streak=1000", "--timing=max_counter_delta=15"]


@contextmanager
def hogs(n: int):
    from exhil.running.launch import cpu_hogs
    procs = cpu_hogs(n)
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _spawn(log: Path, *argv: str, stdout=None):
    """`exhil ARGV` in a process of its own (exhil/running/launch.py), logging to `log`, or to `stdout` if given."""
    from exhil.running import launch
    if stdout is None:
        return launch.start_node(log.stem, list(argv), log, cwd=ROOT, text=True)
    return launch.spawn([sys.executable, "-m", "exhil.cli", *argv], name=log.stem, stdout=stdout,
                        stderr=subprocess.STDOUT, cwd=ROOT, text=True)


def _stop(*procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.signal_all(signal.SIGTERM)
    for p in procs:
        p.wait_or_kill(10)


def _wait_for_status(common: list[str], timeout: float) -> bool:
    """Until a GATEWAY_STATUS frame is on the bus (a gateway's loop has begun)."""
    from dbc.codec import BusContract
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import load_profile
    profile = load_profile("bench").with_bus(common[common.index("--bus") + 1])
    fid = BusContract.from_profile(profile).frame_id("gateway.state")
    bus = open_bus(profile.bus)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id == fid:
                return True
        return False
    finally:
        bus.shutdown()


def late_gateway(common: list[str], work: Path, k: int, seconds: float, stall: float | None,
                 loop_stall: float | None = None) -> dict:
    """One gateway joining the running bench (optionally stalled between its bus opening and its loop,
    and again in its loop, 1.5 s after it continued)."""
    report = work / f"gw{k}.json"
    p = _spawn(work / f"gw{k}.log", "--log-level", "info", "gateway", *common, "--max-time", str(seconds),
               "--report", str(report), stdout=subprocess.PIPE)
    out = []
    stalled = None
    if stall or loop_stall:
        for line in p.stdout:
            out.append(line)
            if "bus open" in line:
                if stall:
                    os.kill(p.pid, signal.SIGSTOP)
                    t = time.monotonic()
                    time.sleep(stall)
                    os.kill(p.pid, signal.SIGCONT)
                    stalled = time.monotonic() - t
                break
        if loop_stall:
            _wait_for_status(common, 60)         # its loop runs: its status frames are on the bus
            time.sleep(0.5)
            os.kill(p.pid, signal.SIGSTOP)
            time.sleep(loop_stall)
            os.kill(p.pid, signal.SIGCONT)
    rest, _ = p.communicate(timeout=120)
    out.append(rest or "")
    text = "".join(out)
    r = {"run": k, "rc": p.returncode, "stalled_s": stalled, "traceback": "Traceback" in text}
    if report.exists():
        loop = json.loads(report.read_text())["loop"]
        r.update(latched=loop["faults"]["latched"], reason=loop["faults"]["reason"],
                 stale_discarded=loop.get("stale_discarded"), kernel_drops=loop.get("kernel_drops"),
                 caught_up=loop.get("caught_up_frames"), overruns=loop.get("overruns"),
                 skipped=loop.get("skipped_deadlines"))
    else:
        r.update(latched="no report", reason=text[-300:])
    return r


def cmd_late_join(args) -> int:
    work = Path(tempfile.mkdtemp(prefix="exhil-soak-late-"))
    bus = args.bus or "udp_multicast:239.74.171.42:43742"
    timing = ([] if args.profile_timing else RELAXED) + [f"--timing={t}" for t in args.timing or []]
    common = ["--bus", bus, "--mode", "realtime", "--no-telemetry", *timing]
    print(f"timing: {' '.join(timing) or 'the bench profile'}", flush=True)
    results = []
    with hogs(args.hogs):
        procs = [_spawn(work / "plant.log", "plant", *common), _spawn(work / "ecu.log", "ecu", "run", *common)]
        try:
            time.sleep(3.0)                             # the bench has been running for a while
            for k in range(args.runs):
                r = late_gateway(common, work, k, args.seconds, args.stall, args.loop_stall)
                results.append(r)
                print(json.dumps(r), flush=True)
        finally:
            _stop(*procs)
    bad = [r for r in results if r["latched"] != "NONE" or r["traceback"]]
    print(f"late join: {len(results) - len(bad)} of {len(results)} gateways latched no fault "
          f"({args.hogs} CPU hogs{f', stalled {args.stall} s before the loop' if args.stall else ''}"
          f"{f', {args.loop_stall} s in it' if args.loop_stall else ''}); "
          f"stale frames dropped at start: {_spread([r.get('stale_discarded') for r in results])}; "
          f"kernel drops before the loop: {_spread([(r.get('kernel_drops') or {}).get('at_start') for r in results])}, "
          f"in the loop: {_spread([(r.get('kernel_drops') or {}).get('in_loop') for r in results])}; work {work}")
    for r in bad:
        print(f"  run {r['run']}: {r['latched']}: {r['reason']}")
    return 0 if not bad else 1


def _spread(values) -> str:
    v = sorted(x for x in values if x is not None)
    if not v:
        return "-"
    return f"{v[0]}-{v[-1]} (median {v[len(v) // 2]})"


def cmd_lifecycle(args) -> int:
    from exhil.judging.lifecycle import run_cases
    rounds = []
    with hogs(args.hogs):
        for n in range(args.repeat):
            res = run_cases(only=args.only, progress=lambda *_: None)
            failed = [r for r in res if not r["ok"]]
            rounds.append(failed)
            print(f"round {n + 1}: {len(res) - len(failed)} of {len(res)} sequences passed"
                  + "".join(f"\n  {r['name']}: {'; '.join(r['violations'] + r['refused'])}" for r in failed),
                  flush=True)
    bad = sum(1 for f in rounds if f)
    print(f"lifecycle: {len(rounds) - bad} of {len(rounds)} rounds passed every named sequence ({args.hogs} CPU hogs)")
    return 0 if not bad else 1


def cmd_faults(args) -> int:
    from exhil.judging.faults import run_matrix
    from exhil_lib.profile import load_profile
    profile = load_profile("bench")
    rounds = []
    with hogs(args.hogs):
        for n in range(args.repeat):
            res = run_matrix(profile, args.bus, only=args.only, progress=lambda *_: None)
            failed = [r for r in res if not (r.detected and r.recovered and r.time_to_neutral_ms is not None
                                             and not r.crashed)]
            rounds.append(failed)
            print(f"round {n + 1}: {len(res) - len(failed)} of {len(res)} cases passed"
                  + "".join(f"\n  {r.name}: detected as {r.detected_as}, neutral after {r.time_to_neutral_ms} ms, "
                            f"recovered {r.recovered}; {r.detail}" for r in failed), flush=True)
    bad = sum(1 for f in rounds if f)
    print(f"faults: {len(rounds) - bad} of {len(rounds)} rounds passed every case ({args.bus or 'udp_multicast'}, "
          f"{args.hogs} CPU hogs)")
    return 0 if not bad else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m exhil.judging.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    lj = sub.add_parser("late-join")
    lj.add_argument("--runs", type=int, default=20)
    lj.add_argument("--hogs", type=int, default=3)
    lj.add_argument("--seconds", type=float, default=3.0)
    lj.add_argument("--stall", type=float, default=None, help="s stopped between its bus opening and its loop")
    lj.add_argument("--loop-stall", type=float, default=None, help="s stopped in its loop")
    lj.add_argument("--bus")
    lj.add_argument("--profile-timing", action="store_true", help="the bench profile's timeouts, not the relaxed ones")
    lj.add_argument("--timing", action="append", metavar="KEY=VALUE", help="over them, e.g. max_counter_delta=1")
    lj.set_defaults(func=cmd_late_join)
    lc = sub.add_parser("lifecycle")
    lc.add_argument("--repeat", type=int, default=10)
    lc.add_argument("--hogs", type=int, default=3)
    lc.add_argument("--only", action="append")
    lc.set_defaults(func=cmd_lifecycle)
    fm = sub.add_parser("faults")
    fm.add_argument("--repeat", type=int, default=10)
    fm.add_argument("--hogs", type=int, default=0)
    fm.add_argument("--bus")
    fm.add_argument("--only", action="append")
    fm.set_defaults(func=cmd_faults)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))      # the hogs and the nodes end with it
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
