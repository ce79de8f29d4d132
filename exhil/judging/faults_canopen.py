"""The CANopen cases of the fault matrix (`exhil faults --profile canopen`): a device fault injected into
the emulated devices (plant_server/canopen_devices.py `inject`) of a running closed loop, or before the
gateway's bring-up, and judged from the frames on the bus as a second listener records them.

The loop is the embedded lockstep run (exhil/running/run.py: the plant, the ECU and the gateway in one process,
the devices brought up by the gateway's NMT master first); the listener is one more receiver on its bus.
Times are in plant ticks, deterministic on any machine:
- "becomes detectable": the tick of the frame that shows the fault (the node's first EMCY, its first
  heartbeat with another NMT state than OPERATIONAL, the valve's first status word that is not ACTIVE);
  for a lost heartbeat, the first tick at which the node's newest heartbeat on the bus is older than the
  consumer time (profile [canopen] heartbeat_consumer_time);
- "neutral": the first set-point RPDO on the bus from then on with every set point at 0;
- the valves: the first tick from then on at which every emulated valve's spool command is 0.
A case in which the loop must not start (an SDO abort during the configuration, a wrong identity, a node
missing) is judged on the refusal: its fault code, one line naming the node, and no set point, SYNC or
NMT start on the bus.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import can

from dbc.canopen_map import EMCY_BASE, HEARTBEAT_BASE, NMT_ID, SYNC_ID, canopen_config, dsm_state_name
from dbc.codec import BusContract
from exhil_lib.machine import JOINTS
from exhil_lib.profile import MACHINE_TIMING, Profile
from gateway.canopen_master import BringUpRefused
from gateway.supervisor import Fault

INJECT_AT = 1.0        # s of plant time: the cycle (from 0.1 s) is running, every cylinder moving
RUN_AFTER = 0.15       # s after the injection the run ends (the consumer time is 30 ms)
NEUTRAL_WITHIN = 2     # periods: the bound from detectable to neutral set points


@dataclass
class CanopenCase:
    name: str
    expect: str                  # the gateway Fault name
    node: str                    # the device the fault is on
    action: str                  # CanopenDevices.inject's
    kw: dict = field(default_factory=dict)
    at: str = "loop"             # "loop": at INJECT_AT in the running loop; "bring-up": before the bring-up


def canopen_cases() -> list[CanopenCase]:
    return [
        CanopenCase("heartbeat lost (arm sensor)", "CANOPEN_HEARTBEAT_LOST", "arm_sensor", "stop_heartbeat"),
        CanopenCase("EMCY from a valve (2310h, current)", "CANOPEN_EMCY", "arm_valve", "emcy", {"code": 0x2310}),
        CanopenCase("device drops to pre-operational", "CANOPEN_NMT_STATE", "boom_valve", "enter_pre_operational"),
        CanopenCase("valve leaves its active state", "CANOPEN_VALVE_NOT_ACTIVE", "bucket_valve", "leave_active",
                    {"to": "DISABLED"}),
        CanopenCase("SDO abort during configuration", "CANOPEN_SDO_ABORT", "bucket_sensor", "abort_sdo",
                    {"index": 0x1800, "sub": 2, "code": 0x08000022}, at="bring-up"),
        CanopenCase("wrong identity", "CANOPEN_IDENTITY", "arm_valve", "wrong_identity", {"product": 0x409},
                    at="bring-up"),
        CanopenCase("node missing at bring-up", "CANOPEN_NODE_MISSING", "boom_sensor", "go_silent", at="bring-up"),
    ]


@dataclass
class CanopenCaseResult:
    case: CanopenCase
    detected: bool                           # the gateway's fault, or the refusal's, is the expected one
    detected_as: str
    reason: str = ""
    detectable_tick: int | None = None
    neutral_periods: int | None = None       # set points neutral on the bus, periods after detectable
    valves_neutral_periods: int | None = None  # the emulated valves' spools neutral, periods after detectable
    refused: bool = False                    # bring-up cases: the loop did not start
    detail: str = ""

    name = property(lambda self: self.case.name)
    code = property(lambda self: self.case.expect)
    at = property(lambda self: self.case.at)

    @property
    def ok(self) -> bool:
        if self.at == "bring-up":
            return self.detected and self.refused and "\n" not in self.reason
        return (self.detected and self.neutral_periods is not None and self.neutral_periods <= NEUTRAL_WITHIN)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        case = d.pop("case")
        return {"name": self.name, "code": self.code, "at": self.at, "node": case["node"], **d, "ok": self.ok}


class _Tap:
    """One more receiver on the run's embedded bus: every frame, placed on the plant tick it was sent in
    (in lockstep the plant's frames of tick k, then the ECU's and the gateway's answers to tick k)."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="embedded", channel=channel)
        self.frames: list[tuple[int, can.Message]] = []

    def take(self, tick: int) -> None:
        while (m := self.bus.recv(0.0)) is not None:
            self.frames.append((tick, m))

    def close(self) -> None:
        self.bus.shutdown()


def run_case(case: CanopenCase, profile: Profile) -> CanopenCaseResult:
    from exhil.running.run import RunConfig, run_embedded_lockstep
    cfg = canopen_config(profile)
    spec = cfg.node(case.node)
    contract = BusContract.from_profile(profile)
    period = profile.timing.period
    inject_tick = int(round(INJECT_AT / period))
    taps: list[_Tap] = []
    valves_neutral: list[int] = []
    state = {"tick": -1}

    def on_start(plant, ecu, gateway):
        taps.append(_Tap(gateway.bus.channel_id))
        if case.at == "bring-up":
            plant.adapter.devices.inject(case.node, case.action, **case.kw)

    def on_tick(t, plant, ecu, gateway):
        k = state["tick"] = state["tick"] + 1
        taps[0].take(k)
        if case.at == "loop" and k == inject_tick:
            plant.adapter.devices.inject(case.node, case.action, **case.kw)
        if k >= inject_tick and all(c == 0.0 for c in plant.adapter.spool_commands):
            valves_neutral.append(k)

    run_cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile=str(profile.source))
    try:
        try:
            gateway, *_ = run_embedded_lockstep(run_cfg, profile, on_tick=on_tick, on_start=on_start,
                                                max_time=INJECT_AT + RUN_AFTER)
        except BringUpRefused as exc:
            return _judge_refusal(case, exc, taps[0], contract)
        taps[0].take(state["tick"] + 1)                   # the exit's frames
        if case.at == "bring-up":
            return CanopenCaseResult(case, False, "none (the loop started)",
                                     detail="the bring-up was not refused")
        sup = gateway.supervisor
        detected_as = sup.fault.name if sup.fault is not Fault.NONE else "none"
        r = CanopenCaseResult(case, sup.fault.name == case.expect, detected_as,
                              reason=sup.fault_reason or "")
        det = _detectable(case, taps[0].frames, cfg, spec, period, inject_tick)
        r.detectable_tick = det
        if det is None:
            r.detail = "could not locate the moment the fault became detectable in the recording"
            return r
        rpdo_ids = {contract.frame_id(f"{j}.valve_command") for j in JOINTS}
        neutral = next((k for k, m in taps[0].frames if k >= det and m.arbitration_id in rpdo_ids
                        and not any(m.data)), None)
        driving = any(k for k, m in taps[0].frames if det - 20 <= k < det and m.arbitration_id in rpdo_ids
                      and any(m.data))
        r.neutral_periods = None if neutral is None else neutral - det
        later = [k for k in valves_neutral if k >= det]
        r.valves_neutral_periods = later[0] - det if later else None
        if not driving:
            r.detail = "the set points were not driven just before the fault became detectable"
        return r
    finally:
        for tap in taps:
            tap.close()


def _detectable(case, frames, cfg, spec, period, inject_tick) -> int | None:
    node_id = spec.node_id
    if case.expect == "CANOPEN_HEARTBEAT_LOST":
        beats = [k for k, m in frames if m.arbitration_id == HEARTBEAT_BASE + node_id]
        last = max((k for k in beats if k <= inject_tick), default=None)
        if last is None or any(k > last for k in beats):
            return None
        return last + int(math.floor(cfg.heartbeat_consumer_time / period + 1e-9)) + 1
    for k, m in frames:
        if k < inject_tick:
            continue
        if case.expect == "CANOPEN_EMCY" and m.arbitration_id == EMCY_BASE + node_id and int.from_bytes(m.data[:2], "little"):
            return k
        if case.expect == "CANOPEN_NMT_STATE" and m.arbitration_id == HEARTBEAT_BASE + node_id and m.data[0] != 0x05:
            return k
        if case.expect == "CANOPEN_VALVE_NOT_ACTIVE" and m.arbitration_id == spec.pdo("tpdo1").cob_id(node_id):
            if dsm_state_name(int.from_bytes(m.data[:2], "little")) != "ACTIVE":
                return k
    return None


def _judge_refusal(case: CanopenCase, exc: BringUpRefused, tap: _Tap, contract) -> CanopenCaseResult:
    tap.take(0)
    rpdo_ids = {contract.frame_id(f"{j}.valve_command") for j in JOINTS}
    started = [m for _, m in tap.frames if m.arbitration_id == NMT_ID and m.data[:1] == b"\x01"]
    loop_frames = [m for _, m in tap.frames if m.arbitration_id in rpdo_ids or m.arbitration_id == SYNC_ID]
    msg = str(exc)
    r = CanopenCaseResult(case, exc.fault.name == case.expect, exc.fault.name,
                          reason=msg, refused=not started and not loop_frames)
    if case.node not in msg:
        r.detected = False
        r.detail = f"the refusal does not name {case.node}"
    if started or loop_frames:
        r.detail = f"{len(started)} NMT start and {len(loop_frames)} set-point or SYNC frames on the bus"
    return r


def run_matrix(profile: Profile, only=None, progress=print) -> list[CanopenCaseResult]:
    cases = canopen_cases()
    if only:
        cases = [c for c in cases if any(o.lower() in c.name.lower() for o in only)]
    # judged at a real machine's timeouts, as the bench matrix is; on the embedded bus (the listener joins it)
    profile = dataclasses.replace(profile, timing=dataclasses.replace(MACHINE_TIMING, period=profile.timing.period))
    profile = profile.with_bus(dataclasses.replace(profile.bus, interface="embedded"))
    results = []
    for n, case in enumerate(cases):
        progress(f"[{n + 1}/{len(cases)}] {case.name} ({'before the bring-up' if case.at == 'bring-up' else 'lockstep'}) ...")
        r = run_case(case, profile)
        if r.at == "bring-up":
            progress(f"    refused as {r.detected_as}: {r.reason}" if r.refused else f"    {r.detail}")
        else:
            progress(f"    detected as {r.detected_as}, set points neutral after {r.neutral_periods} periods, "
                     f"valves after {r.valves_neutral_periods}{'; ' + r.detail if r.detail else ''}")
        results.append(r)
    return results


def markdown(results: list[CanopenCaseResult]) -> str:
    lines = ["| fault | expected | detected as | set points neutral (periods) | valves neutral (periods) | verdict |",
             "|---|---|---|---|---|---|"]
    for r in results:
        if r.at == "bring-up":
            lines.append(f"| {r.name} | {r.code} | {r.detected_as} | loop refused to start | - | "
                         f"{'ok' if r.ok else 'FAIL'} |")
        else:
            lines.append(f"| {r.name} | {r.code} | {r.detected_as} | {_n(r.neutral_periods)} | "
                         f"{_n(r.valves_neutral_periods)} | {'ok' if r.ok else 'FAIL'} |")
    return "\n".join(lines)


def _n(x) -> str:
    return "-" if x is None else str(x)
