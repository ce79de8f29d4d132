"""The gateway's safety supervisor: every check that decides whether the valves may move, in one place.

Each fault has a code (the gateway.fault value table of the DBC), a reaction (valves to neutral with
the valve enable off, controller reset by the node when driving resumes, so nothing winds up), a latched
state cleared only by an ECU reset (the ECU's reset sequence changes), and a report (gateway status frame and one log
line that says what and why).

Checks:
- per frame (at reception): DLC, CRC, counter repeated or jumped (E2E), sensor status field;
- per value: position outside the stroke, a step no cylinder can make in the time between frames;
- per tick: a position older than `sensor_timeout`; a position frozen while its valve is driven;
  the ECU heartbeat lost, an E-stop; a non-finite controller output; a streak of loop overruns;
  bus errors and bus-off (error frames, failed sends); a frame on one of the gateway's own transmit
  identifiers that it did not send (another sender: a second gateway, a forger).
The node asks `evaluate()` once a tick and drives only if the verdict says so.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from dataclasses import dataclass

import numpy as np

from dbc.e2e import SequenceStatus
from dbc.fastpath import BAD_LENGTH
from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS

log = logging.getLogger("exhil.gateway.supervisor")


class Fault(enum.IntEnum):
    """Gateway fault codes: the value table of role gateway.fault in dbc/excavator.dbc."""

    NONE = 0
    SENSOR_TIMEOUT = 1
    E2E_CRC = 2
    E2E_SEQUENCE = 3
    E2E_REPEATED = 4
    BAD_DLC = 5
    OUT_OF_RANGE = 6
    IMPLAUSIBLE_RATE = 7
    FROZEN_SENSOR = 8
    SENSOR_STATUS = 9
    NONFINITE_OUTPUT = 10
    OVERRUN_STREAK = 11
    BUS_ERROR = 12
    BUS_OFF = 13
    ECU_HEARTBEAT_LOST = 14
    ESTOP = 15
    SENSOR_NOISE = 16
    BUS_FLOOD = 17
    LOCKSTEP_CLOCK = 18          # lockstep: the plant's tick frame corrupt, repeated or implausible
    # CANopen machines (gateway/device_supervision.py, gateway/canopen_master.py)
    CANOPEN_HEARTBEAT_LOST = 19      # a device's heartbeat older than the consumer time
    CANOPEN_EMCY = 20                # a device sent an EMCY with a non-zero error code
    CANOPEN_NMT_STATE = 21           # a device left OPERATIONAL (pre-operational, stopped, boot-up)
    CANOPEN_VALVE_NOT_ACTIVE = 22    # a CiA 408 valve's status word left DEVICE_MODE_ACTIVE
    CANOPEN_SDO_ABORT = 23           # bring-up: a device aborted an SDO transfer of its configuration
    CANOPEN_IDENTITY = 24            # bring-up: a device's identity (1018h) is not its EDS's
    CANOPEN_NODE_MISSING = 25        # bring-up: a device the profile names does not answer
    FOREIGN_SENDER = 26              # a frame on one of the gateway's own transmit identifiers it did not send


@dataclass
class Verdict:
    may_move: bool    # the valves may move: the ECU enables them, the data is good, no fault
    fault: Fault
    joint: int        # 0 none, 1 boom, 2 arm, 3 bucket
    reason: str
    enabled: bool = False   # the ECU's last status is fresh and says AUTO with the enable, no E-stop


@dataclass(frozen=True)
class Limits:
    """Plausibility limits (SI): the defaults, and a profile's [supervision] table over them
    (`Limits.from_profile`). A cylinder of the paper's machine moves at most ~0.3 m/s on the pump's flow."""

    range_margin: float = 0.005          # m beyond the stroke ends still plausible (sensor tolerance)
    max_speed: float = 1.0               # m/s: a faster apparent motion is a spike or a broken sensor
    rate_allowance: float = 0.0002       # m added to the rate limit (quantisation, sampling jitter)
    frozen_time: float = 0.25            # s with the valve driven and the position bit-for-bit constant
    frozen_command: float = 0.15         # |command| above which the cylinder must be seen moving
    noise_rms: float = 2.5e-4            # m: RMS of the position's second difference that is noise, not
                                         # motion (a cylinder would need 250 m/s^2: 0.1 mm noise is caught)
    noise_window: int = 20               # samples in that RMS
    flood_frames: int = 30               # unknown frames within flood_window that are a flood
    flood_window: float = 0.01           # s

    @classmethod
    def from_profile(cls, profile) -> "Limits":
        """The profile's [supervision] values over the defaults; a key that is no limit, or a value
        that is no positive number, is the profile's mistake, said in one line."""
        table = getattr(profile, "supervision", None) or {}
        known = {f.name: f.type for f in dataclasses.fields(cls)}
        values = {}
        for key, value in table.items():
            if key not in known:
                raise BadValue(f"profile {profile.name}: [supervision] {key!r} is not a supervisor limit; "
                               f"known: {', '.join(known)}")
            kind = int if known[key] in (int, "int") else float
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
                    or (kind is int and value != int(value)):
                raise BadValue(f"profile {profile.name}: [supervision] {key} = {value!r}: a positive "
                               f"{'integer' if kind is int else 'number'}")
            values[key] = kind(value)
        return cls(**values)


class Supervisor:
    def __init__(self, timing, strokes: np.ndarray, limits: Limits | None = None, *, latch: bool = True):
        self.timing = timing
        self.strokes = np.asarray(strokes, dtype=float)
        self.limits = limits or Limits()
        self.latch = latch
        self.fault = Fault.NONE
        self.fault_joint = 0
        self.fault_reason = ""
        self.fault_time = math.nan
        self.history: list[tuple[float, str, int, str]] = []
        self.counts: dict[str, int] = {}
        # plain lists: a few scalars per joint are cheaper than numpy in a 1 kHz loop
        self._seen_positions = [False, False, False]
        self._all_seen = False
        self._last_value = [math.nan] * 3
        self._last_value_time = [-math.inf] * 3
        self._unchanged_since = [-math.inf] * 3    # since when each position has not changed
        self._driven_since = [math.inf] * 3        # since when each valve is driven hard
        self._ecu_seen = False
        self._was_enabled = False
        self._overrun_streak = 0
        self._last_overruns = 0
        self._pending: list[tuple[Fault, int, str]] = []
        n = self.limits.noise_window
        self._d2 = [[0.0] * n for _ in range(3)]        # squared second differences, ring per joint
        self._d2_sum = [0.0, 0.0, 0.0]
        self._d2_i = [0, 0, 0]
        self._d2_n = [0, 0, 0]
        self._prev_step = [math.nan] * 3
        self._flood_start = -math.inf
        self._flood_count = 0
        # decided once: the plausible range of each position, the noise window, the verdict returned
        lim = self.limits
        self._range = [(-lim.range_margin, float(stroke) + lim.range_margin) for stroke in self.strokes]
        self._verdict = Verdict(False, Fault.NONE, 0, "", False)

    # ---------------------------------------------------------------- reporting
    @property
    def fault_code(self) -> int:
        return int(self.fault)

    def _raise(self, fault: Fault, joint: int, reason: str, now: float) -> None:
        self.counts[fault.name] = self.counts.get(fault.name, 0) + 1
        if self.fault is not Fault.NONE:
            return                      # the first fault stays latched and reported
        self.fault, self.fault_joint, self.fault_reason, self.fault_time = fault, joint, reason, now
        self.history.append((now, fault.name, joint, reason))
        where = JOINTS[joint - 1] if joint else "machine"
        log.warning("FAULT %s (%s) at t=%.3f s: %s -> valves to neutral, latched until ECU reset",
                    fault.name, where, now, reason)

    def reset(self, now: float) -> None:
        """An ECU reset: clear the latched fault (it comes back at once if its cause persists)."""
        if self.fault is not Fault.NONE:
            log.info("fault %s cleared by ECU reset at t=%.3f s", self.fault.name, now)
        self.fault, self.fault_joint, self.fault_reason = Fault.NONE, 0, ""
        self._d2 = [[0.0] * len(r) for r in self._d2]
        self._d2_sum = [0.0, 0.0, 0.0]
        self._d2_n = [0, 0, 0]
        self._prev_step = [math.nan] * 3
        self._driven_since = [math.inf] * 3
        self._overrun_streak = 0

    @property
    def all_positions_seen(self) -> bool:
        return self._all_seen

    def state_name(self, driving: bool) -> str:
        """FAULT, ACTIVE or STANDBY (the node adds INIT: it has not heard the ECU yet)."""
        if self.fault is not Fault.NONE:
            return "FAULT"
        return "ACTIVE" if driving else "STANDBY"

    def history_summary(self) -> dict:
        return {"latched": self.fault.name, "joint": self.fault_joint, "reason": self.fault_reason,
                "events": [{"t": t, "fault": f, "joint": j, "reason": r} for t, f, j, r in self.history],
                "counts": dict(self.counts)}

    # ---------------------------------------------------------------- per frame
    def bad_position_frame(self, idx: int, result: int, frame_id: int, now: float) -> None:
        """A position frame of the wrong length (BAD_LENGTH) or failing its CRC (BAD_CRC)."""
        joint, name = idx + 1, JOINTS[idx]
        if result == BAD_LENGTH:
            self._raise(Fault.BAD_DLC, joint, f"{name} position frame 0x{frame_id:X}: wrong length", now)
        else:
            self._raise(Fault.E2E_CRC, joint, f"{name} position frame 0x{frame_id:X}: CRC mismatch", now)

    def position_counter_ok(self, idx: int, status: SequenceStatus, counter: int, now: float) -> bool:
        """False (and the fault) for a repeated or jumped counter."""
        if status is SequenceStatus.REPEATED:
            self._raise(Fault.E2E_REPEATED, idx + 1, f"{JOINTS[idx]} position: counter {counter} repeated", now)
            return False
        if status is SequenceStatus.WRONG_SEQUENCE:
            self._raise(Fault.E2E_SEQUENCE, idx + 1, f"{JOINTS[idx]} position: counter jumped to {counter}", now)
            return False
        return True

    def on_position_value(self, idx: int, position: float, sensor_status, now: float) -> None:
        lim = self.limits
        if not self._all_seen:
            self._seen_positions[idx] = True
            self._all_seen = all(self._seen_positions)
        if sensor_status >= 2:
            self._raise(Fault.SENSOR_STATUS, idx + 1, f"{JOINTS[idx]} sensor reports status {int(sensor_status)}", now)
        lo, hi = self._range[idx]
        if not lo <= position <= hi:                        # NaN too
            self._raise(Fault.OUT_OF_RANGE, idx + 1, f"{JOINTS[idx]} position {position * 1000:.2f} mm outside "
                        f"0..{self.strokes[idx] * 1000:.0f} mm", now)
        last = self._last_value[idx]
        if math.isfinite(last):
            dt = now - self._last_value_time[idx]
            if dt < self.timing.period:
                dt = self.timing.period
            d = position - last
            step = abs(d)
            if step > lim.max_speed * dt + lim.rate_allowance:
                self._raise(Fault.IMPLAUSIBLE_RATE, idx + 1,
                            f"{JOINTS[idx]} position jumped {step * 1000:.2f} mm in {dt * 1000:.1f} ms", now)
            if position != last:
                self._unchanged_since[idx] = now
            prev = self._prev_step[idx]
            if math.isfinite(prev):
                # the RMS of the second difference over the last noise_window samples (a ring per joint)
                d2 = (d - prev) ** 2
                ring = self._d2[idx]
                k = self._d2_i[idx]
                self._d2_sum[idx] += d2 - ring[k]
                ring[k] = d2
                n = len(ring)
                self._d2_i[idx] = k + 1 if k + 1 < n else 0
                if self._d2_n[idx] < n:
                    self._d2_n[idx] += 1
                else:
                    rms = math.sqrt(max(self._d2_sum[idx], 0.0) / n)
                    if rms > lim.noise_rms:
                        self._raise(Fault.SENSOR_NOISE, idx + 1,
                                    f"{JOINTS[idx]} position noise: second difference {rms * 1000:.3f} mm RMS over "
                                    f"{n} samples (limit {lim.noise_rms * 1000:.3f} mm)", now)
            self._prev_step[idx] = d
        else:
            self._unchanged_since[idx] = now
        self._last_value[idx] = position
        self._last_value_time[idx] = now

    def on_ecu(self, frame, status: SequenceStatus, now: float) -> bool:
        if not frame.valid:
            what = "wrong length" if not frame.length_ok else "CRC mismatch"
            self._raise(Fault.BAD_DLC if not frame.length_ok else Fault.E2E_CRC, 0, f"ECU status frame: {what}", now)
            return False
        if status is SequenceStatus.REPEATED:
            self._raise(Fault.E2E_REPEATED, 0, f"ECU status: counter {frame.counter} repeated", now)
            return False
        if status is SequenceStatus.WRONG_SEQUENCE:
            self._raise(Fault.E2E_SEQUENCE, 0, f"ECU status: counter jumped to {frame.counter}", now)
            return False
        self._ecu_seen = True
        return True

    def on_foreign_frame(self, msg, now: float) -> None:
        """A frame the contract does not know, or an error frame from the controller."""
        if msg is not None and not msg.is_error_frame:
            lim = self.limits
            if now - self._flood_start > lim.flood_window:
                self._flood_start, self._flood_count = now, 0
            self._flood_count += 1
            if self._flood_count > lim.flood_frames:
                self._raise(Fault.BUS_FLOOD, 0, f"more than {lim.flood_frames} unknown frames in "
                            f"{lim.flood_window * 1000:.0f} ms (last ID 0x{msg.arbitration_id:X})", now)
            return
        if msg is not None and msg.is_error_frame:
            # SocketCAN error frames: bit 6 of the error class (CAN_ERR_BUSOFF = 0x40) is bus-off
            if msg.arbitration_id & 0x40:
                self._raise(Fault.BUS_OFF, 0, f"CAN controller bus-off (error frame 0x{msg.arbitration_id:X})", now)
            else:
                self._raise(Fault.BUS_ERROR, 0, f"CAN error frame 0x{msg.arbitration_id:X}", now)

    def foreign_sender(self, frame_id: int, now: float) -> None:
        """A frame on one of the gateway's own transmit identifiers that it did not send: someone else
        commands its valves (or speaks for it); whose commands the valves follow is unknown."""
        self._raise(Fault.FOREIGN_SENDER, 0, f"a frame on the gateway's own identifier 0x{frame_id:X} that it did "
                    f"not send (another sender on the bus)", now)

    def bus_error(self, exc: Exception, now: float = math.nan) -> None:
        self._pending.append((Fault.BUS_ERROR, 0, f"send failed: {type(exc).__name__}: {exc}"))

    def device_fault(self, fault: Fault, joint: int, reason: str, now: float) -> None:
        """A fault found outside this class (the CANopen device supervision, gateway/device_supervision.py)."""
        self._raise(fault, joint, reason, now)

    def sim_clock(self, reason: str, now: float) -> None:
        """Lockstep: the simulated clock (role sim.tick) is corrupt or implausible; time itself is in doubt."""
        self._raise(Fault.LOCKSTEP_CLOCK, 0, reason, now)

    def nonfinite_output(self, now: float) -> None:
        self._raise(Fault.NONFINITE_OUTPUT, 0, "controller output is not finite", now)

    # ---------------------------------------------------------------- per tick
    def evaluate(self, now: float, positions: np.ndarray, position_time: np.ndarray, *, ecu_age: float,
                 ecu_enabled: bool, estop: bool, last_command: np.ndarray | None = None,
                 overruns: int = 0) -> Verdict:
        """ecu_enabled: the ECU's last status says AUTO with the enable set; ecu_age: how old it is."""
        for fault, joint, reason in self._pending:
            self._raise(fault, joint, reason, now)
        self._pending.clear()
        timing, lim = self.timing, self.limits
        if self._all_seen:
            limit = timing.sensor_timeout + 1e-9
            for i in range(3):
                age = now - position_time[i]
                if age > limit:
                    self._raise(Fault.SENSOR_TIMEOUT, i + 1,
                                f"{JOINTS[i]} position is {age * 1000:.1f} ms old (limit {timing.sensor_timeout * 1000:.1f} ms)"
                                if math.isfinite(age) else f"{JOINTS[i]} position never received", now)
        if last_command is not None:
            driven_since, unchanged = self._driven_since, self._unchanged_since
            for i in range(3):
                c = last_command[i]
                if abs(c) >= lim.frozen_command:
                    if driven_since[i] > now:
                        driven_since[i] = now
                    if now - driven_since[i] >= lim.frozen_time and now - unchanged[i] >= lim.frozen_time:
                        self._raise(Fault.FROZEN_SENSOR, i + 1,
                                    f"{JOINTS[i]} position unchanged for {(now - unchanged[i]) * 1000:.0f} ms "
                                    f"while its valve is driven at {c:+.2f}", now)
                else:
                    driven_since[i] = math.inf
        if overruns > self._last_overruns:
            self._overrun_streak += overruns - self._last_overruns
            if self._overrun_streak >= timing.overrun_streak:
                self._raise(Fault.OVERRUN_STREAK, 0, f"{self._overrun_streak} loop overruns in a row", now)
        else:
            self._overrun_streak = 0
        self._last_overruns = overruns
        ecu_fresh = ecu_age <= timing.heartbeat_timeout
        if estop:
            self._raise(Fault.ESTOP, 0, "E-stop from the ECU", now)
        elif self._was_enabled and not ecu_fresh:
            self._raise(Fault.ECU_HEARTBEAT_LOST, 0,
                        f"ECU heartbeat is {ecu_age * 1000:.0f} ms old (limit {timing.heartbeat_timeout * 1000:.0f} ms)", now)
        ecu_ok = ecu_enabled and ecu_fresh and not estop
        data_ok = self._all_seen and math.isfinite(positions[0] + positions[1] + positions[2])
        self._was_enabled = ecu_ok
        # one verdict object, filled in each tick (no allocation in the loop): read it before the next
        v = self._verdict
        v.may_move = ecu_ok and data_ok and self.fault is Fault.NONE
        v.fault, v.joint, v.reason, v.enabled = self.fault, self.fault_joint, self.fault_reason, ecu_ok
        return v
