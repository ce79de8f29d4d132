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

"Becomes detectable" follows the documented rules of gateway/supervisor.py, recomputed here from the
recorded frames: the tick of the faulty frame; for a timeout, the first tick at which the newest good
frame is older than the timeout; for a frozen sensor, the tick at which it has been constant for
`frozen_time` while its valve was driven; and so on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbc.codec import BusContract, choice_table
from dbc.e2e import SequenceChecker, SequenceStatus
from ecu_sim.node import REQUEST_MIN_SPACING
from exhil.bus_recorder import Recorder
from exhil_lib.busio import open_bus
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS, load_machine
from exhil_lib.profile import MACHINE_TIMING, BusSpec, Profile, load_profile
from gateway.supervisor import Fault, Limits
from exhil_lib import roles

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
    from exhil.run import RunConfig, build_control
    machine, _, _, table, ff = build_control(profile, RunConfig())
    cmd = np.array([ff.command(v) for v in table.velocity.tolist()])
    need = int(0.6 / table.period)
    for start_idx in range(int(0.5 / table.period), table.n - need):
        for j in range(3):
            if np.all(np.abs(cmd[start_idx:start_idx + need, j]) > 0.25):
                return JOINTS[j], round(0.1 + start_idx * table.period + 0.05, 3)
    return "arm", INJECT_AT


@dataclass
class Timeline:
    """The recorded frames, each placed on a plant tick (lockstep)."""

    period: float
    clock_joint: str
    valve: list[tuple[int, bool, list[float]]] = field(default_factory=list)        # tick, enabled, spools
    status: list[tuple[int, int, int]] = field(default_factory=list)               # tick, state, fault
    ecu: list[tuple[int, int, bool, int]] = field(default_factory=list)            # tick, mode, estop, reset_seq
    ecu_cycle: list[tuple[int, int, bool]] = field(default_factory=list)           # tick, cycle_seq, cycle_request
    positions: dict[str, list[tuple[int, object]]] = field(default_factory=dict)   # joint -> (tick, frame)
    valve_status: list[tuple[int, str, int]] = field(default_factory=list)        # tick, joint, state
    unknown: list[int] = field(default_factory=list)                               # ticks
    bad_valve_frames: list[int] = field(default_factory=list)
    ticks: int = 0
    auto_mode: int = 2            # the ecu.mode value of AUTO
    lost_ticks: int = 0           # plant ticks whose sim.tick frame the recording lacks (a lossy recording)


def build_timeline(frames, contract: BusContract, period: float, clock_joint: str) -> Timeline:
    """Place each frame on a plant tick. The plant's sim.tick frame closes its tick k: the positions
    before it belong to tick k; the gateway's and the ECU's frames after it answer tick k."""
    tl = Timeline(period, clock_joint, positions={j: [] for j in JOINTS})
    tl.auto_mode = choice_table(contract, "ecu.mode").get("AUTO", tl.auto_mode)
    sim_msg = contract.message_for_role("sim.tick")
    pos_msg = {contract.message_for_role(r): j for r, j in zip(roles.POSITION, JOINTS)}
    valve_msgs = {contract.message_for_role(r) for r in roles.VALVE_COMMAND}
    status_msg = contract.message_for_role("gateway.state")
    ecu_msg = contract.message_for_role("ecu.mode")
    vstate = {contract.message_for_role(r): j for r, j in zip(roles.VALVE_STATE, JOINTS)}
    vnames = {v: k for k, v in choice_table(contract, roles.VALVE_STATE[0]).items()}
    n_sim = 0                     # sim.tick frames seen so far
    for _, msg in frames:
        f = contract.decode(msg)
        if f is None:
            if not msg.is_error_frame:
                tl.unknown.append(n_sim)
            continue
        if f.message == sim_msg:
            tick = int(f.values["sim.tick"])
            if n_sim and tick > n_sim:
                tl.lost_ticks += tick - n_sim
            n_sim = tick + 1
            continue
        k = max(n_sim - 1, 0)         # an answer to the last closed tick
        if f.message in pos_msg:
            tl.positions[pos_msg[f.message]].append((n_sim, f))
        elif f.message in valve_msgs:
            if not f.valid:
                tl.bad_valve_frames.append(k)
                continue
            en = all(bool(f.values[r]) for r in roles.VALVE_ENABLE if r in f.values)
            tl.valve.append((k, en, [f.values.get(r, 0.0) for r in roles.VALVE_COMMAND]))
        elif f.message == status_msg and f.valid:
            tl.status.append((k, int(f.values.get("gateway.state", 0)), int(f.values.get("gateway.fault", 0))))
        elif f.message == ecu_msg and f.valid:
            # the gateway takes the ECU's frames into the tick it runs next
            tl.ecu.append((n_sim, int(f.values["ecu.mode"]), bool(f.values.get("ecu.estop", 0)),
                           int(f.values.get("ecu.reset_seq", 0))))
            tl.ecu_cycle.append((n_sim, int(f.values.get("ecu.cycle_seq", 0)), bool(f.values.get("ecu.cycle_request", 0))))
        elif f.message in vstate and f.valid:
            tl.valve_status.append((k, vstate[f.message], int(f.values.get(f"{vstate[f.message]}.valve_state", 0))))
            tl.valve_status[-1] = (k, vstate[f.message], vnames.get(tl.valve_status[-1][2], "?"))
    tl.ticks = n_sim
    return tl


# ---------------------------------------------------------------------------- detectability
def detectable_tick(case: Case, tl: Timeline, profile: Profile, inject_tick: int) -> int | None:
    """The first tick at which the supervisor's documented rules can see the fault."""
    lim = Limits.from_profile(profile)
    timing = profile.timing
    T = tl.period
    if case.expect == "ESTOP":
        return next((k for k, _, estop, _ in tl.ecu if estop), None)
    if case.expect == "ECU_HEARTBEAT_LOST":
        before = [k for k, *_ in tl.ecu if k <= inject_tick + 5]
        if not before:
            return None
        last = max(before)
        later = [k for k, *_ in tl.ecu if k > last]
        if later and later[0] - last <= timing.heartbeat_timeout / T:
            return None                                  # the ECU was not silent long enough
        return last + int(math.floor(timing.heartbeat_timeout / T + 1e-9)) + 1
    if case.expect == "BUS_FLOOD":
        window = max(1, int(round(lim.flood_window / T)))
        ticks = [k for k in tl.unknown if k >= inject_tick - 5]
        for n in range(lim.flood_frames, len(ticks)):
            if ticks[n] - ticks[n - lim.flood_frames] <= window:
                return ticks[n]
        return None
    if case.expect.startswith("valve:"):
        return tl.bad_valve_frames[0] if tl.bad_valve_frames else None
    frames = tl.positions[case.joint]
    # the gateway's own rule: a sensor silent for longer than its timeout starts a new sequence
    seq = SequenceChecker(max_delta=timing.max_counter_delta, resync_after=timing.sensor_timeout)
    stroke = load_machine(profile.machine).cylinders[case.joint].stroke
    last_good_tick, last_value, prev_step = None, None, None
    unchanged_since, d2 = None, []
    for k, f in frames:
        if k < inject_tick - 1:
            if f.valid:
                seq.check(f.counter, k * T)
                v = f.values[f"{case.joint}.position"]
                if last_value is not None:
                    prev_step = v - last_value
                if last_value is None or v != last_value:
                    unchanged_since = k
                last_value, last_good_tick = v, k
            continue
        if case.expect == "SENSOR_TIMEOUT" and last_good_tick is not None:
            limit_ticks = int(math.floor(timing.sensor_timeout / T + 1e-9))
            if k - last_good_tick > limit_ticks:
                return last_good_tick + limit_ticks + 1
        if not f.length_ok:
            if case.expect == "BAD_DLC":
                return k
            continue
        if not f.crc_ok:
            if case.expect == "E2E_CRC":
                return k
            continue
        status = seq.check(f.counter, k * T)
        if status is SequenceStatus.WRONG_SEQUENCE and case.expect == "E2E_SEQUENCE":
            return k
        if status is SequenceStatus.REPEATED and case.expect == "E2E_REPEATED":
            return k
        if status in (SequenceStatus.WRONG_SEQUENCE, SequenceStatus.REPEATED):
            continue
        v = f.values[f"{case.joint}.position"]
        if case.expect == "SENSOR_STATUS" and int(f.values.get(f"{case.joint}.sensor_status", 0)) >= 2:
            return k
        if case.expect == "OUT_OF_RANGE" and (v < -lim.range_margin or v > stroke + lim.range_margin):
            return k
        if case.expect == "IMPLAUSIBLE_RATE" and last_value is not None and \
                abs(v - last_value) > lim.max_speed * T * max(1, k - last_good_tick) + lim.rate_allowance:
            return k
        if case.expect == "SENSOR_NOISE" and last_value is not None:
            step = v - last_value
            if prev_step is not None:
                d2 = (d2 + [(step - prev_step) ** 2])[-lim.noise_window:]
                if len(d2) == lim.noise_window and math.sqrt(sum(d2) / len(d2)) > lim.noise_rms:
                    return k
            prev_step = step
        if case.expect == "FROZEN_SENSOR":
            if v != last_value:
                unchanged_since = k
            driven = _driven_since(tl, JOINTS.index(case.joint), k, lim.frozen_command)
            if driven is not None and unchanged_since is not None:
                need = int(round(lim.frozen_time / T))
                if k - driven >= need and k - unchanged_since >= need:
                    return k
        last_value, last_good_tick = v, k
    return None


def _driven_since(tl: Timeline, j: int, k: int, threshold: float) -> int | None:
    """Since which tick the valve of joint j has been commanded at or above the threshold (commands up to k-1)."""
    since = None
    for tick, enabled, spools in tl.valve:
        if tick >= k:
            break
        if enabled and abs(spools[j]) >= threshold:
            since = tick if since is None else since
        else:
            since = None
    return since


# ---------------------------------------------------------------------------- running a case
@dataclass
class CaseResult:
    name: str
    code: str
    detected: bool
    detected_as: str
    time_to_neutral_ms: float | None
    recovered: bool
    detail: str = ""
    measures: dict = field(default_factory=dict)   # figures behind the verdict, by name (SI or named unit)
    crashed: list = field(default_factory=list)     # nodes whose log shows an exception that escaped

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class _Procs:
    """A case's node processes: `exhil plant|ecu|gateway`, each a process of its own, forked from a warm
    launcher where one is given (exhil/lifecycle.py: 0.1 s a start instead of 2), else started afresh."""

    def __init__(self, log_dir: Path, launcher=None):
        self.log_dir = log_dir
        self.launcher = launcher
        self.procs: dict = {}

    def start(self, name: str, args: list[str]):
        log = self.log_dir / f"{name}.log"
        if self.launcher is not None:
            p = self.launcher.popen(args, log)
        else:
            from exhil.run import _die_with_parent
            p = subprocess.Popen([sys.executable, "-m", "exhil.cli", *args], stdout=open(log, "w"),
                                 stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
        self.procs[name] = p
        return p

    def kill(self, name: str, sig=signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            os.killpg(p.pid, sig)
            p.wait(timeout=10)

    def stop_all(self) -> None:
        for name in list(self.procs):
            p = self.procs[name]
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text()[-2000:] if path.exists() else ""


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
    procs = _Procs(work, launcher)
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
    r = judge(case, tl, profile, inject_tick, work)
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


def _act(case: Case, procs: _Procs, sender, contract: BusContract, common) -> None:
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


def judge(case: Case, tl: Timeline, profile: Profile, inject_tick: int, work: Path) -> CaseResult:
    fault_names = {int(f): f.name for f in Fault}
    T = tl.period
    detail = ""
    if case.expect.startswith("valve:"):
        return judge_valve(case, work, profile)
    code = int(Fault[case.expect])
    faults_after = [(k, f) for k, _, f in tl.status if k >= inject_tick - 2 and f != 0]
    first = faults_after[0] if faults_after else None
    detected_as = fault_names.get(first[1], str(first[1])) if first else "none"
    detected = first is not None and first[1] == code
    det = detectable_tick(case, tl, profile, inject_tick)
    ttn = None
    if det is not None:
        neutral = next((k for k, en, _ in tl.valve if k >= det and not en), None)
        driving_before = any(en for k, en, _ in tl.valve if det - 20 <= k < det)
        if neutral is not None:
            ttn = (neutral - det) * T * 1000.0
        if not driving_before:
            detail = "the valves were not driven just before the fault became detectable"
    else:
        detail = "could not locate the moment the fault became detectable in the recording"
    recovered, why = recovery(tl, fault_names)
    if not recovered:
        detail = (detail + "; " if detail else "") + f"no recovery: {why}"
    return CaseResult(case.name, case.expect, detected, detected_as, ttn, recovered, detail)


def recovery(tl: Timeline, fault_names: dict[int, str] | None = None) -> tuple[bool, str]:
    """Did the loop come back after the operator's RESET, AUTO and START, and if not, which step of the
    recovery did not happen: the ECU's reset (its reset sequence), the gateway's fault cleared (its
    status), the ECU back in AUTO, a START carried out (a new cycle sequence with the request set), the
    valves driven again (an enabled valve frame)."""
    fault_names = fault_names or {int(f): f.name for f in Fault}
    if not tl.ecu:
        return False, "no ECU status in the recording"
    first_seq = tl.ecu[0][3]
    reset = next((k for k, _, _, seq in tl.ecu if seq != first_seq), None)
    if reset is None:
        return False, "the ECU never reported the RESET (its reset sequence did not change)"
    cleared = next((k for k, _, f in tl.status if k >= reset and f == 0), None)
    if cleared is None:
        after = [f for k, _, f in tl.status if k >= reset]
        return False, (f"the gateway's status never cleared its fault after the RESET at tick {reset} "
                       + (f"(still {fault_names.get(after[-1], after[-1])})" if after else "(no status after it)"))
    auto = next((k for k, mode, _, _ in tl.ecu if k >= reset and mode == tl.auto_mode), None)
    if auto is None:
        return False, f"the ECU never went back to AUTO after the RESET at tick {reset}"
    seq_at_auto = next((c for k, c, _ in tl.ecu_cycle if k >= auto), None)
    start = next((k for k, c, req in tl.ecu_cycle if k >= auto and req and c != seq_at_auto), None)
    if start is None:
        start = next((k for k, c, req in tl.ecu_cycle if k >= reset and req), None)
    if start is None:
        return False, f"the ECU carried out no START after going to AUTO at tick {auto} (no new cycle request)"
    # a valve frame is placed on the tick it answers, an ECU frame on the next: the first enabled frame
    # may answer the tick before the one the START is placed on
    driven = next((k for k, en, _ in tl.valve if k >= start - 1 and en), None)
    if driven is None:
        last = tl.valve[-1][0] if tl.valve else None
        states = sorted({fault_names.get(f, f) for k, _, f in tl.status if k >= start})
        return False, (f"the gateway never drove the valves after the START at tick {start} (valve frames up to "
                       f"tick {last}; its faults since: {', '.join(map(str, states)) or 'none'})")
    return True, f"reset at tick {reset}, fault cleared {cleared}, AUTO {auto}, START {start}, driven {driven}"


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


def _recover_after_kill(procs: _Procs, rec: Recorder, sender, contract: BusContract, common, killed_at: float,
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


def judge_valve(case: Case, work: Path, profile: Profile) -> CaseResult:
    """Faults the valves handle on their own, judged from what the valves did (the plant's report)."""
    want = case.expect.split(":", 1)[1]
    plant = json.loads((work / "plant.json").read_text()) if (work / "plant.json").exists() else {}
    if not plant:
        return CaseResult(case.name, case.expect, False, "no plant report", None, False)
    spans = []                      # (start, end, last good command) of each span in state `want`
    for v in plant["valves"].values():
        events = v["events"]
        for n, (t, state, last_good) in enumerate(events):
            if state == want:
                until = next((tt for tt, s2, _ in events[n + 1:] if s2 == "ACTIVE"), math.inf)
                spans.append((t, until, last_good))
    if not spans:
        return CaseResult(case.name, case.expect, False, "not seen", None, False)
    detail, measures = "", {}
    if want == "NEUTRAL_TIMEOUT":
        # the kill: the longest neutral-by-timeout (until the new gateway drives the valves again)
        t, until, last_good = max(spans, key=lambda x: x[1] - x[0])
        ttn = (t - last_good) * 1000.0
        trace = np.array(plant["trace"])
        after = trace[(trace[:, 0] >= t + 0.2) & (trace[:, 0] <= min(t + 1.2, until))]
        before = trace[(trace[:, 0] >= t - 0.2) & (trace[:, 0] < t)]
        if len(after) >= 20 and len(before) >= 5:        # rows of the trace (a sample every 10 ticks)
            speed_before = np.max(np.abs(np.diff(before[:, 1:4], axis=0)) / np.diff(before[:, :1], axis=0), axis=0)
            # a closed cylinder rings on its oil springs after an abrupt stop; the straight line through
            # the window is its drift, what is left around the line its ringing
            tt = after[:, 0] - after[0, 0]
            fits = [np.polyfit(tt, after[:, 1 + i], 1) for i in range(3)]
            drift = np.array([abs(f[0]) for f in fits])
            ringing = np.array([np.max(np.abs(after[:, 1 + i] - np.polyval(f, tt))) for i, f in enumerate(fits)])
            machine = load_machine(profile.machine)
            # the fastest creep that internal leakage allows: the cap <-> rod leak at the relief pressure,
            # over the rod's cross-section (what a differential cylinder's volume change needs)
            leak = np.array([c.internal_leakage * machine.supply.relief_pressure / (c.cap_area - c.rod_area)
                             for c in (machine.cylinders[j] for j in JOINTS)])
            measures = {name: [float(x) for x in v * 1000] for name, v in
                        (("speed_before_mm_s", speed_before), ("drift_mm_s", drift),
                         ("leakage_drift_mm_s", leak), ("ringing_mm", ringing))}
            detail = ("speed before (mm/s): " + ", ".join(f"{j} {v * 1000:.1f}" for j, v in zip(JOINTS, speed_before))
                      + "; 0.2-1.2 s after neutral: drift (mm/s) "
                      + ", ".join(f"{j} {v * 1000:.2f}" for j, v in zip(JOINTS, drift))
                      + " (leakage allows " + ", ".join(f"{v * 1000:.2f}" for v in leak) + ")"
                      + ", ringing (mm) " + ", ".join(f"{j} {d:.3f}" for j, d in zip(JOINTS, ringing * 1000)))
        else:
            detail = (f"the plant's trace holds {len(after)} samples 0.2-1.2 s after the neutral and {len(before)} "
                      f"before it: too few to judge the drift (the plant ran {trace[-1, 0] - t:.2f} s after it)")
    else:
        injected = [t for t, what in plant.get("injected", []) if what.startswith("valve-crc")]
        first = min(injected) if injected else None
        t, until, _ = min(spans)
        ttn = (t - first) * 1000.0 if first is not None else None
    return CaseResult(case.name, case.expect, True, want, ttn, math.isfinite(until), detail, measures)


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
    from exhil.lifecycle import Launcher
    launcher = Launcher()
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
    """`exhil faults --lifecycle`: the named operator and restart sequences of exhil/lifecycle.py."""
    from exhil.lifecycle import LIFECYCLE_CASES, run_cases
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
    """A CANopen profile: the device cases of exhil/faults_canopen.py, in the embedded lockstep loop."""
    from exhil import faults_canopen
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
