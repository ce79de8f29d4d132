"""The "can" plant adapter (plant_server/machine_adapter.py): the bench's sensor nodes and valve nodes on
frames of the DBC (the bench and J1939 layouts).

  sensors  each position sensor sends its frame (quantised by the DBC's scale) for the state at t, before
           the plant reads the bus: nothing read at t changes that state, and a machine's sensor nodes do
           not wait for its valve nodes
  valves   each valve node holds its last good command, and goes to neutral on its own when commands
           stop for `valve_timeout`, fail the E2E check, come with the valve enable off (as CAN valves
           do), or come from two senders at once (interleaved counters)
  status   each valve's status frame at its DBC cycle time

Faults are injected on the sensor and valve side here (plant_server/faults.py); without them, the valve
command frames are read on their own route (dbc/fastpath.py). The valves' rules are numba kernels over each
valve's arrays (`valve_on_command`, `valve_spool_command`, `senders_see`); the bench's command frame of three
valves is one compiled call (`valve_command_frame`), its three valves' commands another (`valves_spool_commands`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from dbc import e2e
from dbc.codec import choice_table
from dbc.e2e import INITIAL, REPEATED, WRONG_SEQUENCE, SequenceChecker, SequenceStatus, sequence_check
from exhil_lib import array_table, roles
from exhil_lib.array_table import address_table, view_f, view_i
from exhil_lib.jit_cache import forget_stale_caches, forget_unloadable_caches
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from plant_server.machine_adapter import PlantAdapter


forget_unloadable_caches(__file__)
# numba keys each cache on its own file: the frame kernel below compiles in the E2E check and the table's views
forget_stale_caches(__file__, e2e.__file__, array_table.__file__)

# CommandSenders.kernel_state (int64): the counter of the last frame and the last of the sequence before it
# (-1: none), the score, two senders (0/1), switches, the counters' modulo
S_HEAD, S_OTHER, S_SCORE, S_TWO, S_SWITCHES, S_MODULO = range(6)
SENDERS_SWITCH, SENDERS_FLAG = 8, 24


@njit(cache=True, nogil=True)
def senders_see(s, counter) -> bool:
    """CommandSenders.see on its state array."""
    head, other, m = s[S_HEAD], s[S_OTHER], s[S_MODULO]
    if head >= 0 and counter == (head + 1) % m:
        s[S_HEAD] = counter
    elif other >= 0 and counter == (other + 1) % m:
        s[S_HEAD], s[S_OTHER] = counter, head           # the other sequence goes on: a switch
        s[S_SWITCHES] += 1
        s[S_SCORE] += SENDERS_SWITCH
    else:
        s[S_HEAD], s[S_OTHER] = counter, head           # a jump (lost frames) or a new sender
    if s[S_SCORE]:
        s[S_SCORE] -= 1
    if s[S_SCORE] >= SENDERS_FLAG:
        s[S_TWO] = 1
    elif s[S_SCORE] == 0:
        s[S_TWO] = 0
    return s[S_TWO] != 0


@njit(cache=True, nogil=True)
def senders_reset(s) -> None:
    s[S_HEAD] = s[S_OTHER] = -1
    s[S_SCORE] = 0
    s[S_TWO] = 0


def _optional(v: int) -> int | None:
    return None if v < 0 else int(v)


class CommandSenders:
    """Tells two senders on one command identifier from one: each sender's frames continue its own
    counter sequence, so frames of two interleave, and each frame continues the sequence of the frame
    before last rather than the last's. One sender's lost or reordered frame switches once or twice;
    two senders switch on most frames. `two` is set once switches come close together (a score that
    gains SWITCH a switch and loses 1 a frame passes FLAG), and clears when the score has decayed (a
    quarter second of frames at 1 kHz with no switch) or the commands went silent (`reset`). The rule is
    the kernel `senders_see` over `kernel_state` (the valves' frame kernel calls it too)."""

    SWITCH, FLAG = SENDERS_SWITCH, SENDERS_FLAG
    __slots__ = ("kernel_state",)

    def __init__(self, modulo: int = 16):
        self.kernel_state = np.array([-1, -1, 0, 0, 0, modulo], dtype=np.int64)

    modulo = property(lambda self: int(self.kernel_state[S_MODULO]))
    head = property(lambda self: _optional(self.kernel_state[S_HEAD]), doc="the counter of the last frame")
    other = property(lambda self: _optional(self.kernel_state[S_OTHER]),
                     doc="the last counter of the sequence before it")
    score = property(lambda self: int(self.kernel_state[S_SCORE]))
    two = property(lambda self: bool(self.kernel_state[S_TWO]))
    switches = property(lambda self: int(self.kernel_state[S_SWITCHES]))

    def see(self, counter: int) -> bool:
        return senders_see(self.kernel_state, int(counter))

    def reset(self) -> None:
        senders_reset(self.kernel_state)


# ValveNode.kernel_state: floats (VF_*) and ints (VI_*); its state as an index into VALVE_STATES
VF_COMMAND, VF_LAST_GOOD, VF_TIMEOUT = range(3)
VI_ENABLED, VI_E2E_ERROR, VI_TWO_SENDERS, VI_STATE, VI_NEUTRAL_EVENTS = range(5)
VALVE_STATES = ("NEUTRAL_TIMEOUT", "NEUTRAL_TWO_SENDERS", "NEUTRAL_E2E", "NEUTRAL_DISABLED", "ACTIVE")
ST_TIMEOUT, ST_TWO_SENDERS, ST_E2E, ST_DISABLED, ST_ACTIVE = range(5)
STATE_CHANGED = 8       # valve_spool_command's result: the state, + this when it changed


@njit(cache=True, nogil=True)
def valve_on_command(vf, vi, value: float, enabled: bool, valid: bool, now: float) -> None:
    """ValveNode.on_command: a command frame read at `now` (valid: it passed its checks)."""
    if not valid:
        vi[VI_E2E_ERROR] = 1
        return
    vi[VI_E2E_ERROR] = 0
    vf[VF_COMMAND] = value
    vi[VI_ENABLED] = 1 if enabled else 0
    vf[VF_LAST_GOOD] = now


@njit(cache=True, nogil=True)
def valve_spool_command(vf, vi, now: float) -> int:
    """The valve's state at `now` (VALVE_STATES; + STATE_CHANGED if it changed): neutral on two senders, a
    failed E2E check, commands older than its timeout, or the enable off; else ACTIVE, at its command."""
    if vi[VI_TWO_SENDERS]:
        state = ST_TWO_SENDERS
    elif vi[VI_E2E_ERROR]:
        state = ST_E2E
    elif now - vf[VF_LAST_GOOD] > vf[VF_TIMEOUT] + 1e-9:
        state = ST_TIMEOUT
    elif not vi[VI_ENABLED]:
        state = ST_DISABLED
    else:
        state = ST_ACTIVE
    if state == vi[VI_STATE]:
        return state
    if state != ST_ACTIVE:
        vi[VI_NEUTRAL_EVENTS] += 1
    vi[VI_STATE] = state
    return state + STATE_CHANGED


class ValveNode:
    """One proportional valve's CAN side: command freshness, E2E, enable, two senders, status. The rules
    are the kernels `valve_on_command` and `valve_spool_command` over `kernel_state`."""

    def __init__(self, joint: str, timeout: float, states: dict[str, int]):
        self.joint = joint
        self.states = states
        self._f = np.array([0.0, -math.inf, float(timeout)])
        self._i = np.array([0, 0, 0, ST_TIMEOUT, 0], dtype=np.int64)
        self.kernel_state = (self._f, self._i)
        self.events: list[tuple[float, str, float]] = []   # (time, new state, time of the last good command)

    timeout = property(lambda self: float(self._f[VF_TIMEOUT]))
    command = property(lambda self: float(self._f[VF_COMMAND]))
    last_good = property(lambda self: float(self._f[VF_LAST_GOOD]))
    enabled = property(lambda self: bool(self._i[VI_ENABLED]))
    e2e_error = property(lambda self: bool(self._i[VI_E2E_ERROR]))
    state = property(lambda self: VALVE_STATES[self._i[VI_STATE]])
    neutral_events = property(lambda self: int(self._i[VI_NEUTRAL_EVENTS]))

    @property
    def two_senders(self) -> bool:
        """Frames from two senders on its command identifier (CommandSenders)."""
        return bool(self._i[VI_TWO_SENDERS])

    @two_senders.setter
    def two_senders(self, value: bool) -> None:
        self._i[VI_TWO_SENDERS] = 1 if value else 0

    def on_command(self, value: float, enabled: bool, valid: bool, now: float) -> None:
        valve_on_command(self._f, self._i, float(value), bool(enabled), bool(valid), float(now))

    def spool_command(self, now: float) -> float:
        state = valve_spool_command(self._f, self._i, float(now))
        if state >= STATE_CHANGED:
            state = self.changed(now, state - STATE_CHANGED)
        return float(self._f[VF_COMMAND]) if state == ST_ACTIVE else 0.0

    def changed(self, now: float, state: int) -> int:
        """The state changed at `now` (valve_spool_command said so): its event."""
        if len(self.events) < 10000:
            self.events.append((now, VALVE_STATES[state], float(self._f[VF_LAST_GOOD])))
        return state


# the valves' command frame in one call (`_valve_reader`, three joints with an enable each): the tables'
# rows, the frame's counter check's two arrays, its senders' array, each valve's two
@njit(types.void(types.int64[:, ::1], types.int64, types.float64, types.float64, types.float64, types.float64,
                 types.float64, types.float64, types.float64), cache=True, nogil=True)
def valve_command_frame(table, counter, c0, c1, c2, e0, e1, e2, now) -> None:
    """A command frame for three valves that decoded (its counter, commands, enables), read at `now`:
    its counter checked (sequence_check; a repeated or jumping counter makes it invalid, a new sequence
    starts one sender again), the two-senders rule (senders_see) on each valve, then each valve takes the
    command (valve_on_command) as ValveNode.on_command does."""
    status = sequence_check((view_i(table, 0), view_f(table, 1)), counter, now)
    valid = status != REPEATED and status != WRONG_SEQUENCE
    senders = view_i(table, 2)
    if status == INITIAL:
        senders_reset(senders)
    two = 1 if senders_see(senders, counter) else 0
    for k in range(3):
        view_i(table, 4 + 2 * k)[VI_TWO_SENDERS] = two
    if valid:
        valve_on_command(view_f(table, 3), view_i(table, 4), c0, e0 != 0.0, True, now)
        valve_on_command(view_f(table, 5), view_i(table, 6), c1, e1 != 0.0, True, now)
        valve_on_command(view_f(table, 7), view_i(table, 8), c2, e2 != 0.0, True, now)
    else:
        for k in range(3):
            valve_on_command(view_f(table, 3 + 2 * k), view_i(table, 4 + 2 * k), 0.0, False, False, now)


@njit(types.int64(types.int64[:, ::1], types.float64, types.float64[::1], types.float64[::1]), cache=True, nogil=True)
def valves_spool_commands(table, now, spools, sign) -> int:
    """CanPlantAdapter.apply_commands' three valves in one call: each valve's spool command (its
    valve_spool_command's; 0 when neutral) times its sign into spools; returns a bit per valve whose state
    changed."""
    changed = 0
    for k in range(3):
        vf, vi = view_f(table, 2 * k), view_i(table, 2 * k + 1)
        state = valve_spool_command(vf, vi, now)
        if state >= STATE_CHANGED:
            changed |= 1 << k
            state -= STATE_CHANGED
        spools[k] = (vf[VF_COMMAND] if state == ST_ACTIVE else 0.0) * sign[k]
    return changed


def _position_encoder(codec, pos_role: str, status_role: str, full):
    """encode(position) for a sensor frame with status 0: an encoder of the position alone where its frame
    is the same bytes as `full(position, 0)`'s (the status signal's initial value encodes as 0; every
    signal has bits of its own, so one probe says it for every position), else `full` with status 0."""
    alone = codec.encoder([pos_role], CanFrame.build)
    counter = codec.tx_counter                      # the probes' frames are never sent: their counter back
    try:
        probe = bytes(alone(0.0).data)
        codec.tx_counter = counter
        same = probe == bytes(full(0.0, 0).data)
    finally:
        codec.tx_counter = counter
    return alone if same else (lambda position: full(position, 0))


class CanPlantAdapter(PlantAdapter):
    name = "can"

    def __init__(self, profile, contract):
        super().__init__(profile, contract)
        self.faults = None
        self.calibration = [profile.calibration[j] for j in JOINTS]
        states = choice_table(contract, roles.VALVE_STATE[0]) if contract.has_role(roles.VALVE_STATE[0]) else {}
        self.valves = [ValveNode(j, profile.timing.valve_timeout, states) for j in JOINTS]
        self._valves_table = address_table([a for v in self.valves for a in v.kernel_state])
        self._valve_signs = np.array(self.valve_sign, dtype=np.float64)
        self._valve_roles = roles.VALVE_COMMAND
        self._enable_roles = [r if contract.has_role(r) else None for r in roles.VALVE_ENABLE]
        # valve command frames: which joints each message carries
        self._valve_messages: dict[str, list[int]] = {}
        for i, r in enumerate(self._valve_roles):
            self._valve_messages.setdefault(contract.message_for_role(r), []).append(i)
        # a valve that timed out takes the next command frame as a new start (a restarted gateway begins
        # its counter anywhere), as E2E's receiver does after NODATA
        self._seq = {m: SequenceChecker(max_delta=profile.timing.max_counter_delta,
                                        resync_after=profile.timing.valve_timeout) for m in contract.codecs}
        self._senders = {m: CommandSenders() for m in self._valve_messages}
        self._commands_seen: set[str] = set()      # valve command messages received since the last tick
        self._status_every = None
        if contract.has_role(roles.VALVE_STATE[0]):
            ct = contract.cycle_time(roles.VALVE_STATE[0]) or 0.02
            self._status_every = max(1, int(round(ct / profile.timing.period)))
        # each sensor is its own node with its own frame: (position role, status role, codec)
        self._sensor_roles = [(pos, status, contract.codec_for_role(pos))
                              for pos, status in zip(roles.POSITION, roles.SENSOR_STATUS)]
        # the 1 kHz path (dbc/fastpath.py): compiled encoders for the sensors' frames; fault injection
        # needs the general path
        self._sensor_encoders = [codec.encoder([pos_role, status_role], CanFrame.build)
                                 for pos_role, status_role, codec in self._sensor_roles]
        # the tick's own: the position alone where the status the DBC starts from is the bytes of status 0
        self._position_encoders = [_position_encoder(codec, pos_role, status_role, full)
                                   for (pos_role, status_role, codec), full in zip(self._sensor_roles,
                                                                                  self._sensor_encoders)]
        # each valve's status roles the contract carries, as (joint index, is the spool feedback)
        status = [(i, role, feedback) for i in range(3)
                  for role, feedback in ((roles.VALVE_STATE[i], False), (roles.SPOOL_FEEDBACK[i], True))
                  if contract.has_role(role)]
        self._valve_status_roles = [role for _, role, _ in status]
        self._valve_status_slots = [(i, feedback) for i, _, feedback in status]
        self._valve_status_values = [0.0] * len(status)
        self._valve_status_encoder = contract.encoder(self._valve_status_roles, CanFrame.build)

    def bind(self, node) -> None:
        super().bind(node)
        self.faults = node.faults
        # Calibration.to_signal's two constants per sensor, for the tick (the same operations in the same
        # order: position / (sign * scale) + offset)
        self._to_signal = [(c.sign * c.scale, c.offset) for c in self.calibration]
        # sensors that pass the true positions through (ideal, noiseless: SensorModel.passes_through) read
        # the model's positions at once, three frames in sensor order, none lost
        self._pass_through = node.sensors.passes_through
        if self.faults is None:
            for name, joints in self._valve_messages.items():
                node.inbox.route(self.contract.codecs[name], self._valve_reader(name, joints))

    # ---------------------------------------------------------------- read
    def _valve_reader(self, name: str, joints: list[int]):
        codec = self.contract.codecs[name]
        roles = [self._valve_roles[i] for i in joints]
        enables = [self._enable_roles[i] if self._enable_roles[i] in codec.roles else None for i in joints]
        decode = codec.decoder(roles + [r for r in enables if r is not None])
        slot = {r: 1 + len(roles) + k for k, r in enumerate(r for r in enables if r is not None)}
        seq_state, senders = self._seq[name].kernel_state, self._senders[name]
        # per joint: its valve, the slot of its command in the decoded tuple, of its enable (None: none)
        valves = tuple(self.valves[i] for i in joints)
        plan = tuple((self.valves[i], 1 + n, slot[enables[n]] if enables[n] is not None else None)
                     for n, i in enumerate(joints))
        seen, everything = self._commands_seen, len(self._valve_messages)
        if codec.e2e.counter_signal and len(joints) == 3 and all(e is not None for e in enables):
            # three valves with an enable each, a counter (the bench's layout): one compiled call a frame
            table = address_table([*seq_state, senders.kernel_state, *(a for v in valves for a in v.kernel_state)])
            frame = valve_command_frame
            k0, k1, k2 = (k for _, k, _ in plan)
            j0, j1, j2 = (e for _, _, e in plan)

            def read_three(msg, now: float) -> None:
                r = decode(msg.data)
                if r.__class__ is int:                    # BAD_LENGTH or BAD_CRC
                    for v in valves:
                        v.on_command(0.0, False, False, now)
                else:
                    frame(table, r[0], r[k0], r[k1], r[k2], r[j0], r[j1], r[j2], now)
                # lockstep: the gateway has answered (valid or not) once every valve command frame is in
                if everything == 1:
                    self.answered = True
                else:
                    seen.add(name)
                    if len(seen) == everything:
                        self.answered = True
            return read_three

        def read(msg, now: float) -> None:
            r = decode(msg.data)
            valid = r.__class__ is not int
            if valid:
                counter = r[0]
                if counter is not None:
                    status = sequence_check(seq_state, counter, now)     # SequenceChecker.check
                    valid = status != REPEATED and status != WRONG_SEQUENCE
                    if status == INITIAL:
                        senders.reset()                 # a new sequence after a silence: one sender again
                    two = senders.see(counter)
                    for v in valves:
                        v.two_senders = two
            if valid:
                for v, k, e in plan:
                    v.on_command(r[k], r[e] if e is not None else 1, True, now)
            else:
                for v in valves:
                    v.on_command(0.0, False, False, now)
            # lockstep: the gateway has answered (valid or not) once every valve command frame is in
            seen.add(name)
            if len(seen) == everything:
                self.answered = True
        return read

    def passes(self, message: str) -> bool:
        """Without fault injection, `take` hands back every frame but the valves' commands unchanged."""
        return self.faults is None and message not in self._valve_messages

    def take(self, frame, msg, now: float):
        if frame is None:
            return None
        if self.faults is not None:
            frame = self.faults.on_valve_frame(frame, now)
            if frame is None:
                return None
        joints = self._valve_messages.get(frame.message)
        if joints is None:
            return frame
        seq = self._seq[frame.message]
        status = seq.check(frame.counter, now) if frame.valid and frame.counter is not None else SequenceStatus.INITIAL
        valid = frame.valid and status not in (SequenceStatus.REPEATED, SequenceStatus.WRONG_SEQUENCE)
        if frame.valid and frame.counter is not None:
            senders = self._senders[frame.message]
            if status is SequenceStatus.INITIAL:
                senders.reset()
            two = senders.see(frame.counter)
            for i in joints:
                self.valves[i].two_senders = two
        for i in joints:
            enable_role = self._enable_roles[i]
            enabled = frame.values.get(enable_role, 1) if (valid and enable_role) else valid
            self.valves[i].on_command(frame.values.get(self._valve_roles[i], 0.0), enabled, valid, now)
        # lockstep: the gateway has answered (valid or not) once every valve command frame is in
        self._commands_seen.add(frame.message)
        if len(self._commands_seen) == len(self._valve_messages):
            self.answered = True
        return None

    def resync(self) -> None:
        """Each valve takes the next command frame as a new start (it has had none for that long: it is
        at neutral by its own timeout already)."""
        for seq in self._seq.values():
            seq.reset()
        for senders in self._senders.values():
            senders.reset()

    # ---------------------------------------------------------------- tick
    def send_sensors(self, t: float) -> None:
        node, faults = self.node, self.faults
        if faults is not None:
            for msg in faults.release_delayed(t):
                node.send(msg)
        if faults is None:
            x = node.live_positions
            if x is None:
                x = node.state.positions
            send = node.send
            if self._pass_through:
                x0, x1, x2 = x.tolist()
                (e0, e1, e2), ((d0, o0), (d1, o1), (d2, o2)) = self._position_encoders, self._to_signal
                send(e0(x0 / d0 + o0))
                send(e1(x1 / d1 + o1))
                send(e2(x2 / d2 + o2))
                return
            encoders, cal = self._sensor_encoders, self.calibration
            for i, position, lost in node.sensors.readings(x):
                msg = encoders[i](cal[i].to_signal(position), 0)
                if not lost:                   # a lost frame was built (its counter advanced), never arrives
                    send(msg)
            return
        for i, position, lost in node.sensors.readings(node.state.positions):
            pos_role, status_role, codec = self._sensor_roles[i]
            values = {pos_role: position, status_role: 0}             # metres: faults act in SI units
            values = faults.on_sensor_values(i, values, t)
            if values is None:
                continue
            values[pos_role] = self.calibration[i].to_signal(values[pos_role])   # the sensor's own units
            msg = codec.encode(values, CanFrame.build)
            if lost:                       # built (its counter advanced), never arrives
                continue
            msg = faults.on_sensor_frame(i, msg, t)
            if msg is None:
                continue
            node.send(msg)

    def apply_commands(self, t: float, spools, running: bool):
        self.answered = False
        self._commands_seen.clear()
        if spools.__class__ is np.ndarray:
            changed = valves_spool_commands(self._valves_table, t, spools, self._valve_signs)
            if changed:
                for k, v in enumerate(self.valves):
                    if changed >> k & 1:
                        v.changed(t, v._i[VI_STATE])
        else:
            sign = self.valve_sign
            for i, v in enumerate(self.valves):
                spools[i] = v.spool_command(t) * sign[i]
        if self.faults is not None:
            spools = self.faults.on_spools(spools, t)
        return spools

    def after_step(self, ticks: int) -> None:
        if self._status_every and ticks % self._status_every == 0:
            self._send_valve_status()

    def _send_valve_status(self) -> None:
        node = self.node
        spools = node.live_spools if node.live_spools is not None else node.state.spools
        values, valves = self._valve_status_values, self.valves
        for k, (i, feedback) in enumerate(self._valve_status_slots):
            if feedback:
                x = float(spools[i])
                values[k] = -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)
            else:
                v = valves[i]
                values[k] = v.states.get(VALVE_STATES[v._i[VI_STATE]], 0)      # (v.state)
        send = self.node.send
        for msg in self._valve_status_encoder(values):
            send(msg)

    # ---------------------------------------------------------------- account
    def report(self) -> dict:
        return {"injected": self.faults.injected if self.faults is not None else [],
                "two_senders_switches": {name: s.switches for name, s in self._senders.items()}}


