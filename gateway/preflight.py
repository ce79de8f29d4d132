"""The pre-flight check before AUTO: is everything the gateway needs on the bus, and sane?

It listens, without transmitting, for `duration` seconds and checks:
- the bus: it opens and frames arrive;
- each position sensor: present, at its cycle time, E2E valid (CRC, counter), in range, status OK;
- each valve: answering (its status frame, where the profile maps one), and its state;
- the ECU: heartbeat present and fresh, its mode, enable and E-stop.
The result is one line per check (PASS / WARN / FAIL / INFO and why). `exhil preflight` prints it and
exits non-zero on any FAIL; `exhil gateway --preflight` refuses to start on one. A WARN passes but says
that a rate or an age is outside what the profile expects: frames that come more than RATE_SLACK times
their cycle time apart (at 3 times it is a FAIL), an ECU last heard more than AGE_CYCLES of its cycles
ago.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dbc.codec import BusContract, choice_table
from dbc.e2e import SequenceChecker, SequenceStatus
from exhil_lib.machine import JOINTS, load_machine
from exhil_lib import roles


RATE_SLACK = 1.25      # median interval / cycle time beyond which a frame's rate is out of bounds (WARN)
AGE_CYCLES = 3         # an ECU heard last more than this many of its cycles ago: WARN


@dataclass
class Check:
    name: str
    status: str        # PASS, WARN, FAIL, INFO
    detail: str

    def __str__(self) -> str:
        return f"{self.status:<5} {self.name:<24} {self.detail}"


def frames_from_now(bus, duration: float):
    """The frames that arrive within `duration` s from now. Frames queued before the check began say
    nothing about now (a node that has just died would pass): they are dropped first (for at most 0.5 s)."""
    drain_until = time.monotonic() + 0.5
    while bus.recv(0) is not None and time.monotonic() < drain_until:
        pass
    end = time.monotonic() + duration
    while time.monotonic() < end:
        msg = bus.recv(max(0.0, end - time.monotonic()))
        if msg is not None:
            yield msg


def preflight(bus, profile, duration: float = 1.0) -> list[Check]:
    contract = BusContract.from_profile(profile)
    strokes = load_machine(profile.machine).strokes
    cal = [profile.calibration[j] for j in JOINTS]
    pos_msg = {contract.message_for_role(r): i for i, r in enumerate(roles.POSITION)}
    ecu_msg = contract.message_for_role("ecu.mode") if contract.has_role("ecu.mode") else None
    vs_msg = {contract.message_for_role(r): i for i, r in enumerate(roles.VALVE_STATE)
              if contract.has_role(r)}
    seq = {m: SequenceChecker(max_delta=profile.timing.max_counter_delta) for m in contract.codecs}
    times = [[] for _ in JOINTS]
    values = [[] for _ in JOINTS]
    status = [set() for _ in JOINTS]
    e2e_bad = [0, 0, 0]
    valve_states: dict[int, set] = {i: set() for i in vs_msg.values()}
    ecu: list[dict] = []
    total = 0
    for msg in frames_from_now(bus, duration):
        total += 1
        f = contract.decode(msg)
        if f is None:
            continue
        ok = f.valid
        if ok and f.counter is not None and f.message in seq:
            ok = seq[f.message].check(f.counter) not in (SequenceStatus.REPEATED, SequenceStatus.WRONG_SEQUENCE)
        if f.message in pos_msg:
            i = pos_msg[f.message]
            if not ok:
                e2e_bad[i] += 1
                continue
            times[i].append(time.monotonic())
            values[i].append(cal[i].to_position(f.values[f"{JOINTS[i]}.position"]))
            status[i].add(int(f.values.get(f"{JOINTS[i]}.sensor_status", 0)))
        elif f.message == ecu_msg and ok:
            ecu.append(dict(f.values) | {"_t": time.monotonic()})
        elif f.message in vs_msg and ok:
            i = vs_msg[f.message]
            valve_states[i].add(int(f.values.get(f"{JOINTS[i]}.valve_state", -1)))
    checks = [Check("bus", "PASS" if total else "FAIL",
                    f"{profile.bus}: {total} frames in {duration:.1f} s" if total else f"{profile.bus}: no frames at all")]
    period = contract.cycle_time(f"{JOINTS[0]}.position") or profile.timing.period
    for i, j in enumerate(JOINTS):
        n = len(times[i])
        if n == 0:
            checks.append(Check(f"{j} sensor", "FAIL", f"no valid position frame ({e2e_bad[i]} failed E2E)"))
            continue
        interval = float(np.median(np.diff(times[i]))) if n > 1 else float("nan")
        v = np.array(values[i])
        problems = []
        if e2e_bad[i]:
            problems.append(f"{e2e_bad[i]} frames failed E2E")
        if v.min() < -0.005 or v.max() > strokes[i] + 0.005:
            problems.append(f"position {v.min() * 1000:.1f}..{v.max() * 1000:.1f} mm outside 0..{strokes[i] * 1000:.0f} mm")
        if any(s >= 2 for s in status[i]):
            problems.append(f"sensor status {sorted(status[i])}")
        if n > 1 and interval > 3 * period:
            problems.append(f"one frame every {interval * 1000:.1f} ms (expected {period * 1000:.0f} ms)")
        detail = f"{v[-1] * 1000:.2f} mm, {n} frames, every {interval * 1000:.2f} ms" if n > 1 else f"{v[-1] * 1000:.2f} mm"
        slow = n > 1 and not problems and interval > RATE_SLACK * period
        if slow:
            detail += (f": slower than the profile's cycle of {period * 1000:g} ms (x{interval / period:.2f}; "
                       f"the gateway would see a position {interval * 1000:.1f} ms old)")
        checks.append(Check(f"{j} sensor", "FAIL" if problems else ("WARN" if slow else "PASS"),
                            "; ".join(problems) or detail))
    names = {v: k for k, v in choice_table(contract, "boom.valve_state").items()} if vs_msg else {}
    for i, j in enumerate(JOINTS):
        if i not in valve_states:
            checks.append(Check(f"{j} valve", "INFO", "the profile maps no valve status: cannot see it answer"))
        elif not valve_states[i]:
            checks.append(Check(f"{j} valve", "FAIL", "no valve status frame: the valve does not answer"))
        else:
            checks.append(Check(f"{j} valve", "PASS", "answering, state " + ", ".join(names.get(s, str(s)) for s in sorted(valve_states[i]))))
    if ecu_msg is None:
        checks.append(Check("ECU", "FAIL", "the profile maps no ECU status: the gateway can never be enabled"))
    elif not ecu:
        checks.append(Check("ECU", "FAIL", "no ECU heartbeat"))
    else:
        modes = {v: k for k, v in choice_table(contract, "ecu.mode").items()}
        last = ecu[-1]
        mode = modes.get(int(last["ecu.mode"]), str(last["ecu.mode"]))
        age = time.monotonic() - last["_t"]
        fresh = age <= max(profile.timing.heartbeat_timeout, 0.05)
        cycle = contract.cycle_time("ecu.mode") or 0.01
        gaps = np.diff([e["_t"] for e in ecu])
        interval = float(np.median(gaps)) if gaps.size else float("nan")
        detail = (("" if fresh else "ECU heartbeat stale; ") + f"mode {mode}, enable {int(last.get('ecu.enable', 0))}, E-stop {int(last.get('ecu.estop', 0))}, "
                  f"heartbeat {len(ecu)} frames, last {age * 1000:.0f} ms ago")
        late = []
        if age > AGE_CYCLES * cycle:
            late.append(f"last heard {age * 1000:.0f} ms ago, more than {AGE_CYCLES} of its {cycle * 1000:g} ms cycles")
        if gaps.size and interval > RATE_SLACK * cycle:
            late.append(f"one heartbeat every {interval * 1000:.1f} ms against its cycle of {cycle * 1000:g} ms")
        status = "PASS" if fresh and not last.get("ecu.estop", 0) else "FAIL"
        if status == "PASS" and late:
            status, detail = "WARN", detail + ": " + "; ".join(late)
        checks.append(Check("ECU", status, detail))
    return checks


def passed(checks: list[Check]) -> bool:
    return all(c.status != "FAIL" for c in checks)


def verdict(checks: list[Check]) -> str:
    """The last line of a pre-flight: passed (and how many warnings), or FAILED."""
    if not passed(checks):
        return "FAILED"
    warned = sum(c.status == "WARN" for c in checks)
    return "all checks passed" + (f", {warned} warning{'s' if warned > 1 else ''} (WARN above)" if warned else "")
