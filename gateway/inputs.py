"""What the gateway reads from the bus: the cylinder positions (each frame on its own compiled fast
path, into plain lists), the ECU's mode, enable, E-stop and cycle requests, and, in lockstep, the
plant's tick. Every frame goes through the contract's E2E checks and the supervisor first.

    inputs = GatewayInputs(contract, profile, supervisor, interlock, dry_run=False, canopen=None)
    inputs.route(inbox)              # once: the fast paths; every other frame: inputs.on_frame
    inputs.watch_own(inbox, frames, echoes)   # a transmitting gateway: a frame on its own identifiers
                                              # that it did not send is a fault

On a CANopen profile (`canopen`: gateway/canopen_loop.py) a device's heartbeat, EMCY or valve status word
goes to the device supervision first, and no further.
"""

from __future__ import annotations

import collections
import math

from dbc.codec import BusContract, choice_value
from dbc.e2e import SequenceChecker, SequenceStatus
from dbc.fastpath import BAD_LENGTH
from exhil_lib.clock import TickFollower
from exhil_lib.machine import JOINTS
from exhil_lib import roles


ECHO_WINDOW = 256     # frames sent and not yet had back that an echoing bus is allowed (a few are usual)


class GatewayInputs:
    def __init__(self, contract: BusContract, profile, supervisor, interlock, *, dry_run: bool = False,
                 canopen=None):
        self.contract, self.supervisor, self.interlock, self.dry_run = contract, supervisor, interlock, dry_run
        self.canopen = canopen
        self.calibration = [profile.calibration[j] for j in JOINTS]
        self._position_roles = roles.POSITION
        self._status_roles = roles.SENSOR_STATUS
        # a sender silent for longer than its timeout starts a new sequence (a sensor or an ECU that
        # restarted); the plant's tick frame, the lockstep clock, is always compared with the last tick
        timing = profile.timing
        delta = timing.max_counter_delta
        resync = {contract.message_for_role(r): timing.sensor_timeout for r in self._position_roles}
        if contract.has_role(roles.ECU_MODE):
            resync[contract.message_for_role(roles.ECU_MODE)] = timing.heartbeat_timeout
        self._seq = {name: SequenceChecker(max_delta=delta, resync_after=resync.get(name))
                     for name in contract.codecs}
        self.pos = [math.nan] * 3                     # measured positions, m, as the frames write them
        self.pos_time = [-math.inf] * 3               # when each arrived, on the node's clock
        self.ecu_mode = None
        self.ecu_enable = False
        self.ecu_estop = False
        self.ecu_time = -math.inf
        self.ecu_cycle_seq: int | None = None
        self.ecu_reset_seq: int | None = None
        self.ecu_auto = choice_value(contract, roles.ECU_MODE, "AUTO")
        self._ecu_message = contract.message_for_role(roles.ECU_MODE)
        self._sim_message = contract.message_for_role(roles.LOCKSTEP_TICK) if contract.has_role(roles.LOCKSTEP_TICK) else None
        self.sim_tick = TickFollower(max_step=max(1, delta))
        self.sim_new = False                          # a new plant tick since the gateway last took one
        self._dry_run_started = False

    def resync(self) -> None:
        """A backlog: frames dropped unread, or a frame that came while the gateway was stalled longer than
        its valve timeout. Each message's next counter starts a new sequence (as after a silence), and so
        does the plant's tick. Safe where it happens: before the loop (nothing driven yet), or when the
        gateway has sent no command for longer than its valves wait (they are at neutral already)."""
        for seq in self._seq.values():
            seq.reset()
        self.sim_tick.last_raw = None

    def ecu_view(self, t: float, mode: str):
        """What the supervisor weighs of the ECU this tick: (age of its last status, it enables the
        valves, E-stop). A dry run transmits nothing: it computes as if enabled, and starts its cycle
        by itself at its first tick."""
        if mode == "dry-run":
            if not self._dry_run_started:
                self._dry_run_started = True
                self.interlock.request(self.ecu_cycle_seq or 0)
            return 0.0, True, False
        return (t - self.ecu_time, self.ecu_mode == self.ecu_auto and self.ecu_enable and mode == "normal",
                self.ecu_estop)

    def route(self, inbox) -> None:
        """The 1 kHz frames on their own fast path: each position frame to its reader; the valves'
        status frames, which the gateway does not use, to nobody. Everything else: on_frame."""
        c = self.contract
        for idx, role in enumerate(self._position_roles):
            inbox.route(c.codec_for_role(role), self._position_reader(idx))
        for role in roles.VALVE_STATE:
            if c.has_role(role):
                inbox.route(c.codec_for_role(role), None)
        if self._sim_message is not None:
            inbox.route(c.codecs[self._sim_message], self._sim_tick_reader())

    def watch_own(self, inbox, frames, echoes: bool) -> dict | None:
        """Watch the gateway's own transmit identifiers (`frames`: (id, extended) it sends: the valve
        commands, its status, a CANopen SYNC). A frame on one of them that it did not send is another
        sender: FOREIGN_SENDER, latched as it is read (the valves to neutral in the next tick). Where the
        bus hands a node its own frames back (`echoes`: udp_multicast's multicast loopback), a frame is
        its own if it is one it sent and has not had back yet; elsewhere (SocketCAN, virtual, embedded:
        a node does not receive its own frames) every frame on them is another's. Returns the record of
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

    def _position_reader(self, idx: int):
        codec = self.contract.codec_for_role(self._position_roles[idx])
        status_role = self._status_roles[idx]
        has_status = self.contract.has_role(status_role) and status_role in codec.roles
        decode = codec.decoder([self._position_roles[idx]] + ([status_role] if has_status else []))
        check = self._seq[codec.name].check
        sup, cal, frame_id = self.supervisor, self.calibration[idx], codec.frame_id
        positions, times = self.pos, self.pos_time
        sign, scale, offset = cal.sign, cal.scale, cal.offset      # Calibration.to_position, inlined

        def read(msg, now: float) -> None:
            r = decode(msg.data)
            if r.__class__ is int:                        # BAD_LENGTH or BAD_CRC
                sup.bad_position_frame(idx, r, frame_id, now)
                return
            counter = r[0]
            if counter is not None and not sup.position_counter_ok(idx, check(counter, now), counter, now):
                return
            positions[idx] = p = sign * scale * (r[1] - offset)
            times[idx] = now
            sup.on_position_value(idx, p, r[2] if has_status else 0, now)
        return read

    def on_frame(self, frame, msg, now: float) -> None:
        if frame is None:
            self.supervisor.on_foreign_frame(msg, now)
            return
        if self.canopen is not None and self.canopen.on_frame(frame, now, msg.data):
            return
        seq = self._seq.get(frame.message)
        status = SequenceStatus.INITIAL
        if frame.valid and frame.counter is not None and seq is not None:
            status = seq.check(frame.counter, now)
        if frame.message == self._ecu_message:
            if not self.supervisor.on_ecu(frame, status, now):
                return
            v = frame.values
            self.ecu_mode = int(v[roles.ECU_MODE])
            self.ecu_enable = bool(v.get(roles.ECU_ENABLE, 0))
            self.ecu_estop = bool(v.get(roles.ECU_ESTOP, 0))
            self.ecu_time = now
            if roles.ECU_CYCLE_SEQ in v:
                self.ecu_cycle_seq = int(v[roles.ECU_CYCLE_SEQ])
            if roles.ECU_RESET_SEQ in v:
                seq_reset = int(v[roles.ECU_RESET_SEQ])
                if self.ecu_reset_seq is not None and seq_reset != self.ecu_reset_seq:
                    self.supervisor.reset(now)
                    self.interlock.on_reset(now)
                self.ecu_reset_seq = seq_reset
            # an ECU heard for the first time, or again after a silence (it restarted: its count too)
            if not self.dry_run:                             # a dry run starts its cycle by itself
                self.interlock.on_ecu(self.ecu_cycle_seq, bool(v.get(roles.ECU_CYCLE_REQUEST, 1)),
                                      rejoined=status is SequenceStatus.INITIAL)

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
