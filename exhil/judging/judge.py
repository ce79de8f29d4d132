"""The judge: a run judged from the frames a second listener recorded on the bus, for the fault matrix
(exhil/judging/faults.py) and the lifecycle sequences (exhil/judging/lifecycle.py).

- The fault matrix (`build_timeline`, `judge_case`, `recovery`, `judge_valve`): each recorded frame placed
  on a plant tick; the code the gateway reported; the tick at which the fault became detectable; the
  first neutral valve frame after it; which step of the recovery did or did not happen.
- The lifecycle (`Invariants`): what must hold after every step of a sequence, whatever came before.

The judge keeps no copy of the supervisor's rules. "Detectable" is the tick at which the gateway's own
supervisor (gateway/supervisor.py), built as the gateway builds it (`Limits.from_profile(profile)`, the
profile's timing, the machine's strokes, the profile's calibration), sees the fault when the recorded
frames are replayed into it tick by tick (`detectable_tick`): a change of a rule or a limit changes
the judge with it. What the replay cannot show is the gateway's own timing: that is the measure (the
time from that tick to the neutral frame on the bus).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbc.codec import BusContract, choice_table
from dbc.e2e import SequenceChecker
from dbc.fastpath import BAD_CRC, BAD_LENGTH
from exhil_lib import roles
from exhil_lib.machine import JOINTS, load_machine
from exhil_lib.profile import Profile
from gateway.supervisor import Fault, Limits, Supervisor

MARKER_ID = 0x7FE          # the lifecycle rig's step marker: an ID no contract here maps
NODES = ("plant", "ecu", "gateway")
REACTION_FRAMES = 2        # a change the gateway must act on: at most this many valve frames later


@dataclass
class Event:
    """A step of a lifecycle sequence, as the marker frame before it numbers it."""
    marker: int
    kind: str                     # start, kill, stop, pause, resume, request, wait
    node: str | None = None
    detail: str = ""
    incarnation: int = 0


# ============================================================================ the fault matrix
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
def supervisor_for(profile: Profile) -> Supervisor:
    """The supervisor as the gateway builds it (gateway/node.py): the profile's timing and limits."""
    machine = load_machine(profile.machine)
    return Supervisor(profile.timing, np.array([machine.cylinders[j].stroke for j in JOINTS]),
                      Limits.from_profile(profile))


def detectable_tick(case, tl: Timeline, profile: Profile, inject_tick: int) -> int | None:
    """The first tick from the injection on at which the gateway's supervisor, fed the recorded frames as
    the gateway feeds it (gateway/inputs.py: the E2E check, the calibration, then the value; each tick's
    evaluation with the ECU's last status and the valve command of the tick before), counts the fault
    `case.expect` once more than before the injection."""
    if case.expect.startswith("valve:"):
        return tl.bad_valve_frames[0] if tl.bad_valve_frames else None
    quiet = logging.getLogger("exhil.gateway.supervisor")
    level = quiet.level
    quiet.setLevel(logging.ERROR)             # the replay's faults are no news in this process
    try:
        return _replay(Fault[case.expect].name, tl, profile, inject_tick)
    finally:
        quiet.setLevel(level)


def _replay(want: str, tl: Timeline, profile: Profile, inject_tick: int) -> int | None:
    T, timing = tl.period, profile.timing
    sup = supervisor_for(profile)
    seq = [SequenceChecker(max_delta=timing.max_counter_delta, resync_after=timing.sensor_timeout) for _ in JOINTS]
    cal = [profile.calibration[j] for j in JOINTS]
    by_tick: dict[int, list] = {}
    for idx, j in enumerate(JOINTS):
        for k, f in tl.positions[j]:
            by_tick.setdefault(k, []).append((0, idx, f))
    for k in tl.unknown:
        by_tick.setdefault(k, []).append((1, None, None))
    for k, mode, estop, reset_seq in tl.ecu:
        by_tick.setdefault(k, []).append((2, (mode, estop, reset_seq), None))
    commands = {k: (spools if en else [0.0, 0.0, 0.0]) for k, en, spools in tl.valve}
    pos, pos_time = np.full(3, np.nan), np.full(3, -np.inf)
    ecu_tick, ecu_auto, ecu_estop, ecu_reset = None, False, False, None
    foreign, before = _Unknown(), 0
    for k in range(tl.ticks):
        now = k * T
        # a tick's frames in the order they came (sorted() is stable): positions, unknown frames, the ECU
        for kind, x, f in sorted(by_tick.get(k, ()), key=lambda e: e[0]):
            if kind == 0:
                idx = x
                if not f.length_ok or not f.crc_ok:
                    sup.bad_position_frame(idx, BAD_LENGTH if not f.length_ok else BAD_CRC, 0, now)
                    continue
                if f.counter is not None and not sup.position_counter_ok(idx, seq[idx].check(f.counter, now),
                                                                         f.counter, now):
                    continue
                pos[idx] = p = cal[idx].to_position(f.values[roles.POSITION[idx]])
                pos_time[idx] = now
                sup.on_position_value(idx, p, int(f.values.get(roles.SENSOR_STATUS[idx], 0)), now)
            elif kind == 1:
                sup.on_foreign_frame(foreign, now)
            else:
                mode, ecu_estop, reset_seq = x
                if ecu_reset is not None and reset_seq != ecu_reset:
                    sup.reset(now)
                ecu_tick, ecu_auto, ecu_reset = k, mode == tl.auto_mode, reset_seq
        ecu_age = (k - ecu_tick) * T if ecu_tick is not None else math.inf
        sup.evaluate(now, pos, pos_time, ecu_age=ecu_age, ecu_enabled=ecu_auto, estop=ecu_estop,
                     last_command=np.asarray(commands.get(k - 1, (0.0, 0.0, 0.0)), dtype=float))
        if k < inject_tick - 1:
            before = sup.counts.get(want, 0)
        elif sup.counts.get(want, 0) > before:
            return k
    return None


class _Unknown:
    """An unknown frame, as the supervisor's flood count sees it (the recording keeps only its tick)."""
    is_error_frame = False
    arbitration_id = 0


# ---------------------------------------------------------------------------- verdicts
def judge_case(case, tl: Timeline, profile: Profile, inject_tick: int, work: Path) -> CaseResult:
    """A fault-matrix case (exhil/judging/faults.py: Case): the code the gateway reported after the injection, the
    time from the moment the fault became detectable to the first neutral valve frame, the recovery."""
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


def judge_valve(case, work: Path, profile: Profile) -> CaseResult:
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


# ============================================================================ the lifecycle invariants
class Invariants:
    """The rules a recording of a sequence must keep, fed the recorded frames in order, step by step.

    Periods are counted in valve frames: the gateway sends one a tick, so "within 2 periods" is "within
    2 valve frames" however this machine stalls. Events (the bench's markers) say which gateway is on the
    bus, and which nodes run."""

    @classmethod
    def for_timing(cls, contract: BusContract, timing) -> "Invariants":
        """The invariants of nodes that run at `timing` (the profile's, with the run's overrides, as the
        nodes read it): a peer paused for half its timeout or more may be taken as silent."""
        return cls(contract, silent_after={"plant": 0.5 * timing.sensor_timeout, "ecu": 0.5 * timing.heartbeat_timeout},
                   sensor_timeout=timing.sensor_timeout, heartbeat_timeout=timing.heartbeat_timeout)

    def __init__(self, contract: BusContract, silent_after: dict[str, float] | None = None,
                 sensor_timeout: float | None = None, heartbeat_timeout: float | None = None):
        self.c = contract
        self.silent_after = silent_after or {}      # node -> the shortest pause that its peers may see as silence
        # the plant's position frames silent on the bus this long: a sensor timeout is the right answer,
        # whatever the step asked (this shared host stalls a paused-and-resumed process now and then)
        self.silent_bus = 0.8 * sensor_timeout if sensor_timeout else None
        self.position_ids = {contract.frame_id(r) for r in roles.POSITION}
        self.last_position_t = None
        self._t = 0.0                               # the arrival time of the frame being judged
        self.valve_ids = {contract.frame_id(r) for r in roles.VALVE_COMMAND}
        self.enable_roles = [r for r in roles.VALVE_ENABLE if contract.has_role(r)]
        self.ids = {"ecu": contract.frame_id("ecu.mode"), "gateway": contract.frame_id("gateway.state"),
                    "request": contract.frame_id("bench.request")}
        self.wanted = self.valve_ids | set(self.ids.values())
        self.modes = {v: k for k, v in choice_table(contract, "ecu.mode").items()}
        self.requests = {v: k for k, v in choice_table(contract, "bench.request").items()}
        self.results = {v: k for k, v in choice_table(contract, "ecu.request_result").items()} \
            if contract.has_role("ecu.request_result") else {}
        self.fault_names = {v: k for k, v in choice_table(contract, "gateway.fault").items()}
        self.violations: list[str] = []
        self.step = 0
        self.up = {n: False for n in NODES}         # running and not paused, as the markers tell
        self.alive = {n: False for n in NODES}      # started and not yet killed or stopped (paused or not)
        self.gw_inc = 0
        self.ecu = None                             # the ECU's last status
        self.start_ok = False                       # a START since this gateway joined and since the last RESET
        self.after_reset = None                     # valve frames since a RESET took the START away
        self.after_disallow = None                  # valve frames since the ECU stopped enabling (None: enabled)
        self.estop_request = None                   # [step, ECU status frames since] of an E-stop asked, not yet shown
        self.after_estop = None                     # valve frames since the ECU first said ESTOP
        self.reset_request = None                   # [step, ECU status frames since, its counter] of a RESET
                                                    # after an E-stop
        self.clean_join = None                      # the gateway that joined a clean bus, while it stays clean
        self.heartbeat_timeout = heartbeat_timeout
        self.last_gateway_t = None                  # receive time of the last GATEWAY_STATUS
        self.gateway_silences: list[tuple[int, float]] = []   # (step, gap s) of each gap >= the heartbeat timeout
        self.statuses: dict[int, set[int]] = {}     # gateway incarnation -> fault codes it put on the bus
        self._events: dict[int, Event] = {}

    def _sensors_fell_silent(self) -> bool:
        """No position frame on the bus for silent_bus s, up to the frame being judged."""
        return (self.silent_bus is not None and self.last_position_t is not None
                and self._t - self.last_position_t >= self.silent_bus)

    def _say(self, text: str) -> None:
        self.violations.append(f"step {self.step}: {text}")

    def feed(self, frames, events: list[Event]) -> None:
        for e in events:
            self._events[e.marker] = e
        for t, msg in frames:
            fid = msg.arbitration_id
            self._t = msg.timestamp or t            # the kernel's receive time (udp_multicast): no recorder stall
            if fid in self.position_ids:
                if self._sensors_fell_silent():
                    self.clean_join = None          # the bus was not clean: the sensors fell silent
                self.last_position_t = t
            elif fid == MARKER_ID and not msg.is_extended_id:
                self._marker(int.from_bytes(msg.data[:4], "little"))
            elif fid in self.wanted:
                f = self.c.decode(msg)
                if f is not None and f.valid:
                    if fid in self.valve_ids:
                        self._valve(f.values)
                    elif fid == self.ids["ecu"]:
                        self._ecu(f.values)
                    elif fid == self.ids["gateway"]:
                        self._gateway_heard()
                        self._gateway(f.values)
                    else:
                        self._request(f.values, f.counter)

    def _marker(self, marker: int) -> None:
        self.step = marker
        e = self._events.get(marker)
        if e is None:
            return
        if e.kind in ("start", "resume"):
            self.up[e.node] = True
        elif e.kind in ("kill", "stop", "pause"):
            self.up[e.node] = False
        if e.kind == "start":
            self.alive[e.node] = True
        elif e.kind in ("kill", "stop"):
            self.alive[e.node] = False
            if e.node in ("plant", "ecu"):
                self.clean_join = None              # a peer that goes silent: no clean bus any more
        if e.kind == "pause" and e.node in self.silent_after and float(e.detail) >= self.silent_after[e.node]:
            self.clean_join = None                  # long enough to time out: a fault is the right answer
        if e.kind == "start" and e.node == "gateway":
            self.gw_inc, self.start_ok, self.after_reset = e.incarnation, False, None
            clean = self.up["plant"] and self.up["ecu"] and not (self.ecu and self.ecu["estop"])
            self.clean_join = self.gw_inc if clean else None
        if e.kind == "start" and e.node == "ecu":
            self.ecu, self.start_ok, self.after_reset = None, False, None    # a new ECU: a new count, OFF
        if e.kind == "request" and e.detail.endswith(":estop"):
            self.clean_join = None

    def _request(self, v: dict, counter: int | None) -> None:
        name = self.requests.get(int(v["bench.request"]))
        if not self.up["ecu"]:
            return                                   # nobody to honour it (killed or paused)
        if name == "ESTOP" and self.estop_request is None and not (self.ecu and self.ecu["estop"]):
            self.estop_request = [self.step, 0]
        elif name == "RESET" and self.ecu and self.ecu["estop"]:
            self.reset_request = [self.step, 0, counter or 0, int(v.get("bench.client", 0))]

    def _ecu(self, v: dict) -> None:
        new = {"mode": self.modes.get(int(v["ecu.mode"])), "enable": bool(v.get("ecu.enable", 0)),
               "estop": bool(v.get("ecu.estop", 0)), "reset_seq": int(v.get("ecu.reset_seq", 0)),
               "cycle_seq": int(v.get("ecu.cycle_seq", 0)), "request": bool(v.get("ecu.cycle_request", 0))}
        old = self.ecu
        if old is not None:
            if new["reset_seq"] != old["reset_seq"]:
                if self.start_ok:
                    self.after_reset = 0             # a RESET: every start before it is spent (the
                self.start_ok = False                # gateway has REACTION_FRAMES to see it)
            elif new["cycle_seq"] != old["cycle_seq"] and new["request"] and self.alive["gateway"]:
                self.start_ok, self.after_reset = True, None    # a START carried out after this gateway joined
        enabled = new["mode"] == "AUTO" and new["enable"] and not new["estop"]
        if not enabled and self.after_disallow is None:
            self.after_disallow = 0
        elif enabled:
            self.after_disallow = None
        if new["estop"]:
            if self.after_estop is None:
                self.after_estop = 0
            self.estop_request = None
        else:
            self.after_estop = None
        if self.estop_request is not None:
            self.estop_request[1] += 1
            if self.estop_request[1] > 3:
                self.violations.append(f"step {self.estop_request[0]}: an E-stop request the ECU did not honour "
                                       f"(3 status frames later it reports {new['mode']})")
                self.estop_request = None
        if self.reset_request is not None:
            self.reset_request[1] += 1
            if not new["estop"]:
                self.reset_request = None
            elif self._answered_too_soon(v, "RESET", self.reset_request[2], self.reset_request[3]):
                # the ECU refused that frame as too soon after the request before it (within 100 ms: two
                # terminals) and said so; the client sends it again once the spacing has passed
                # (ecu_sim/client.py), and that frame is the request to honour
                self.reset_request = None
            elif self.reset_request[1] > 3:
                self.violations.append(f"step {self.reset_request[0]}: a RESET after an E-stop that the ECU did "
                                       f"not honour (3 status frames later it still reports ESTOP)")
                self.reset_request = None
        self.ecu = new

    def _answered_too_soon(self, v: dict, request: str, counter: int, client: int) -> bool:
        """The ECU's status echoes `request` with `counter` of `client`, refused as too soon."""
        return (self.results.get(int(v.get("ecu.request_result", 0))) == "REFUSED_TOO_SOON"
                and self.requests.get(int(v.get("ecu.request_code", -1))) == request
                and int(v.get("ecu.request_counter", -1)) == counter
                and int(v.get("ecu.request_client", 0)) == client)

    def _gateway_heard(self) -> None:
        last, self.last_gateway_t = self.last_gateway_t, self._t
        if last is not None and self.heartbeat_timeout and self._t - last >= self.heartbeat_timeout \
                and self.alive["gateway"]:
            self.gateway_silences.append((self.step, self._t - last))

    def gateway_fell_silent(self, step: int) -> bool:
        """The gateway's status frames stopped for its heartbeat timeout or longer around request `step`
        (from the request before it to the one after): the ECU was right to leave AUTO."""
        return any(step - 2 <= s <= step + 1 for s, _ in self.gateway_silences)

    def _gateway(self, v: dict) -> None:
        code = int(v.get("gateway.fault", 0))
        self.statuses.setdefault(self.gw_inc, set()).add(code)
        if code and self.clean_join == self.gw_inc:
            name = self.fault_names.get(code, str(code))
            if name == "SENSOR_TIMEOUT" and self._sensors_fell_silent():
                pass                                # the sensors' frames really stopped that long
            elif not (name == "ESTOP" and self.ecu and self.ecu["estop"]):
                self._say(f"gateway {self.gw_inc} joined a clean bus and latched {name}")
            self.clean_join = None

    def _valve(self, v: dict) -> None:
        if self.after_disallow is not None:
            self.after_disallow += 1
        if self.after_estop is not None:
            self.after_estop += 1
        if self.after_reset is not None:
            self.after_reset += 1
        if not all(bool(v.get(r, 1)) for r in self.enable_roles):
            return                                   # neutral, enable off
        mode = self.ecu["mode"] if self.ecu else "none heard"
        if self.after_disallow is not None and self.after_disallow > REACTION_FRAMES:
            self._say(f"valves open (gateway {self.gw_inc}) {self.after_disallow} valve frames after the ECU stopped "
                      f"enabling them (mode {mode})")
            self.after_disallow = None               # said once
        if self.after_estop is not None and self.after_estop > REACTION_FRAMES:
            self._say(f"valves open {self.after_estop} valve frames after the ECU reported the E-stop")
            self.after_estop = None
        if not self.start_ok and not (self.after_reset is not None and self.after_reset <= REACTION_FRAMES):
            self._say(f"valves open (gateway {self.gw_inc}, ECU mode {mode}) without a START since the gateway "
                      f"joined and since the last RESET")
            self.start_ok = True                     # said once

    def finish(self, ended: list) -> list[str]:
        """The end of the sequence: every fault a gateway latched was on the bus before it stopped."""
        for n in ended:
            if n.name != "gateway" or n.ended != "stopped" or n.report is None:
                continue                             # a killed gateway cannot say goodbye
            if not n.report.exists():
                self.violations.append(f"gateway {n.incarnation} stopped without writing its report")
                continue
            latched = json.loads(n.report.read_text())["loop"]["faults"]["events"]
            seen = self.statuses.get(n.incarnation, set())
            for ev in latched:
                code = next((k for k, name in self.fault_names.items() if name == ev["fault"]), None)
                if code not in seen:
                    self.violations.append(f"gateway {n.incarnation} latched {ev['fault']} ({ev['reason']}) and "
                                           f"stopped without saying so in a GATEWAY_STATUS")
        return self.violations
