"""`exhil faults`: the fault matrix. Every fault a bus, a sensor, a node or an operator can produce,
injected into a running closed loop with the nodes in separate processes, and judged from the frames
on the bus as a second listener records them.

For each fault: the code the gateway reports for it (GATEWAY_STATUS fault field, or the valve's state
for faults the valves handle themselves), the time from the moment the fault becomes detectable to
the first neutral valve command on the bus, and whether the loop recovers after an ECU reset.

Lockstep cases measure time in plant ticks (the sensor frames of a joint the fault leaves alone are
the clock): deterministic on any machine. The gateway-killed case runs in real time (in lockstep the
plant would wait for the dead gateway forever) and takes its times from the valves themselves.

The recording is the measurement, and it must be complete: the listener has a large socket buffer
(it is no part of the lockstep, so a stall of the machine leaves it behind), the plant's sim.tick
numbers reveal any frames it lost anyway, and a case whose recording lost frames runs again
(RECORDER_RETRIES) instead of being judged on a partial record.

The recording is judged by exhil/judging/judge.py: "becomes detectable" is the tick at which the gateway's own
supervisor, built from the profile as the gateway builds it, sees the fault in the recorded frames.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbc.codec import BusContract, choice_table
from exhil.running import launch
from exhil.judging.bus_recorder import Recorder
from exhil.judging.judge import CaseResult, Timeline, build_timeline, judge_case
from exhil_lib.busio import open_bus
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import MACHINE_TIMING, BusSpec, Profile, load_profile

INJECT_AT = 1.0       # s of plant time: the cycle (from 0.1 s) is in its first phase, every cylinder moving
RECOVER_AFTER = 0.6   # s after the injection: RESET, then AUTO
RUN_AFTER = 0.6       # s after the recovery request: the gateway stops
RECORDER_RETRIES = 2  # a case whose recording lost frames (the measurement, not the loop) runs again


@dataclass
class Case:
    name: str
    expect: str                       # a gateway Fault name, or "valve:NEUTRAL_E2E" / "valve:NEUTRAL_TIMEOUT"
    plant_faults: list[str] = field(default_factory=list)
    action: str | None = None         # estop | mute-ecu | kill-gateway | flood
    joint: str | None = None          # the joint the fault is on
    mode: str = "lockstep"

    @property
    def inject_at(self) -> float:
        from plant_server.faults import FaultSpec
        starts = [FaultSpec.parse(f).start for f in self.plant_faults]
        return min(starts) if starts else INJECT_AT


def default_cases(profile: Profile) -> list[Case]:
    t = INJECT_AT
    frozen_joint, frozen_at = _driven_window(profile)
    return [
        Case("frame loss, random (30 %)", "E2E_SEQUENCE", [f"loss:arm@{t}+0.3,p=0.3"], joint="arm"),
        Case("frame loss, burst of 20", "SENSOR_TIMEOUT", [f"burst:arm@{t},n=20"], joint="arm"),
        Case("frames delayed 10 ms", "SENSOR_TIMEOUT", [f"delay:bucket@{t}+0.2,ms=10"], joint="bucket"),
        Case("frozen sensor", "FROZEN_SENSOR", [f"frozen:{frozen_joint}@{frozen_at}+0.4"], joint=frozen_joint),
        Case("sensor noise (0.3 mm)", "SENSOR_NOISE", [f"noise:boom@{t}+0.3,sigma=3e-4"], joint="boom"),
        Case("sensor spike (10 mm)", "IMPLAUSIBLE_RATE", [f"spike:arm@{t},amp=0.01"], joint="arm"),
        Case("position out of range", "OUT_OF_RANGE", [f"range:bucket@{t}+0.1"], joint="bucket"),
        Case("sensor reports a fault", "SENSOR_STATUS", [f"status:boom@{t}+0.1"], joint="boom"),
        Case("bad CRC", "E2E_CRC", [f"crc:boom@{t}"], joint="boom"),
        Case("counter jump", "E2E_SEQUENCE", [f"counter-jump:arm@{t}"], joint="arm"),
        Case("counter repeated", "E2E_REPEATED", [f"counter-repeat:arm@{t}"], joint="arm"),
        Case("wrong DLC", "BAD_DLC", [f"dlc:bucket@{t}"], joint="bucket"),
        Case("unknown IDs flooding the bus", "BUS_FLOOD", action="flood"),
        Case("ECU heartbeat lost", "ECU_HEARTBEAT_LOST", action="mute-ecu"),
        Case("E-stop in mid-motion", "ESTOP", action="estop"),
        Case("valve commands fail E2E at the valves", "valve:NEUTRAL_E2E", [f"valve-crc@{t}+0.05"]),
        Case("gateway killed in mid-motion", "valve:NEUTRAL_TIMEOUT", action="kill-gateway"),
    ]


def _driven_window(profile: Profile) -> tuple[str, float]:
    """A joint and a time at which its valve is driven hard for a while (for the frozen-sensor case)."""
    from exhil.running.run import RunConfig, build_control
    machine, _, _, table, ff = build_control(profile, RunConfig())
    cmd = np.array([ff.command(v) for v in table.velocity.tolist()])
    need = int(0.6 / table.period)
    for start_idx in range(int(0.5 / table.period), table.n - need):
        for j in range(3):
            if np.all(np.abs(cmd[start_idx:start_idx + need, j]) > 0.25):
                return JOINTS[j], round(0.1 + start_idx * table.period + 0.05, 3)
    return "arm", INJECT_AT


# ---------------------------------------------------------------------------- running a case
def _operator_requests(profile: Profile, bus, actions=("reset", "auto", "start"), wait: float = 30.0) -> str | None:
    """The operator's recovery, as `exhil ecu` makes it: each request from one client (its own number in the
    frames), spaced as the ECU asks and sent again if the ECU still found it too soon (the ECU counts on
    its own clock: in lockstep plant time, which runs at the host's pace), each waited for until the ECU
    answers it. None, or the first request the ECU refused or did not answer, in one line."""
    from ecu_sim.client import EcuClient
    operator = EcuClient(profile, bus=bus)
    for action in actions:
        r = operator.request(action, wait=wait)
        if not r.accepted:
            return r.message
    return None


def _wait_tick(rec: Recorder, contract: BusContract, clock_joint: str, tick: int, timeout: float) -> bool:
    """Wait until the recorder has seen the plant's tick number `tick` (its sim.tick frames). False once
    the plant's tick has not moved for `timeout` s (a stalled loop), however long a slow host takes to
    get there while it moves (a lockstep in user-mode Linux beside a loaded host runs at a few % of real
    time); at most ten times `timeout` in all."""
    sim_id = contract.frame_id("sim.tick")
    start = time.monotonic()
    moved, last = start, None
    while time.monotonic() - moved < timeout and time.monotonic() - start < 10 * timeout:
        for _, msg in reversed(rec.frames[-50:]):
            if msg.arbitration_id == sim_id:
                f = contract.decode(msg)
                if f is not None and f.valid:
                    now_tick = int(f.values["sim.tick"])
                    if now_tick >= tick:
                        return True
                    if now_tick != last:
                        moved, last = time.monotonic(), now_tick
                break
        time.sleep(0.001)
    return False


def run_case(case: Case, profile: Profile, spec: BusSpec, work: Path, launcher=None) -> CaseResult:
    contract = BusContract.from_profile(profile)
    period = profile.timing.period
    clock_joint = next(j for j in JOINTS if j != case.joint) if case.joint else "boom"
    work.mkdir(parents=True, exist_ok=True)
    procs = launch.Group(work, launcher)
    bus = str(spec)
    common = ["--bus", bus, "--profile", str(profile.source), "--mode", case.mode]
    common += [f"--timing={k}={v}" for k, v in profile.timing.overrides().items() if k != "period"]
    if case.mode == "realtime":
        # real time on a shared machine: stalls of a few ms must not trip the gateway's own checks
        # before the kill; the valves keep their 3 ms command timeout, which is what is measured
        for item in ("sensor_timeout=0.05", "heartbeat_timeout=0.2", "overrun_streak=100", "max_counter_delta=15"):
            common += ["--timing", item]
    inject_tick = int(round(case.inject_at / period))
    recover_tick = int(round((max(case.inject_at, INJECT_AT) + RECOVER_AFTER) / period))
    end_time = INJECT_AT + RECOVER_AFTER + RUN_AFTER
    rec = Recorder(spec)
    sender = open_bus(spec)
    try:
        plant_args = ["plant", *common, "--report", str(work / "plant.json")]
        if case.mode == "lockstep":
            plant_args.append("--await-start")              # the ECU starts the cycle (--autostart)
        for f in case.plant_faults:
            plant_args += ["--fault", f]
        procs.start("plant", plant_args)
        ecu_args = ["ecu", "run", "--autostart", *common]
        if case.action == "mute-ecu":
            ecu_args += ["--mute", f"{INJECT_AT}+0.2"]
        procs.start("ecu", ecu_args)
        gw_args = ["gateway", *common, "--report", str(work / "gateway.json")]
        if case.mode == "lockstep":
            # a bound only: the bench stops it (SIGTERM) once the recovery is on the bus, or RUN_AFTER s of
            # plant time after the requests went out, however late this process got to send them (the
            # lockstep runs at its own pace, not this process's)
            gw_args += ["--max-time", str(end_time + 30.0)]
        else:
            gw_args += ["--forever"]
        if case.action == "kill-gateway":
            gw_args = ["gateway", *common, "--forever"]
        procs.start("gateway", gw_args)
        if not _wait_tick(rec, contract, clock_joint, inject_tick, 120):
            return CaseResult(case.name, case.expect, False, "closed loop did not start", None, False,
                              procs.log("plant") + procs.log("gateway"))
        acted_at = time.time()
        refused = None
        _act(case, procs, sender, contract, common)
        if case.action == "kill-gateway":
            _recover_after_kill(procs, rec, sender, contract, common, acted_at, profile)
        else:
            _wait_tick(rec, contract, clock_joint, recover_tick, 60)
            refused = _operator_requests(profile, sender)     # RESET, AUTO, then a new START to move again
            sent_at = _last_tick(rec, contract)
            _wait_recovered(rec, contract, sent_at, int(round(RUN_AFTER / period)), procs.procs["gateway"], 120)
            procs.kill("gateway", signal.SIGTERM)         # a graceful stop: its report is written
    finally:
        time.sleep(0.3)
        procs.stop_all()
        rec.close()
        sender.shutdown()
    tl = build_timeline(rec.frames, contract, period, clock_joint)
    _keep_timeline(tl, work / "timeline.json")
    r = judge_case(case, tl, profile, inject_tick, work)
    if tl.lost_ticks:
        r.measures = {**r.measures, "recorder_lost_ticks": tl.lost_ticks}
        r.detail = (r.detail + "; " if r.detail else "") + f"the recording lost the frames of {tl.lost_ticks} ticks"
    if refused is not None and not r.recovered:
        r.detail = (r.detail + "; " if r.detail else "") + f"the operator's recovery: {refused}"
    return r


def _keep_timeline(tl: Timeline, path: Path) -> None:
    """What the judge read, for a post-mortem: the ECU's and the gateway's frames and each change of the
    valves' enable (not every valve frame)."""
    changes, last = [], None
    for k, en, _ in tl.valve:
        if en != last:
            changes.append((k, en))
            last = en
    path.write_text(json.dumps({"ecu": tl.ecu, "ecu_cycle": tl.ecu_cycle, "status": tl.status,
                                "valve_enable_changes": changes, "ticks": tl.ticks, "lost_ticks": tl.lost_ticks}))


def _last_tick(rec: Recorder, contract: BusContract) -> int:
    """The plant's newest tick in the recording so far (-1: none)."""
    sim_id = contract.frame_id("sim.tick")
    for _, msg in reversed(rec.frames[-200:]):
        if msg.arbitration_id == sim_id:
            f = contract.decode(msg)
            if f is not None and f.valid:
                return int(f.values["sim.tick"])
    return -1


def _wait_recovered(rec: Recorder, contract: BusContract, from_tick: int, ticks: int, gateway, timeout: float) -> bool:
    """Wait until an enabled valve frame is on the bus after the requests (the recovery), or the plant has
    run `ticks` past `from_tick` (its tick when they went out), or the gateway has ended, or `timeout` s
    of wall time."""
    valve_id = contract.frame_id("boom.valve_command")
    enable = "boom.valve_enable"
    # what the requests can have caused: frames that arrived after now (by the kernel's receive time; a
    # listener behind on a loaded host still appends frames from before, the drive before the fault too)
    since = time.time()
    start, end = 0, time.monotonic() + timeout
    while time.monotonic() < end and gateway.poll() is None:
        frames = rec.frames
        n = len(frames)
        for _, msg in frames[start:n]:
            if msg.arbitration_id == valve_id and msg.timestamp >= since:
                f = contract.decode(msg)
                if f is not None and f.valid and f.values.get(enable, 1):
                    # a little more of it on the record (50 plant ticks), then the bench may stop it
                    _wait_tick(rec, contract, "", _last_tick(rec, contract) + 50, 30)
                    return True
        start = n
        if _last_tick(rec, contract) > from_tick + ticks:
            return False
        time.sleep(0.005)
    return False


def _act(case: Case, procs: launch.Group, sender, contract: BusContract, common) -> None:
    if case.action == "estop":
        _request(sender, contract, "ESTOP")
    elif case.action == "kill-gateway":
        procs.kill("gateway")                       # SIGKILL: no goodbye frame
    elif case.action == "flood":
        import can
        for k in range(400):
            sender.send(can.Message(arbitration_id=0x7A0 + (k % 16), data=bytes(8), is_extended_id=False))
            if k % 20 == 19:
                time.sleep(0.001)


def _request(bus, contract: BusContract, name: str) -> None:
    value = choice_table(contract, "bench.request")[name]
    for msg in contract.encode_roles({"bench.request": value, "bench.argument": 0}, CanFrame.build):
        try:
            bus.send(msg)
        except Exception:  # noqa: BLE001
            pass


def _tick_at(rec: Recorder, contract: BusContract, wall: float, timeout: float) -> int | None:
    """The plant's first tick received at or after wall time `wall` (the kernel's receive time)."""
    sim_id = contract.frame_id("sim.tick")
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for _, msg in rec.frames[-20000:]:
            if msg.arbitration_id == sim_id and msg.timestamp >= wall:
                f = contract.decode(msg)
                if f is not None and f.valid:
                    return int(f.values["sim.tick"])
        time.sleep(0.05)
    return None


def _recover_after_kill(procs: launch.Group, rec: Recorder, sender, contract: BusContract, common, killed_at: float,
                        profile: Profile) -> None:
    """After the gateway was killed: the plant runs on alone (its valves time out); a new gateway
    joins, the operator resets and asks for AUTO again (the ECU left AUTO when the heartbeat went)."""
    time.sleep(3.0)                                    # the plant notices, runs on alone for a while
    # ... long enough in plant time for the drift to be judged (0.2-1.2 s after the neutral), however slowly
    # it runs alone here (user-mode Linux: a tenth of real time)
    kill_tick = _tick_at(rec, contract, killed_at, 60)
    if kill_tick is not None:
        _wait_tick(rec, contract, "", kill_tick + 1300, 120)
    # the new gateway's frames and the recovery's are told by their receive times (the kernel's), not by
    # where they fall in the list: a listener behind on a loaded host appends the old gateway's frames late
    since = time.time()
    procs.start("gateway2", ["gateway", *common, "--forever"])
    status_id = contract.frame_id("gateway.state")
    valve_id = contract.frame_id("boom.valve_command")
    init = choice_table(contract, "gateway.state").get("INIT", 0)

    def running(m) -> bool:       # the new gateway's status, past INIT: it has heard the ECU, its loop runs
        if m.arbitration_id != status_id or m.timestamp < since:
            return False
        f = contract.decode(m)
        return f is not None and f.valid and int(f.values.get("gateway.state", init)) != init
    t1 = time.monotonic()
    while time.monotonic() - t1 < 120 and not any(running(m) for _, m in rec.frames[-2000:]):
        time.sleep(0.05)
    for _ in range(3):
        since = time.time()
        _operator_requests(profile, sender)
        end = time.monotonic() + 20.0
        while time.monotonic() < end:
            frames = [contract.decode(m) for _, m in rec.frames[-5000:] if m.arbitration_id == valve_id
                      and m.timestamp >= since]
            if any(f is not None and f.valid and f.values.get("boom.valve_enable", 1) for f in frames):
                return
            time.sleep(0.1)


# ---------------------------------------------------------------------------- the matrix
def run_matrix(profile: Profile | None = None, bus: str | None = None, cases: list[Case] | None = None,
               only: list[str] | None = None, progress=print, workdir: Path | None = None) -> list[CaseResult]:
    profile = profile or load_profile("bench")
    cases = cases if cases is not None else default_cases(profile)
    if only:
        chosen = [c for c in cases if any(o.lower() in c.name.lower() for o in only)]
        if not chosen:
            from exhil_lib.errors import BadValue
            raise BadValue(f"no fault case matches {', '.join(map(repr, only))}; the cases: "
                           + "; ".join(c.name for c in cases))
        cases = chosen
    work = Path(workdir or tempfile.mkdtemp(prefix="exhil-faults-"))
    # the supervisor is judged at a real machine's timeouts, whatever a bench profile relaxes
    profile = dataclasses.replace(profile, timing=dataclasses.replace(MACHINE_TIMING, period=profile.timing.period))
    results = []
    launcher = launch.WarmLauncher()
    try:
        for n, case in enumerate(cases):
            results.append(_run_one(n, case, cases, profile, bus, work, progress, launcher))
    finally:
        launcher.close()
    return results


def _run_one(n: int, case: Case, cases: list, profile: Profile, bus, work: Path, progress, launcher) -> CaseResult:
    spec = _bus_for(bus, n)
    t = time.monotonic()
    progress(f"[{n + 1}/{len(cases)}] {case.name} ({case.mode}) ...")
    for attempt in range(1 + RECORDER_RETRIES):
        case_dir = work / f"case{n:02d}" if attempt == 0 else work / f"case{n:02d}-{attempt}"
        r = run_case(case, profile, spec, case_dir, launcher)
        lost = r.measures.get("recorder_lost_ticks", 0)
        if not lost or attempt == RECORDER_RETRIES:
            break
        progress(f"    the recording lost the frames of {lost} ticks (the listener fell behind on this "
                 f"machine, not the loop): the case runs again")
    r.crashed = _crashed_nodes(case_dir)
    if attempt:
        r.measures = {**r.measures, "attempts": attempt + 1}
    ttn = f"{r.time_to_neutral_ms:.1f} ms" if r.time_to_neutral_ms is not None else "-"
    progress(f"    detected as {r.detected_as}, neutral after {ttn}, recovered {r.recovered} "
             f"({time.monotonic() - t:.0f} s){'; ' + r.detail if r.detail else ''}")
    return r


def _crashed_nodes(case_dir: Path) -> list[str]:
    """The nodes of a case (one log each) that an exception escaped: a traceback in the log."""
    return sorted(p.stem for p in case_dir.glob("*.log")
                  if "Traceback (most recent call last)" in p.read_text(errors="replace"))


def _bus_for(bus: str | None, n: int) -> BusSpec:
    if bus:
        return BusSpec.parse(bus)
    # each case on its own multicast group and port: no crosstalk between cases
    return BusSpec.parse(f"udp_multicast:239.74.165.{10 + n}:{43400 + n}")


def markdown(results: list[CaseResult]) -> str:
    lines = ["| fault | expected | detected as | time to neutral (ms) | recovered | exceptions |",
             "|---|---|---|---|---|---|"]
    for r in results:
        ttn = f"{r.time_to_neutral_ms:.1f}" if r.time_to_neutral_ms is not None else "-"
        lines.append(f"| {r.name} | {r.code} | {r.detected_as} | {ttn} | {'yes' if r.recovered else 'no'} | "
                     f"{', '.join(r.crashed) or 'none'} |")
    return "\n".join(lines)


def main(args) -> int:
    profile = load_profile(args.profile)
    if getattr(args, "lifecycle", False):
        return _main_lifecycle(args)
    if "canopen" in profile.extra:
        return _main_canopen(args, profile)
    results = run_matrix(profile, args.bus, only=args.only)
    table = markdown(results)
    print()
    print(table)
    out = {"bus": args.bus or "udp_multicast (one group per case)",
           "faults": [{"name": r.name, "code": r.code, "detected": r.detected, "detected_as": r.detected_as,
                       "time_to_neutral_ms": r.time_to_neutral_ms, "recovered": r.recovered, "detail": r.detail,
                       "crashed": r.crashed, "measures": r.measures}
                      for r in results]}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        Path(args.json).with_suffix(".md").write_text(table + "\n")
        print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    ok = all(r.detected and r.recovered and r.time_to_neutral_ms is not None and not r.crashed for r in results)
    return 0 if ok else 1


def _main_lifecycle(args) -> int:
    """`exhil faults --lifecycle`: the named operator and restart sequences of exhil/judging/lifecycle.py."""
    from exhil.judging.lifecycle import LIFECYCLE_CASES, run_cases
    if args.only and not any(any(o.lower() in c.name.lower() for o in args.only) for c in LIFECYCLE_CASES):
        from exhil_lib.errors import BadValue
        raise BadValue(f"no lifecycle sequence matches {', '.join(map(repr, args.only))}; the sequences: "
                       + "; ".join(c.name for c in LIFECYCLE_CASES))
    results = run_cases(only=args.only)
    lines = ["| sequence | steps | invariants | refused requests |", "|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['name']} | {len(r['steps'])} | {'hold' if not r['violations'] else '; '.join(r['violations'])} "
                     f"| {'; '.join(r['refused']) or 'none'} |")
    table = "\n".join(lines)
    print()
    print(table)
    if args.json:
        Path(args.json).write_text(json.dumps({"lifecycle": results}, indent=2) + "\n")
        Path(args.json).with_suffix(".md").write_text(table + "\n")
        print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    return 0 if all(r["ok"] for r in results) else 1


def _main_canopen(args, profile: Profile) -> int:
    """A CANopen profile: the device cases of exhil/judging/faults_canopen.py, in the embedded lockstep loop."""
    from exhil.judging import faults_canopen
    if args.bus:
        from exhil_lib.errors import BadValue
        raise BadValue("the CANopen fault cases run in the embedded lockstep loop: no --bus")
    cases = faults_canopen.canopen_cases()
    if args.only and not any(any(o.lower() in c.name.lower() for o in args.only) for c in cases):
        from exhil_lib.errors import BadValue
        raise BadValue(f"no CANopen fault case matches {', '.join(map(repr, args.only))}; the cases: "
                       + "; ".join(c.name for c in cases))
    results = faults_canopen.run_matrix(profile, only=args.only)
    table = faults_canopen.markdown(results)
    print()
    print(table)
    if args.json:
        out = {"profile": profile.name, "bus": "embedded (lockstep, one process)",
               "faults": [r.as_dict() for r in results]}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        Path(args.json).with_suffix(".md").write_text(table + "\n")
        print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    return 0 if all(r.ok for r in results) else 1
