"""`exhil benchmark`: the figures that say whether the gateway is fit for a 1 kHz loop.

1. lockstep_speed_x: a full S1 cycle in lockstep on the embedded bus, simulated time over wall time
   (the median of the repetitions).
2. compute_us: the controller's update() for three joints, alone (median, p99), on the error sequence
   of a real closed-loop run.
3. Real time, repeated `--repeat` times (default 3), with the plant and the ECU in their own processes on
   a bus that crosses processes (socketcan vcan0 where the kernel has it, udp_multicast otherwise). Each
   repetition measures, over one 22 s cycle:
   - gateway_tick_us: the gateway's whole tick, from its deadline to its valve frame sent;
   - jitter_us: p50 / p99 / p99.9 of |period - 1 ms| of the gateway's loop, and its overruns;
   - floor_jitter_us, floor_overruns: the machine's own floor in the same repetition, as cyclictest
     measures it: an empty loop sleeping to the same absolute deadlines with the same sleep, in the same
     process and thread, while the plant and the ECU run, half before and half after the gateway's run;
   - floor_tick_us: the least a tick can take on this machine and bus, measured just before the gateway's
     run: a loop that waits for each deadline as the gateway does (Inbox.read_until on a socket of the
     same bus, on the same grid) and then sends one frame built beforehand. gateway_tick_us less this is
     the gateway's own work; this is the bus's send right after a wait;
   - latency_us: sensor to valve, as a second listener on the bus sees it (a process of its own, so
     that it takes nothing from the loop): from the arrival of the last position frame before each valve
     command frame to that frame; and bus_latency_us, what the bus itself takes for a frame there (a
     frame from one socket of that listener to another);
   - realtime_tracking: the cycle's RMSE and MAXE, when it completed.
   Before them, once: code_at_deadline_us, what a fixed piece of Python costs in a hot loop and at 1 ms
   deadlines waited for as the gateway waits (select() on a socket, polling the last 0.2 ms): on a shared
   VM the same code runs 1.5-2.3x slower right after a wait, and a tick is code right after a wait.
   The JSON's top-level keys are the median repetition's (by the ratio of gateway to floor p99 jitter);
   `repetitions` lists every one.

Medians and ratios are what to read: the machine is shared and noisy.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from exhil_lib.busio import socketcan_available
from exhil_lib.clock import floor_periods, jitter_stats_us
from exhil_lib.metrics import percentiles_us
from exhil_lib import roles

# the listener's probe frame: an ID no contract maps (the nodes ignore it; the gateway counts it unknown)
PROBE_ID = 0x7FD
PROBES = 500
FLOOR_TICK_S = 3.0      # s of the least tick (floor_ticks), in each repetition just before the gateway's run


def _fixed_work() -> float:
    s = 0.0
    for i in range(60):
        s += (i * 0.5) ** 0.5
    return s


def code_at_deadline(period: float = 0.001, deadlines: int = 2000, poll: float = 0.0002) -> dict:
    """A fixed piece of Python, timed in a hot loop and at each of `deadlines` deadlines waited for as the
    gateway waits for its own (blocked in select() on a socket, then polling the last `poll` s)."""
    import select
    import socket
    pc, mono = time.perf_counter, time.monotonic
    hot = np.empty(10 * deadlines)
    for k in range(len(hot)):
        t = pc()
        _fixed_work()
        hot[k] = pc() - t
    at = np.empty(deadlines)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        t0 = mono() + 0.01
        for k in range(deadlines):
            deadline = t0 + k * period
            wait = deadline - mono() - poll
            if wait > 0.0:
                select.select([sock], [], [], wait)
            while mono() < deadline:
                select.select([sock], [], [], 0.0)
            t = pc()
            _fixed_work()
            at[k] = pc() - t
    h, a = float(np.median(hot)) * 1e6, float(np.median(at)) * 1e6
    return {"hot_p50": h, "at_deadline_p50": a, "ratio": a / h}


def floor_ticks(profile, duration: float) -> dict:
    """The least tick (floor_tick_us in the module doc): deadline to one frame built beforehand sent, at
    each deadline of `duration` s waited for as the gateway waits. Its own socket on the bus, closed
    after (so that it is no receiver during the gateway's run); the frame is the listener's probe."""
    import can
    from dbc.codec import BusContract
    from exhil_lib.busio import Inbox, open_bus
    from exhil_lib.clock import RealTimeClock
    from exhil_lib.node_runtime import frozen_heap
    period = profile.timing.period
    n = int(duration / period)
    bus = open_bus(profile.bus)
    try:
        inbox = Inbox(bus, BusContract.from_profile(profile), lambda frame, msg, now: None)
        frame = can.Message(arbitration_id=PROBE_ID, data=bytes(8), is_extended_id=False)
        clock = RealTimeClock(period, capacity=n + 2, phase=0.0 if profile.timing.plant_lead > 0 else None)
        wall, now, poll = clock.wall, clock.now, profile.timing.wake_early
        idle = lambda deadline: inbox.read_until(deadline, wall, now, poll)  # noqa: E731
        ticks = np.empty(n)
        pc, send = time.perf_counter, bus.send
        failed = 0
        with frozen_heap():
            clock.start()
            for k in range(n):
                clock.wait(idle)
                deadline = clock.deadline_perf()
                try:
                    send(frame, 0.001)
                except can.CanOperationError:     # a send that timed out (a full socket): counted, as the gateway does
                    failed += 1
                ticks[k] = pc() - deadline
        return {**percentiles_us(ticks[100:]), "overruns": clock.overruns, "send_failures": failed}
    finally:
        bus.shutdown()


def bench_controller(cfg, profile, errors: np.ndarray) -> dict:
    from exhil.running.run import resolve_gains
    from gateway.controllers.base import make_controller
    ctrl = make_controller(cfg.controller, resolve_gains(cfg, profile), profile.timing.period)
    ctrl.reset(errors[0])
    times = np.empty(errors.shape[0])
    clock = time.perf_counter
    for i in range(errors.shape[0]):
        e = errors[i]
        t0 = clock()
        ctrl.update(e)
        times[i] = clock() - t0
    return percentiles_us(times)


# ---------------------------------------------------------------------------- the second listener
def _listen(bus: str, out: str, ready: str) -> int:
    """The listener process: the bus's own latency first (probes between two of its sockets), then the
    arrival time of every position and valve command frame until SIGTERM; written to `out` (.npz)."""
    from dbc.codec import BusContract
    from exhil_lib.busio import grow_receive_buffer, open_bus
    from exhil_lib.profile import BusSpec, load_profile
    import can
    spec = BusSpec.parse(bus)
    contract = BusContract.from_profile(load_profile("bench").with_bus(spec))
    rx, tx = open_bus(spec), open_bus(spec)
    grow_receive_buffer(rx, 16 << 20)
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *a: stop.__setitem__(0, True))
    # the bus itself: send a probe from one socket, time its arrival at the other (the same clock)
    probe = []
    for k in range(PROBES):
        t_send = time.time()
        tx.send(can.Message(arbitration_id=PROBE_ID, data=k.to_bytes(4, "little"), is_extended_id=False))
        end = time.monotonic() + 0.05
        while time.monotonic() < end:
            m = rx.recv(0.05)
            if m is not None and m.arbitration_id == PROBE_ID and int.from_bytes(m.data[:4], "little") == k:
                probe.append(m.timestamp - t_send)      # the kernel's receive stamp (SO_TIMESTAMPNS)
                break
        time.sleep(0.0005)
    pos_ids = {contract.frame_id(r): n for n, r in enumerate(roles.POSITION)}
    valve_ids = {contract.frame_id(r) for r in roles.VALVE_COMMAND}
    Path(ready).write_text("ready\n")
    times, kinds = [], []                                  # kind: 0..2 a position of that joint, 3 valves
    # it reads in batches, asleep in between: the kernel stamps each frame as it arrives, and a listener
    # blocked on its socket would make every sender pay for waking it (the latency measured would grow)
    while not stop[0]:
        m = rx.recv(0)
        if m is None:
            time.sleep(0.005)
            continue
        if m.arbitration_id in pos_ids:
            times.append(m.timestamp)
            kinds.append(pos_ids[m.arbitration_id])
        elif m.arbitration_id in valve_ids:
            times.append(m.timestamp)
            kinds.append(3)
    np.savez(out, times=np.array(times), kinds=np.array(kinds, dtype=np.int8), probe=np.array(probe))
    rx.shutdown()
    tx.shutdown()
    return 0


def sensor_to_valve(times: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """For each valve command frame after a complete set of positions: the time since the last position
    frame before it (s)."""
    out = []
    last_pos = None
    seen = set()
    for t, k in zip(times.tolist(), kinds.tolist()):
        if k == 3:
            if last_pos is not None and len(seen) == 3:
                out.append(t - last_pos)
        else:
            last_pos = t
            seen.add(k)
    return np.array(out)


class Listener:
    def __init__(self, bus: str, work: Path):
        self.out = work / "listener.npz"
        ready = work / "listener.ready"
        from exhil.running.launch import python
        self.proc = python("-m", "exhil.benchmarks.loop", "--listen", bus, str(self.out), str(ready), name="listener",
                           session=False)
        end = time.monotonic() + 60
        while not ready.exists():
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError("the bench's listener did not start")
            time.sleep(0.02)

    def result(self) -> dict:
        """Its figures; a listener that died (or wrote nothing) gives none, and says why."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        try:
            d = np.load(self.out)
        except (OSError, ValueError) as exc:
            return {"latency_us": None, "bus_latency_us": None, "latency_samples": 0,
                    "latency_why": f"the listener process ended with code {self.proc.returncode} and left no "
                                   f"figures ({type(exc).__name__})"}
        lat = sensor_to_valve(d["times"], d["kinds"])
        return {"latency_us": percentiles_us(lat), "bus_latency_us": percentiles_us(d["probe"]),
                "latency_samples": int(lat.size)}


# ---------------------------------------------------------------------------- one repetition
def realtime_repetition(rt_cfg, rt_profile, duration: float, work: Path) -> dict:
    """One repetition's figures. One that cannot finish (a peer process that died, a fault the gateway
    latched) says so (`completed` False, `why`) with whatever it measured; it never raises."""
    import can
    from exhil.running.run import PeerFailed, run_multiprocess
    from exhil.running.run_result import validity
    period = rt_profile.timing.period
    half = max(duration / 2.0, 1.0)
    floors: list[np.ndarray] = []
    floor_overruns = [0]
    listener: list[Listener] = []
    floor_tick: list[dict] = []

    def before():
        listener.append(Listener(str(rt_profile.bus), work))
        periods, overruns = floor_periods(period, half)
        floors.append(periods)
        floor_overruns[0] += overruns
        floor_tick.append(floor_ticks(rt_profile, FLOOR_TICK_S))

    def after():
        periods, overruns = floor_periods(period, half)
        floors.append(periods)
        floor_overruns[0] += overruns

    try:
        gateway, clock, wall, info = run_multiprocess(rt_cfg, rt_profile, before_gateway=before,
                                                      after_gateway=after, until_cycle_done=True)
    except (PeerFailed, RuntimeError, OSError, can.CanError) as exc:
        for lst in listener:
            lst.result()
        return {"completed": False, "why": f"did not finish: {' '.join(str(exc).split())}", "valid": False}
    loop = gateway.loop_summary(clock)
    rep = {"jitter_us": loop.get("jitter_us"), "overruns": loop["overruns"],
           "skipped_deadlines": loop["skipped_deadlines"], "gateway_tick_us": loop["tick_us"],
           "gateway_compute_us": loop["compute_us"],
           "floor_jitter_us": jitter_stats_us(np.concatenate(floors), period) if floors else None,
           "floor_overruns": floor_overruns[0], "floor_tick_us": floor_tick[0] if floor_tick else None,
           "realtime_faults": loop.get("faults", {}).get("counts", {})}
    rep.update(listener[0].result() if listener else {"latency_us": None, "bus_latency_us": None,
                                                      "latency_samples": 0, "latency_why": "no listener"})
    why = gateway.why_no_result()
    rep["completed"] = why is None
    if why is None:
        metrics = gateway.metrics()
        rep["realtime_tracking"] = metrics["average"]
        rep["realtime_tracking_joints"] = metrics["joints"]
    else:
        rep["why"] = f"did not finish: {why}"
        rep["realtime_tracking"] = f"no result: {why}"
    fj, gj = rep["floor_jitter_us"], rep["jitter_us"]
    rep["jitter_p99_ratio"] = gj["p99"] / fj["p99"] if fj and gj and gj.get("p99") is not None and fj.get("p99") else None
    ok, invalid = validity({"mode": "realtime", "loop": loop,
                            "speed_x_realtime": loop["ticks"] * period / wall if wall > 0 else None}, period)
    rep["valid"] = ok and rep["completed"]
    if invalid:
        rep["invalid_because"] = invalid
    return rep


def plant_step_costs(profile, steps: int = 3000) -> dict:
    """One period of the plant model on the same valve commands (exhil/fmu/cost.py): the built-in model
    of the profile's machine, and, for a profile whose [plant] is an FMU, the FMU's step, its own
    DoStep (fmi2DoStep or fmi3DoStep) and what the adapter adds."""
    import dataclasses
    from exhil.fmu.cost import replay_commands, step_costs
    from exhil.running.run import build_cycle
    from exhil_lib.machine import load_machine
    from exhil_lib.scenario import load_scenario
    from plant_server.plant_factory import make_plant_model
    machine = load_machine(profile.machine)
    start = build_cycle(load_scenario("s1"), machine).cylinder_reference(0.0).position
    cmd, loads = replay_commands(steps)
    builtin = dataclasses.replace(profile, plant=None)
    out = {"builtin": step_costs(lambda: make_plant_model(builtin, machine), cmd, loads, profile.timing.period, start)}
    if profile.plant is not None:
        out["fmu"] = step_costs(lambda: make_plant_model(profile, machine), cmd, loads, profile.timing.period, start)
    return out


def main(args) -> int:
    from exhil_lib.rt import minimal_timer_slack
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    minimal_timer_slack()     # for this thread: the floor and the gateway's loop both run in it
    out: dict = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                             "cpus": os.cpu_count()}}
    scenario = getattr(args, "scenario", None) or "s1"
    cfg = RunConfig(scenario=scenario, controller="fo-astsmc", profile=args.profile)
    profile = resolve_profile(cfg)
    if args.bus:                      # a bus that cannot open is said now, not after the lockstep part
        from exhil.running.run import check_config
        check_config(RunConfig(profile=args.profile, bus=args.bus))
    repeat = args.repeat

    # 1. lockstep speed, embedded bus (also gives a real error sequence for the compute benchmark)
    print(f"lockstep: {Path(scenario).stem.upper() if scenario.endswith('.toml') else scenario.upper()} on the "
          f"embedded bus, {repeat} times ...", flush=True)
    speeds = []
    for _ in range(repeat):
        gateway, clock, wall, _ = run_embedded_lockstep(cfg, profile)
        sim_time = gateway.stats.ticks * profile.timing.period
        speeds.append(sim_time / wall)
        print(f"  {sim_time:.1f} s simulated in {wall:.1f} s: {sim_time / wall:.1f}x real time", flush=True)
    out["lockstep_speed_x"] = float(np.median(speeds))
    out["lockstep"] = {"simulated_s": sim_time, "speeds_x": speeds, "average": gateway.metrics()["average"]}

    # 2. controller compute time
    rec = gateway.recording()
    errors = np.ascontiguousarray(rec["reference"] - rec["position"])
    out["compute_us"] = bench_controller(cfg, profile, errors)
    print(f"controller update (3 joints): p50 {out['compute_us']['p50']:.1f} us, "
          f"p99 {out['compute_us']['p99']:.1f} us", flush=True)

    # 3. the plant model's step: an FMU profile's against the built-in model of its machine
    out["plant_step_us"] = plant_step_costs(profile)
    for name, c in out["plant_step_us"].items():
        if name == "fmu":
            calls = c["calls"]
            print(f"plant step, FMU {profile.plant.name}: p50 {c['step_us']['p50']:.1f} us, p99 {c['step_us']['p99']:.1f} "
                  f"us; its {calls['dostep']} alone p50 {c['dostep_us']['p50']:.1f} us: the adapter adds "
                  f"{c['overhead_us']:.1f} us ({c['set_get_us']['p50']:.1f} of them the FMU's {calls['set']} and "
                  f"{calls['get']}, {c['adapter_python_us']:.1f} its own Python)", flush=True)
        else:
            print(f"plant step, built-in model of {profile.machine}: p50 {c['step_us']['p50']:.1f} us, "
                  f"p99 {c['step_us']['p99']:.1f} us", flush=True)

    # on a CANopen profile: its gateway tick against the bench profile's (the budget: +10 %)
    if "canopen" in profile.extra:
        from exhil.benchmarks.canopen import gateway_alone_against_bench, measure, whole_tick_against_bench
        print(f"the gateway's tick, {profile.name} against bench (S1, lockstep, alternating) ...", flush=True)
        co = whole_tick_against_bench(args.profile, repeat)
        frame_path = measure(300, ("bench", args.profile))
        co["frame_path_us"] = frame_path["frame_path_us"]
        co["frame_path_ratio"] = frame_path["ratio"][args.profile]
        print(f"  median whole tick: bench {co['median_us']['bench']:.1f} us, {profile.name} "
              f"{co['median_us'][args.profile]:.1f} us: x{co['ratio']:.3f} with the emulated devices in the "
              f"same process; the frame path alone (read + device supervision + set points and SYNC): "
              f"x{co['frame_path_ratio']:.2f}", flush=True)
        print(f"the gateway's tick alone, {profile.name} against bench (S1 logged, replayed in pairs) ...", flush=True)
        alone = gateway_alone_against_bench(args.profile, 3 * repeat)
        co["gateway_alone"] = alone
        out["canopen_tick"] = co
        print(f"  the gateway alone: x{alone['ratio']:.3f} (budget x1.10; median of {alone['pairs']} pairs; "
              f"medians {alone['median_us']['bench']:.1f} / {alone['median_us'][args.profile]:.1f} us, minima "
              f"{alone['min_us']['bench']:.1f} / {alone['min_us'][args.profile]:.1f} us)", flush=True)
        # real time needs the devices' RPDO deadline (3 ms) to hold through this machine's stalls: not yet
        print("real time: not measured on a CANopen profile (the valves' 3 ms RPDO deadline trips on this "
              "machine's stalls; docs/hardware.md section 1b)", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
            print(f"wrote {args.json}")
        return 0

    # 3. real time, repeated; first what this machine does to code that runs right after a wait
    cad = out["machine"]["code_at_deadline_us"] = code_at_deadline()
    print(f"this machine: a fixed piece of Python takes {cad['hot_p50']:.1f} us in a hot loop, "
          f"{cad['at_deadline_p50']:.1f} us right after waiting for a 1 ms deadline (x{cad['ratio']:.2f})",
          flush=True)
    if args.bus:
        bus = args.bus
    elif socketcan_available("vcan0"):
        bus = "socketcan:vcan0"
    else:
        bus = "udp_multicast:239.74.163.2"
    rt_cfg = RunConfig(scenario=scenario, controller="fo-astsmc", mode="realtime", profile=args.profile, bus=bus,
                       processes="multi",
                       # this shared VM stalls for several ms: do not let a stall end the measurement
                       timing_overrides={"sensor_timeout": 0.5, "valve_timeout": 0.5, "heartbeat_timeout": 1.0,
                                         "max_counter_delta": 15, "overrun_streak": 1_000_000})
    rt_profile = resolve_profile(rt_cfg)
    out["bus"] = {"interface": rt_profile.bus.interface, "channel": rt_profile.bus.channel}
    reps = []
    with tempfile.TemporaryDirectory(prefix="exhil-bench-") as tmp:
        for n in range(repeat):
            print(f"real time over {bus}, repetition {n + 1}/{repeat}: floor {args.duration / 2:.0f} s, the gateway "
                  f"for one cycle, floor {args.duration / 2:.0f} s ...", flush=True)
            work = Path(tmp) / f"rep{n}"
            work.mkdir()
            rep = realtime_repetition(rt_cfg, rt_profile, args.duration, work)
            reps.append(rep)
            _print_repetition(rep, n + 1, repeat)
    out["repetitions"] = reps
    measured = [r for r in reps if r.get("jitter_p99_ratio") is not None]
    unfinished = [k + 1 for k, r in enumerate(reps) if not r["completed"]]
    out["unfinished_repetitions"] = unfinished
    if not measured:
        print(f"no repetition gave real-time figures ({len(unfinished)} of {repeat} did not finish): see above",
              flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
            print(f"wrote {args.json}")
        return 1
    ratios = [r["jitter_p99_ratio"] for r in measured]
    median_rep = measured[int(np.argsort(ratios)[len(ratios) // 2])]
    for key in ("jitter_us", "floor_jitter_us", "overruns", "floor_overruns", "skipped_deadlines", "gateway_tick_us",
                "floor_tick_us",
                "gateway_compute_us", "latency_us", "bus_latency_us", "realtime_tracking", "realtime_faults",
                "jitter_p99_ratio", "valid"):
        out[key] = median_rep.get(key)
    out["jitter_p99_ratio_median"] = float(np.median(ratios))
    print(f"median repetition: gateway p99 / floor p99 = {out['jitter_p99_ratio']:.2f}; every repetition with "
          f"figures: " + ", ".join(f"{r:.2f}" for r in ratios)
          + (f"; repetition {', '.join(map(str, unfinished))} did not finish" if unfinished else ""), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _print_repetition(rep: dict, n: int = 1, of: int = 1) -> None:
    def us(d, key):
        return f"{d[key]:.0f}" if d and d.get(key) is not None else "-"
    if not rep["completed"]:
        print(f"  repetition {n}/{of} {rep['why']}", flush=True)
    if "jitter_us" not in rep:                  # nothing measured at all (a peer that died at the start)
        return
    gj, fj, tick, lat = rep["jitter_us"], rep["floor_jitter_us"], rep["gateway_tick_us"], rep["latency_us"]
    ft = rep["floor_tick_us"]
    print(f"  gateway: tick (deadline to valve frame) p50 {us(tick, 'p50')} us, p99 {us(tick, 'p99')} us; jitter "
          f"p50 {us(gj, 'p50')} us, p99 {us(gj, 'p99')} us, p99.9 {us(gj, 'p999')} us; overruns {rep['overruns']}",
          flush=True)
    print(f"  least tick (a frame built beforehand, sent at the deadline): p50 {us(ft, 'p50')} us, p99 "
          f"{us(ft, 'p99')} us" + (f", {ft['send_failures']} sends timed out" if ft and ft.get("send_failures") else ""),
          flush=True)
    print(f"  floor:   jitter p50 {us(fj, 'p50')} us, p99 {us(fj, 'p99')} us, p99.9 {us(fj, 'p999')} us; "
          f"overruns {rep['floor_overruns']}", flush=True)
    if lat:
        print(f"  sensor to valve on the bus: p50 {us(lat, 'p50')} us, p99 {us(lat, 'p99')} us (the bus itself: "
              f"p50 {us(rep['bus_latency_us'], 'p50')} us)", flush=True)
    else:
        print(f"  sensor to valve on the bus: not measured: {rep.get('latency_why', '?')}", flush=True)
    if rep["completed"]:
        from exhil_lib.metrics import format_table
        table = format_table({"joints": rep["realtime_tracking_joints"], "average": rep["realtime_tracking"]},
                             "  tracking in real time:")
        print("\n".join("  " + line if k else line for k, line in enumerate(table.splitlines())), flush=True)
    if not rep.get("valid", True) and rep.get("invalid_because"):
        print("  NOT VALID: " + "; ".join(rep["invalid_because"]), flush=True)
    if rep.get("jitter_p99_ratio") is not None:
        print(f"  gateway p99 / floor p99 = {rep['jitter_p99_ratio']:.2f}", flush=True)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--listen":
        sys.exit(_listen(sys.argv[2], sys.argv[3], sys.argv[4]))
    sys.exit("python -m exhil.benchmarks.loop --listen BUS OUT READY (internal: the bench's second listener)")
