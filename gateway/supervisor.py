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

The per-value and per-tick rules are numba kernels (`supervisor_*`, below) over `Supervisor.kernel_state`, a
tuple of arrays made once; a compiled caller (the bus-free simulation's loop, a compiled tick) calls them on
the same arrays. A fault is latched once, in the state (supervisor_raise), by a kernel or by the Python
methods (frames, bus errors, devices, foreign senders, the lockstep clock); the wrapper makes the reason's
text from the latched code and parameters, logs it and adds it to the history when it sees the latch
counter move (`collect`).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from dataclasses import dataclass

import numpy as np

from numba import njit

from dbc.e2e import SequenceStatus, sequence_check
from dbc.fastpath import BAD_LENGTH
from exhil_lib.errors import BadValue
from exhil_lib.jit_cache import forget_unloadable_caches
from exhil_lib.machine import JOINTS

forget_unloadable_caches(__file__)     # a cache this interpreter cannot read is compiled afresh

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


# ---------------------------------------------------------------------------- the compiled state
# Supervisor.kernel_state = (scalars, per_joint, ints, noise): made once, written in place, read by the
# kernels below (and by the compiled simulation loop, exhil/running/sim.py, through them).
#   scalars    float64 [F_*]: the latched fault's time and its reason's parameters, the limits and timing
#   per_joint  float64 [J_*, joint]: the plausible range, the last value and when, since when unchanged /
#              driven, the last step, the sum of the noise ring
#   ints       int64 [I_*]: the latched fault, its joint, the latch counter, flags, the overrun streak, the
#              constants that are counts, the verdict; from I_SEEN, I_D2_I, I_D2_N three per joint; from
#              I_COUNTS the raises per fault code, from I_ORDER the order in which each code was first raised
#   noise      float64 (3, noise_window): the squared second differences, a ring per joint
(F_FAULT_TIME, F_P0, F_P1, F_P2, F_PERIOD, F_SENSOR_TIMEOUT, F_HEARTBEAT_TIMEOUT, F_MAX_SPEED, F_RATE_ALLOWANCE,
 F_FROZEN_TIME, F_FROZEN_COMMAND, F_NOISE_RMS, F_FLOOD_WINDOW, F_FLOOD_START, F_TWO) = range(15)
N_SCALARS = 15
(J_LO, J_HI, J_LAST_VALUE, J_LAST_TIME, J_UNCHANGED_SINCE, J_DRIVEN_SINCE, J_PREV_STEP, J_D2_SUM) = range(8)
N_PER_JOINT = 8
(I_FAULT, I_FAULT_JOINT, I_LATCHES, I_ALL_SEEN, I_ECU_SEEN, I_WAS_ENABLED, I_OVERRUN_STREAK, I_LAST_OVERRUNS,
 I_OVERRUN_LIMIT, I_FLOOD_FRAMES, I_FLOOD_COUNT, I_MAY_MOVE, I_VERDICT_FAULT, I_VERDICT_JOINT, I_ENABLED,
 I_CODES_RAISED) = range(16)
N_CODES = 32                               # room for every Fault code
I_SEEN, I_D2_I, I_D2_N = 16, 19, 22        # three each
I_COUNTS = 25
I_ORDER = I_COUNTS + N_CODES
N_INTS = I_ORDER + N_CODES


@njit(cache=True, nogil=True)
def supervisor_raise(state, code: int, joint: int, now: float, p0: float, p1: float, p2: float) -> bool:
    """Count a raise of fault `code`; latch it (with its time and reason's parameters p0..p2) if no fault
    is latched yet: True then (the latch counter moved on). The first fault stays latched and reported."""
    f, i = state[0], state[2]
    if i[I_COUNTS + code] == 0:
        i[I_ORDER + code] = i[I_CODES_RAISED]
        i[I_CODES_RAISED] += 1
    i[I_COUNTS + code] += 1
    if i[I_FAULT] != 0:
        return False
    i[I_FAULT] = code
    i[I_FAULT_JOINT] = joint
    f[F_FAULT_TIME] = now
    f[F_P0] = p0
    f[F_P1] = p1
    f[F_P2] = p2
    i[I_LATCHES] += 1
    return True


@njit(cache=True, nogil=True)
def supervisor_reset(state) -> None:
    """An ECU reset: the latch cleared, the noise rings, the last steps, the driven times, the overrun
    streak forgotten (a cause that persists raises its fault again at once)."""
    f, jr, i, noise = state
    i[I_FAULT] = 0
    i[I_FAULT_JOINT] = 0
    noise[:, :] = 0.0
    for k in range(3):
        jr[J_D2_SUM, k] = 0.0
        i[I_D2_N + k] = 0
        jr[J_PREV_STEP, k] = math.nan
        jr[J_DRIVEN_SINCE, k] = math.inf
    i[I_OVERRUN_STREAK] = 0


@njit(cache=True, nogil=True)
def supervisor_position_counter_ok(state, idx: int, status: int, counter: int, now: float) -> bool:
    """False (and the fault) for a repeated or jumped counter of sensor idx's position frame."""
    if status == REPEATED:
        supervisor_raise(state, E2E_REPEATED, idx + 1, now, float(counter), math.nan, math.nan)
        return False
    if status == WRONG_SEQUENCE:
        supervisor_raise(state, E2E_SEQUENCE, idx + 1, now, float(counter), math.nan, math.nan)
        return False
    return True


@njit(cache=True, nogil=True)
def supervisor_on_position_value(state, idx: int, position: float, sensor_status: int, now: float) -> None:
    """Sensor idx's new position (m) at `now` (supervisor_position_value)."""
    supervisor_position_value(state, idx, position, sensor_status, now)


@njit(cache=True, nogil=True)
def supervisor_position_value(state, idx: int, position: float, sensor_status: int, now: float) -> int:
    """Sensor idx's new position (m) at `now`: its sensor's status (2 and above is a fault), the position
    within the stroke (NaN is not), a step no cylinder can make in the time since the last value, the RMS
    of the second difference over the last noise_window values (noise, not motion); when it last changed.
    supervisor_on_position_value that returns the latch counter (the wrapper's cheap test for a fault to
    report)."""
    f, jr, i, noise = state
    if i[I_ALL_SEEN] == 0:
        i[I_SEEN + idx] = 1
        i[I_ALL_SEEN] = 1 if i[I_SEEN] != 0 and i[I_SEEN + 1] != 0 and i[I_SEEN + 2] != 0 else 0
    joint = idx + 1
    if sensor_status >= 2:
        supervisor_raise(state, SENSOR_STATUS, joint, now, float(sensor_status), math.nan, math.nan)
    if not jr[J_LO, idx] <= position <= jr[J_HI, idx]:          # NaN too
        supervisor_raise(state, OUT_OF_RANGE, joint, now, position, math.nan, math.nan)
    last = jr[J_LAST_VALUE, idx]
    if math.isfinite(last):
        dt = now - jr[J_LAST_TIME, idx]
        if dt < f[F_PERIOD]:
            dt = f[F_PERIOD]
        d = position - last
        step = abs(d)
        if step > f[F_MAX_SPEED] * dt + f[F_RATE_ALLOWANCE]:
            supervisor_raise(state, IMPLAUSIBLE_RATE, joint, now, step, dt, math.nan)
        if position != last:
            jr[J_UNCHANGED_SINCE, idx] = now
        prev = jr[J_PREV_STEP, idx]
        if math.isfinite(prev):
            # the RMS of the second difference over the last noise_window samples (a ring per joint)
            # the exponent 2.0 read from the state, so that this is libm's pow as Python's `** 2`: numba
            # makes a constant 2 into (d - prev) * (d - prev), which differs from pow in the last bit for
            # about 0.1 % of values (measured), and the check must be the one the Python rule was
            d2 = (d - prev) ** f[F_TWO]
            k = i[I_D2_I + idx]
            jr[J_D2_SUM, idx] += d2 - noise[idx, k]
            noise[idx, k] = d2
            n = noise.shape[1]
            i[I_D2_I + idx] = k + 1 if k + 1 < n else 0
            if i[I_D2_N + idx] < n:
                i[I_D2_N + idx] += 1
            else:
                rms = math.sqrt(max(jr[J_D2_SUM, idx], 0.0) / n)
                if rms > f[F_NOISE_RMS]:
                    supervisor_raise(state, SENSOR_NOISE, joint, now, rms, math.nan, math.nan)
        jr[J_PREV_STEP, idx] = d
    else:
        jr[J_UNCHANGED_SINCE, idx] = now
    jr[J_LAST_VALUE, idx] = position
    jr[J_LAST_TIME, idx] = now
    return i[I_LATCHES]


@njit(cache=True, nogil=True)
def supervisor_position_frame(state, seq_state, idx: int, has_counter: bool, counter: int, position: float,
                              sensor_status: int, now: float) -> int:
    """One position frame that passed its CRC, as gateway/inputs.py reads it, in one call: its counter
    checked (dbc/e2e.py sequence_check, then supervisor_position_counter_ok), then the value. Returns
    2 * the latch counter + 1 if the value is taken (its counter is good or absent), + 0 if not."""
    if has_counter:
        status = sequence_check(seq_state, counter, now)
        if not supervisor_position_counter_ok(state, idx, status, counter, now):
            return 2 * state[2][I_LATCHES]
    return 2 * supervisor_position_value(state, idx, position, sensor_status, now) + 1


@njit(cache=True, nogil=True)
def _evaluate(state, now: float, positions, position_time, ecu_age: float, ecu_enabled: bool, estop: bool,
              last_command, has_command: bool, overruns: int) -> int:
    f, jr, i, noise = state
    if i[I_ALL_SEEN] != 0:
        limit = f[F_SENSOR_TIMEOUT] + 1e-9
        for k in range(3):
            age = now - position_time[k]
            if age > limit:
                supervisor_raise(state, SENSOR_TIMEOUT, k + 1, now, age, math.nan, math.nan)
    if has_command:
        frozen_time = f[F_FROZEN_TIME]
        for k in range(3):
            c = last_command[k]
            if abs(c) >= f[F_FROZEN_COMMAND]:
                if jr[J_DRIVEN_SINCE, k] > now:
                    jr[J_DRIVEN_SINCE, k] = now
                if now - jr[J_DRIVEN_SINCE, k] >= frozen_time and now - jr[J_UNCHANGED_SINCE, k] >= frozen_time:
                    supervisor_raise(state, FROZEN_SENSOR, k + 1, now, now - jr[J_UNCHANGED_SINCE, k], c, math.nan)
            else:
                jr[J_DRIVEN_SINCE, k] = math.inf
    if overruns > i[I_LAST_OVERRUNS]:
        i[I_OVERRUN_STREAK] += overruns - i[I_LAST_OVERRUNS]
        if i[I_OVERRUN_STREAK] >= i[I_OVERRUN_LIMIT]:
            supervisor_raise(state, OVERRUN_STREAK, 0, now, float(i[I_OVERRUN_STREAK]), math.nan, math.nan)
    else:
        i[I_OVERRUN_STREAK] = 0
    i[I_LAST_OVERRUNS] = overruns
    ecu_fresh = ecu_age <= f[F_HEARTBEAT_TIMEOUT]
    if estop:
        supervisor_raise(state, ESTOP, 0, now, math.nan, math.nan, math.nan)
    elif i[I_WAS_ENABLED] != 0 and not ecu_fresh:
        supervisor_raise(state, ECU_HEARTBEAT_LOST, 0, now, ecu_age, math.nan, math.nan)
    ecu_ok = ecu_enabled and ecu_fresh and not estop
    data_ok = i[I_ALL_SEEN] != 0 and math.isfinite(positions[0] + positions[1] + positions[2])
    i[I_WAS_ENABLED] = ecu_ok
    may_move = ecu_ok and data_ok and i[I_FAULT] == 0
    i[I_MAY_MOVE] = may_move
    i[I_VERDICT_FAULT] = i[I_FAULT]
    i[I_VERDICT_JOINT] = i[I_FAULT_JOINT]
    i[I_ENABLED] = ecu_ok
    return 4 * i[I_LATCHES] + (2 if ecu_ok else 0) + (1 if may_move else 0)


@njit(cache=True, nogil=True)
def supervisor_evaluate(state, now: float, positions, position_time, ecu_age: float, ecu_enabled: bool,
                        estop: bool, last_command, overruns: int) -> None:
    """The tick's checks at `now`: each position no older than sensor_timeout (once all were seen); a
    position unchanged for frozen_time while its valve is driven at |command| >= frozen_command; a
    streak of overrun_streak loop overruns (`overruns`: the node's count so far); an E-stop; the ECU's
    heartbeat older than heartbeat_timeout after it enabled. The verdict (may_move, fault, joint,
    enabled) is written into the state: read it with supervisor_may_move / _fault_code / _enabled."""
    _evaluate(state, now, positions, position_time, ecu_age, ecu_enabled, estop, last_command, True, overruns)


@njit(cache=True, nogil=True)
def supervisor_nonfinite_output(state, now: float) -> None:
    """The controller's output is not finite (NaN, inf): a fault."""
    supervisor_raise(state, NONFINITE_OUTPUT, 0, now, math.nan, math.nan, math.nan)


@njit(cache=True, nogil=True)
def supervisor_may_move(state) -> bool:
    return state[2][I_MAY_MOVE] != 0


@njit(cache=True, nogil=True)
def supervisor_fault_code(state) -> int:
    """The latched fault's code (0: none) as the last evaluation saw it."""
    return state[2][I_VERDICT_FAULT]


@njit(cache=True, nogil=True)
def supervisor_enabled(state) -> bool:
    return state[2][I_ENABLED] != 0


@njit(cache=True, nogil=True)
def supervisor_all_seen(state) -> bool:
    return state[2][I_ALL_SEEN] != 0


# the codes as plain ints, for the kernels (numba reads module globals as constants)
E2E_REPEATED, E2E_SEQUENCE = int(Fault.E2E_REPEATED), int(Fault.E2E_SEQUENCE)
SENSOR_STATUS, OUT_OF_RANGE, IMPLAUSIBLE_RATE = int(Fault.SENSOR_STATUS), int(Fault.OUT_OF_RANGE), int(Fault.IMPLAUSIBLE_RATE)
SENSOR_NOISE, SENSOR_TIMEOUT, FROZEN_SENSOR = int(Fault.SENSOR_NOISE), int(Fault.SENSOR_TIMEOUT), int(Fault.FROZEN_SENSOR)
OVERRUN_STREAK, ESTOP, ECU_HEARTBEAT_LOST = int(Fault.OVERRUN_STREAK), int(Fault.ESTOP), int(Fault.ECU_HEARTBEAT_LOST)
NONFINITE_OUTPUT = int(Fault.NONFINITE_OUTPUT)
REPEATED, WRONG_SEQUENCE = int(SequenceStatus.REPEATED), int(SequenceStatus.WRONG_SEQUENCE)
_FAULTS = tuple(Fault(c) if c in Fault._value2member_map_ else None for c in range(N_CODES))
assert max(Fault) < N_CODES


class Supervisor:
    """The checks' state lives in `kernel_state` (above); the methods below are what the nodes call: the
    compiled rules, and around them what numba cannot do (the reason's text, the log line, the history).
    The faults found in Python (a frame's length or CRC, the ECU's frame, bus errors, a foreign sender,
    the CANopen devices, the lockstep clock) latch through the same state (supervisor_raise)."""

    def __init__(self, timing, strokes: np.ndarray, limits: Limits | None = None, *, latch: bool = True):
        self.timing = timing
        self.strokes = np.asarray(strokes, dtype=float)
        self.limits = lim = limits or Limits()
        self.latch = latch
        self.history: list[tuple[float, str, int, str]] = []
        f = np.zeros(N_SCALARS)
        f[F_FAULT_TIME] = f[F_P0] = f[F_P1] = f[F_P2] = math.nan
        f[F_PERIOD], f[F_SENSOR_TIMEOUT], f[F_HEARTBEAT_TIMEOUT] = timing.period, timing.sensor_timeout, timing.heartbeat_timeout
        f[F_MAX_SPEED], f[F_RATE_ALLOWANCE], f[F_NOISE_RMS] = lim.max_speed, lim.rate_allowance, lim.noise_rms
        f[F_FROZEN_TIME], f[F_FROZEN_COMMAND] = lim.frozen_time, lim.frozen_command
        f[F_FLOOD_WINDOW], f[F_FLOOD_START], f[F_TWO] = lim.flood_window, -math.inf, 2.0
        jr = np.zeros((N_PER_JOINT, 3))
        # the plausible range of each position, decided once
        jr[J_LO] = [-lim.range_margin for _ in self.strokes]
        jr[J_HI] = [float(stroke) + lim.range_margin for stroke in self.strokes]
        jr[J_LAST_VALUE], jr[J_PREV_STEP] = math.nan, math.nan
        jr[J_LAST_TIME], jr[J_UNCHANGED_SINCE], jr[J_DRIVEN_SINCE] = -math.inf, -math.inf, math.inf
        i = np.zeros(N_INTS, dtype=np.int64)
        i[I_OVERRUN_LIMIT], i[I_FLOOD_FRAMES] = timing.overrun_streak, lim.flood_frames
        self.kernel_state = (f, jr, i, np.zeros((3, lim.noise_window)))
        self._f, self._i = f, i
        self.latches_seen = 0            # the latch counter when the reason of the latched fault was made
        self._reason = ""
        self._verdict_stale = False       # a reset since the last evaluation
        self._verdict_latches = 0         # the latch counter when the verdict's fault was last filled in
        self._pending: list[tuple[Fault, int, str]] = []
        self._positions, self._position_time = np.full(3, math.nan), np.full(3, -math.inf)
        self._no_command = np.zeros(3)
        self._verdict = Verdict(False, Fault.NONE, 0, "", False)
        self._warm_up()

    def _warm_up(self) -> None:
        """numba loads the kernels from its cache (or compiles them) at their first call: make that call
        here, on copies of the state, with the argument types the node passes, so that it is not the first
        tick's (a deadline missed in real time)."""
        from dbc.e2e import SequenceChecker
        s = tuple(a.copy() for a in self.kernel_state)
        seq = SequenceChecker(resync_after=1.0)
        supervisor_position_frame(s, seq.kernel_state, 0, True, 1, 0.0, 0, 0.0)
        supervisor_on_position_value(s, 0, 0.0, 0, 0.0)
        supervisor_position_value(s, 0, 0.0, 0, 0.0)
        supervisor_position_counter_ok(s, 0, 1, 1, 0.0)
        a = np.zeros(3)
        _evaluate(s, 0.0, a, a, 0.0, False, False, a, True, 0)
        supervisor_evaluate(s, 0.0, a, a, 0.0, False, False, a, 0)
        supervisor_raise(s, 1, 0, 0.0, 0.0, 0.0, 0.0)
        supervisor_reset(s)
        supervisor_nonfinite_output(s, 0.0)

    # ---------------------------------------------------------------- reporting
    @property
    def fault(self) -> Fault:
        self.collect()
        return _FAULTS[self._i[I_FAULT]]

    @property
    def fault_code(self) -> int:
        return int(self._i[I_FAULT])

    @property
    def fault_joint(self) -> int:
        return int(self._i[I_FAULT_JOINT])

    @property
    def fault_reason(self) -> str:
        self.collect()
        return self._reason if self._i[I_FAULT] else ""

    @property
    def fault_time(self) -> float:
        return float(self._f[F_FAULT_TIME])

    @property
    def counts(self) -> dict[str, int]:
        """How often each fault was raised (latched or not), in the order they were first raised."""
        i = self._i
        raised = np.flatnonzero(i[I_COUNTS:I_ORDER])
        if not raised.size:
            return {}
        return {_FAULTS[c].name: int(i[I_COUNTS + c]) for c in sorted(raised.tolist(), key=lambda c: i[I_ORDER + c])}

    def collect(self) -> None:
        """A fault latched by a kernel since the last look: its reason's text from its code and parameters,
        the log line and the history entry (what _raise does for a fault found in Python)."""
        i = self._i
        if i[I_LATCHES] == self.latches_seen:
            return
        self.latches_seen = int(i[I_LATCHES])
        code = int(i[I_FAULT])
        if code:
            f = self._f
            self._report(_FAULTS[code], int(i[I_FAULT_JOINT]), self._reason_of(code, int(i[I_FAULT_JOINT]), f[F_P0],
                                                                          f[F_P1]), float(f[F_FAULT_TIME]))

    def _reason_of(self, code: int, joint: int, p0: float, p1: float) -> str:
        """The text of a fault a kernel raised, from its parameters."""
        name = JOINTS[joint - 1] if joint else "machine"
        if code == SENSOR_STATUS:
            return f"{name} sensor reports status {int(p0)}"
        if code == OUT_OF_RANGE:
            return f"{name} position {p0 * 1000:.2f} mm outside 0..{self.strokes[joint - 1] * 1000:.0f} mm"
        if code == IMPLAUSIBLE_RATE:
            return f"{name} position jumped {p0 * 1000:.2f} mm in {p1 * 1000:.1f} ms"
        if code == SENSOR_NOISE:
            lim = self.limits
            return (f"{name} position noise: second difference {p0 * 1000:.3f} mm RMS over "
                    f"{lim.noise_window} samples (limit {lim.noise_rms * 1000:.3f} mm)")
        if code == E2E_REPEATED:
            return f"{name} position: counter {int(p0)} repeated"
        if code == E2E_SEQUENCE:
            return f"{name} position: counter jumped to {int(p0)}"
        if code == SENSOR_TIMEOUT:
            return (f"{name} position is {p0 * 1000:.1f} ms old (limit {self.timing.sensor_timeout * 1000:.1f} ms)"
                    if math.isfinite(p0) else f"{name} position never received")
        if code == FROZEN_SENSOR:
            return f"{name} position unchanged for {p0 * 1000:.0f} ms while its valve is driven at {p1:+.2f}"
        if code == OVERRUN_STREAK:
            return f"{int(p0)} loop overruns in a row"
        if code == ESTOP:
            return "E-stop from the ECU"
        if code == ECU_HEARTBEAT_LOST:
            return f"ECU heartbeat is {p0 * 1000:.0f} ms old (limit {self.timing.heartbeat_timeout * 1000:.0f} ms)"
        if code == NONFINITE_OUTPUT:
            return "controller output is not finite"
        return _FAULTS[code].name

    def _report(self, fault: Fault, joint: int, reason: str, now: float) -> None:
        self._reason = reason
        self.history.append((now, fault.name, joint, reason))
        where = JOINTS[joint - 1] if joint else "machine"
        log.warning("FAULT %s (%s) at t=%.3f s: %s -> valves to neutral, latched until ECU reset",
                    fault.name, where, now, reason)

    def _raise(self, fault: Fault, joint: int, reason: str, now: float) -> None:
        """A fault found in Python: counted and latched as the kernels do (supervisor_raise)."""
        self.collect()
        if supervisor_raise(self.kernel_state, int(fault), int(joint), float(now), math.nan, math.nan, math.nan):
            self.latches_seen = int(self._i[I_LATCHES])
            self._report(fault, joint, reason, now)

    def reset(self, now: float) -> None:
        """An ECU reset: clear the latched fault (it comes back at once if its cause persists)."""
        fault = self.fault
        if fault is not Fault.NONE:
            log.info("fault %s cleared by ECU reset at t=%.3f s", fault.name, now)
        supervisor_reset(self.kernel_state)
        self._reason = ""
        self._verdict_stale = True

    @property
    def all_positions_seen(self) -> bool:
        return bool(self._i[I_ALL_SEEN])

    def state_name(self, driving: bool) -> str:
        """FAULT, ACTIVE or STANDBY (the node adds INIT: it has not heard the ECU yet)."""
        if self._i[I_FAULT]:
            return "FAULT"
        return "ACTIVE" if driving else "STANDBY"

    def history_summary(self) -> dict:
        return {"latched": self.fault.name, "joint": self.fault_joint, "reason": self.fault_reason,
                "events": [{"t": t, "fault": f, "joint": j, "reason": r} for t, f, j, r in self.history],
                "counts": self.counts}

    # ---------------------------------------------------------------- per frame
    def bad_position_frame(self, idx: int, result: int, frame_id: int, now: float) -> None:
        """A position frame of the wrong length (BAD_LENGTH) or failing its CRC (BAD_CRC)."""
        joint, name = idx + 1, JOINTS[idx]
        if result == BAD_LENGTH:
            self._raise(Fault.BAD_DLC, joint, f"{name} position frame 0x{frame_id:X}: wrong length", now)
        else:
            self._raise(Fault.E2E_CRC, joint, f"{name} position frame 0x{frame_id:X}: CRC mismatch", now)

    def position_counter_ok(self, idx: int, status: SequenceStatus, counter: int, now: float) -> bool:
        """False (and the fault) for a repeated or jumped counter (supervisor_position_counter_ok)."""
        ok = supervisor_position_counter_ok(self.kernel_state, idx, int(status), int(counter), float(now))
        if not ok:
            self.collect()
        return ok

    def on_position_value(self, idx: int, position: float, sensor_status, now: float) -> None:
        """Sensor idx's new value (supervisor_on_position_value)."""
        if supervisor_position_value(self.kernel_state, idx, float(position), int(sensor_status), float(now)) \
                != self.latches_seen:
            self.collect()

    def position_frame(self, seq_state, idx: int, counter, position: float, sensor_status: int, now: float) -> bool:
        """A position frame that passed its CRC (gateway/inputs.py): its counter (None: the frame has none)
        checked with the E2E check whose state is seq_state, then the value; False: the value is not taken."""
        r = supervisor_position_frame(self.kernel_state, seq_state, idx, counter is not None,
                                      0 if counter is None else counter, position, sensor_status, now)
        if r >> 1 != self.latches_seen:
            self.collect()
        return r & 1 == 1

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
        self._i[I_ECU_SEEN] = 1
        return True

    def on_foreign_frame(self, msg, now: float) -> None:
        """A frame the contract does not know, or an error frame from the controller."""
        if msg is not None and not msg.is_error_frame:
            lim, f, i = self.limits, self._f, self._i
            if now - f[F_FLOOD_START] > lim.flood_window:
                f[F_FLOOD_START], i[I_FLOOD_COUNT] = now, 0
            i[I_FLOOD_COUNT] += 1
            if i[I_FLOOD_COUNT] > lim.flood_frames:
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
        supervisor_nonfinite_output(self.kernel_state, float(now))
        self.collect()

    # ---------------------------------------------------------------- per tick
    def raise_pending(self, now: float) -> None:
        """The faults found off the tick (a send that failed: bus_error) latched, at the tick's `now`, before
        its checks (evaluate does this first; a compiled tick's caller calls it)."""
        if self._pending:
            for fault, joint, reason in self._pending:
                self._raise(fault, joint, reason, now)
            self._pending.clear()

    def evaluate(self, now: float, positions, position_time, *, ecu_age: float,
                 ecu_enabled: bool, estop: bool, last_command: np.ndarray | None = None,
                 overruns: int = 0) -> Verdict:
        """ecu_enabled: the ECU's last status says AUTO with the enable set; ecu_age: how old it is
        (supervisor_evaluate; last_command None: the frozen-sensor check is skipped this tick)."""
        if self._pending:
            self.raise_pending(now)
        if positions.__class__ is not np.ndarray:          # the Measurements' lists
            p = self._positions
            p[0], p[1], p[2] = positions
            positions = p
        if position_time.__class__ is not np.ndarray:
            p = self._position_time
            p[0], p[1], p[2] = position_time
            position_time = p
        has_command = last_command is not None
        if has_command and last_command.__class__ is not np.ndarray:
            last_command = np.asarray(last_command, dtype=float)
        r = _evaluate(self.kernel_state, float(now), positions, position_time, float(ecu_age), bool(ecu_enabled),
                      bool(estop), last_command if has_command else self._no_command, has_command, overruns)
        # one verdict object, filled in each tick (no allocation in the loop): read it before the next
        v = self._verdict
        if r >> 2 != self._verdict_latches or self._verdict_stale:
            self._refresh_verdict_fault(v)
        v.may_move = r & 1 == 1
        v.enabled = r & 2 == 2
        return v

    def current_verdict(self) -> Verdict:
        """The verdict a compiled caller's supervisor_evaluate wrote into the state (a loop that calls the
        kernels itself, exhil/running/sim.py, or the node's compiled tick): the same object evaluate()
        returns, filled from the state, with a fault latched meanwhile collected (its text, log, history)."""
        i, v = self._i, self._verdict
        if i[I_LATCHES] != self._verdict_latches or self._verdict_stale:
            self._refresh_verdict_fault(v)
        v.may_move = i[I_MAY_MOVE] != 0
        v.enabled = i[I_ENABLED] != 0
        return v

    def _refresh_verdict_fault(self, v: Verdict) -> None:
        self.collect()
        i = self._i
        self._verdict_latches, self._verdict_stale = int(i[I_LATCHES]), False
        v.fault, v.joint, v.reason = _FAULTS[i[I_FAULT]], int(i[I_FAULT_JOINT]), self.fault_reason
