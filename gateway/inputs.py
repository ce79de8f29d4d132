"""What the gateway reads from the bus, into its measurements record (gateway/records.py): the cylinder
positions (each frame on its own compiled fast path), the ECU's mode, enable, E-stop and cycle requests,
and, in lockstep, the plant's tick. Every frame goes through the contract's E2E checks and the
supervisor first. Built by gateway/assembly.py, which gives it its sinks.

    inputs = GatewayInputs(contract, profile, supervisor, measurements, counter_checks,
                           on_ecu_cycle=..., on_ecu_reset=..., adapter=None, dry_run=False)
    inputs.route(inbox)              # once: the fast paths; every other frame: inputs.on_frame
    inputs.watch_own(inbox, frames, echoes)   # a transmitting gateway: a frame on its own identifiers
                                              # that it did not send is a fault

A frame the machine adapter takes (gateway/machine_adapter.py: a device's heartbeat, EMCY or valve
status word) goes no further.
"""

from __future__ import annotations

import collections

import numpy as np
from numba import njit, typeof

import dbc.e2e
import dbc.frame_kernel
from dbc.codec import BusContract, choice_value
from dbc.e2e import SequenceStatus
from dbc.fastpath import BAD_LENGTH
from dbc.frame_kernel import NO_COUNTER, decode_plan, decode_pair
from exhil_lib.clock import TickFollower
import exhil_lib.array_table
from exhil_lib.array_table import address_table, layout, view_F, view_f, view_i
from exhil_lib.jit_cache import forget_stale_caches
from exhil_lib.machine import JOINTS
from exhil_lib import roles
from gateway import supervisor as _supervisor_module
from gateway import tick as _tick_module
from gateway.supervisor import supervisor_position_frame, supervisor_position_value
from gateway.tick import SUPERVISOR_LAYOUT

# the position frame's kernel inlines the decoder and the supervisor's and E2E's kernels (numba keys a cache
# on this file alone)
forget_stale_caches(__file__, exhil_lib.array_table.__file__, dbc.frame_kernel.__file__, dbc.e2e.__file__, _supervisor_module.__file__,
                    _tick_module.__file__)


ECHO_WINDOW = 256     # frames sent and not yet had back that an echoing bus is allowed (a few are usual)

# the position frame's table (gateway/tick.py address_table): the supervisor's state, the message's E2E
# counter check, the decoder's plan, the sensor's calibration (sign, scale, offset)
POSITION_FRAME_LAYOUT = SUPERVISOR_LAYOUT + "iff" + "f"


@njit(cache=True, nogil=True)
def position_frame_at(table, data, idx: int, now: float):
    """One position frame in one call: decoded (dbc/frame_kernel.py decode_pair), the position calibrated,
    then the supervisor's checks as `supervisor_position_frame` (or, for a frame without a counter,
    `supervisor_position_value`) make them. Returns (code, position, status): code BAD_LENGTH or BAD_CRC,
    or 2 * the latch counter + 1 if the value is taken, + 0 if not."""
    sup = (view_f(table, 0), view_F(table, 1), view_i(table, 2), view_F(table, 3))
    seq = (view_i(table, 4), view_f(table, 5))
    cal = view_f(table, 7)
    code, counter, value, st = decode_pair(view_f(table, 6), data)
    if code != 0:
        return code, 0.0, 0
    p = cal[0] * cal[1] * (value - cal[2])         # Calibration.to_position
    status = int(st)
    if counter == NO_COUNTER:
        return 2 * supervisor_position_value(sup, idx, p, status, now) + 1, p, status
    return supervisor_position_frame(sup, seq, idx, True, counter, p, status, now), p, status


def _ignore(*args) -> None:
    pass


class GatewayInputs:
    def __init__(self, contract: BusContract, profile, supervisor, measurements, counter_checks: dict, *,
                 on_ecu_cycle=_ignore, on_ecu_reset=_ignore, adapter=None, dry_run: bool = False):
        self.contract, self.supervisor, self.dry_run = contract, supervisor, dry_run
        self.measurements = measurements
        self._on_ecu_cycle, self._on_ecu_reset = on_ecu_cycle, on_ecu_reset
        # the adapter's frames (a device's heartbeat, ...); None where it takes none (a plain CAN machine)
        self._adapter_frame = adapter.frame_step() if adapter is not None else None
        self._adapter = adapter
        self.calibration = [profile.calibration[j] for j in JOINTS]
        self._position_roles = roles.POSITION
        self._status_roles = roles.SENSOR_STATUS
        self._seq = counter_checks
        self.ecu_auto = choice_value(contract, roles.ECU_MODE, "AUTO")
        self._ecu_message = contract.message_for_role(roles.ECU_MODE)
        self._sim_message = contract.message_for_role(roles.LOCKSTEP_TICK) if contract.has_role(roles.LOCKSTEP_TICK) else None
        self.sim_tick = TickFollower(max_step=max(1, profile.timing.max_counter_delta))
        self.sim_new = False                          # a new plant tick since the gateway last took one

    def resync(self) -> None:
        """A backlog: frames dropped unread, or a frame that came while the gateway was stalled longer than
        its valve timeout. Each message's next counter starts a new sequence (as after a silence), and so
        does the plant's tick. Safe where it happens: before the loop (nothing driven yet), or when the
        gateway has sent no command for longer than its valves wait (they are at neutral already)."""
        for seq in self._seq.values():
            seq.reset()
        self.sim_tick.last_raw = None

    def route(self, inbox) -> None:
        """The 1 kHz frames on their own fast path: each position frame to its reader; the valves'
        status frames, which the gateway does not use, to nobody. Everything else: on_frame."""
        c = self.contract
        for idx, role in enumerate(self._position_roles):
            inbox.route(c.codec_for_role(role), self.position_reader(idx))
        for role in roles.VALVE_STATE:
            if c.has_role(role):
                inbox.route(c.codec_for_role(role), None)
        if self._sim_message is not None:
            inbox.route(c.codecs[self._sim_message], self._sim_tick_reader())
        if self._adapter is not None:          # the machine's device frames it reads on the fast path
            for codec, reader in self._adapter.fast_routes(inbox.handle_decoded):
                inbox.route(codec, reader)

    def watch_own(self, inbox, frames, echoes: bool) -> dict | None:
        """Watch the gateway's own transmit identifiers (`frames`: (id, extended) it sends: the valve
        commands, its status, the machine adapter's frames after them). A frame on one of them that it
        did not send is another sender: FOREIGN_SENDER, latched as it is read (the valves to neutral in
        the next tick). Where the bus hands a node its own frames back (`echoes`: udp_multicast's
        multicast loopback), a frame is its own if it is one it sent and has not had back yet;
        elsewhere (SocketCAN, virtual, embedded: a node does not receive its own frames) every frame on
        them is another's. Returns the record of
        what it sent, by identifier, that the node's send fills (echoes), or None."""
        sent = {key: collections.deque(maxlen=ECHO_WINDOW) for key in frames} if echoes else None
        sup = self.supervisor
        for key in frames:
            inbox.route_id(key[0], key[1], self._own_reader(key[0], sent[key] if sent is not None else None, sup))
        return sent

    @staticmethod
    def _own_reader(frame_id: int, sent, sup):
        def read(msg, now: float) -> None:
            if sent is not None:
                data = msg.data
                for k, d in enumerate(sent):
                    if d == data:                 # one of its own, back: it and any before it are done
                        for _ in range(k + 1):
                            sent.popleft()
                        return
            sup.foreign_sender(frame_id, now)
        return read

    def position_reader(self, idx: int, compiled: bool = True):
        """Sensor idx's frame reader: one compiled call a frame (position_frame_at), or, `compiled` False
        or where the message or the states do not suit it, the fast path's decoder and the supervisor's
        kernel from Python; the two agree frame for frame (hil_tests/test_frame_kernel.py)."""
        codec = self.contract.codec_for_role(self._position_roles[idx])
        status_role = self._status_roles[idx]
        has_status = self.contract.has_role(status_role) and status_role in codec.roles
        decode = codec.decoder([self._position_roles[idx]] + ([status_role] if has_status else []))
        # from Python: the fast path's decoder, then one kernel: the counter check, the supervisor's counter
        # and value checks (gateway/supervisor.py supervisor_position_frame); without a counter the value's
        frame_checks, seq_state = supervisor_position_frame, self._seq[codec.name].kernel_state
        value_checks = supervisor_position_value
        sup, cal, frame_id = self.supervisor, self.calibration[idx], codec.frame_id
        sup_state = sup.kernel_state
        meas = self.measurements
        positions, times, statuses = meas.position, meas.position_time, meas.sensor_status
        sign, scale, offset = cal.sign, cal.scale, cal.offset      # Calibration.to_position, inlined

        def read_in_python(msg, now: float) -> None:
            r = decode(msg.data)
            if r.__class__ is int:                        # BAD_LENGTH or BAD_CRC
                sup.bad_position_frame(idx, r, frame_id, now)
                return
            counter = r[0]
            p = sign * scale * (r[1] - offset)
            status = int(r[2]) if has_status else 0
            if counter is None:
                if value_checks(sup_state, idx, p, status, now) != sup.latches_seen:
                    sup.collect()                         # a fault latched: its reason, log line, history
            else:
                k = frame_checks(sup_state, seq_state, idx, True, counter, p, status, now)
                if k >> 1 != sup.latches_seen:
                    sup.collect()
                if not k & 1:                             # its counter repeated or jumped: not taken
                    return
            positions[idx] = p
            times[idx] = now
            statuses[idx] = status

        # the same in one compiled call (position_frame_at) where the message is on the fast path and the
        # states are of the layout: a frame decoded in Python, then checked by a kernel, is two calls
        plan = decode_plan(codec, [self._position_roles[idx], status_role if has_status else None])
        arrays = (*sup_state, *seq_state, plan, np.array([sign, scale, offset])) if plan is not None else ()
        if not compiled or plan is None or layout(arrays) != POSITION_FRAME_LAYOUT:
            return read_in_python
        table = address_table(arrays)
        kernel = position_frame_at
        kernel.compile((typeof(table), typeof(bytearray(1)), typeof(idx), typeof(0.0)))   # now, not at a frame

        def read(msg, now: float) -> None:
            data = msg.data
            if data.__class__ is not bytearray or now.__class__ is not float:
                read_in_python(msg, now)                  # the kernel is compiled for these types only
                return
            k, p, status = kernel(table, data, idx, now)
            if k < 0:                                     # BAD_LENGTH or BAD_CRC
                sup.bad_position_frame(idx, k, frame_id, now)
                return
            if k >> 1 != sup.latches_seen:
                sup.collect()                             # a fault latched: its reason, log line, history
            if k & 1:
                positions[idx] = p
                times[idx] = now
                statuses[idx] = status
        read.keeps = arrays                               # the table's arrays live as long as the reader
        return read

    def on_frame(self, frame, msg, now: float) -> None:
        if frame is None:
            self.supervisor.on_foreign_frame(msg, now)
            return
        if self._adapter_frame is not None and self._adapter_frame(frame, now, msg.data):
            return
        seq = self._seq.get(frame.message)
        status = SequenceStatus.INITIAL
        if frame.valid and frame.counter is not None and seq is not None:
            status = seq.check(frame.counter, now)
        if frame.message == self._ecu_message:
            if not self.supervisor.on_ecu(frame, status, now):
                return
            v, meas = frame.values, self.measurements
            meas.ecu_mode = int(v[roles.ECU_MODE])
            meas.ecu_enable = bool(v.get(roles.ECU_ENABLE, 0))
            meas.ecu_estop = bool(v.get(roles.ECU_ESTOP, 0))
            meas.ecu_time = now
            if roles.ECU_CYCLE_SEQ in v:
                meas.ecu_cycle_seq = int(v[roles.ECU_CYCLE_SEQ])
            if roles.ECU_RESET_SEQ in v:
                seq_reset = int(v[roles.ECU_RESET_SEQ])
                if meas.ecu_reset_seq is not None and seq_reset != meas.ecu_reset_seq:
                    self._on_ecu_reset(now)     # as it is read: a fault latched after it is not cleared
                meas.ecu_reset_seq = seq_reset
            # an ECU heard for the first time, or again after a silence (it restarted: its count too)
            if not self.dry_run:                             # a dry run starts its cycle by itself
                self._on_ecu_cycle(meas.ecu_cycle_seq, bool(v.get(roles.ECU_CYCLE_REQUEST, 1)),
                                   status is SequenceStatus.INITIAL)

    def _sim_tick_reader(self):
        """Lockstep: the plant's tick, this node's clock. A corrupt or repeated frame is not followed; a
        tick that jumps (frames lost) is followed; either latches LOCKSTEP_CLOCK with what was wrong."""
        codec = self.contract.codecs[self._sim_message]
        decode, seq, sup, follower = codec.decoder([roles.LOCKSTEP_TICK]), self._seq[codec.name], self.supervisor, self.sim_tick
        frame_id = codec.frame_id

        def read(msg, now: float) -> None:
            r = decode(msg.data)
            if r.__class__ is int:                        # BAD_LENGTH or BAD_CRC
                sup.sim_clock(f"tick frame 0x{frame_id:X} fails its E2E check "
                              f"({'length' if r == BAD_LENGTH else 'CRC'})", now)
                return
            counter = r[0]
            status = seq.check(counter, now) if counter is not None else SequenceStatus.INITIAL
            if status is SequenceStatus.REPEATED:
                sup.sim_clock(f"tick counter {counter} repeated", now)
                return
            before = follower.value
            why = follower.follow(r[1])
            if why is None and status is SequenceStatus.WRONG_SEQUENCE:
                why = f"tick counter jumped to {counter}"
            if why is not None:
                sup.sim_clock(why, now)
            if follower.value != before:
                self.sim_new = True
        return read
