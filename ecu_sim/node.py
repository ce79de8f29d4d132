"""The simulated machine ECU: operating mode, enable interlock, E-stop, heartbeats.

Modes (the values of role ecu.mode in the DBC): OFF, MANUAL, AUTO, ESTOP.
- AUTO is entered only on request, without a latched E-stop and with a fresh gateway heartbeat;
  the enable (role ecu.enable) is set only in AUTO.
- E-stop (request, or `estop()`) goes to ESTOP at once, sends its status frame immediately (not waiting for
  its cycle) and stays there until a RESET; a RESET clears it to OFF and increments the reset sequence (ecu.reset_seq), which
  tells the gateway to clear its latched faults.
- The ECU watches the gateway's heartbeat (its status frame) and leaves AUTO for MANUAL when it goes stale.
- START_CYCLE (in AUTO) increments the cycle sequence (ecu.cycle_seq) and sets the cycle request
  (ecu.cycle_request). The request belongs to the gateway that is alive when it is made: it is cleared
  when the ECU leaves AUTO, on E-stop and RESET, and when the gateway's heartbeat goes stale or the gateway
  restarts (its status reads INIT again). A gateway runs a cycle only on a change of the sequence that it
  saw after it joined, so a gateway that joins later never runs a start meant for another.
- The enable output: the machine's hardwired enable chain (exhil_lib/enable_chain.py), driven every
  tick, on only in the modes the profile's [safety] `enabled_in` names (AUTO). It switches the valves'
  supply (pilot pressure or coil power) out of band, whatever CAN frames say; off when the ECU stops.
- `autostart` (bench runs): AUTO once the gateway is alive, then one START once the gateway has heard the
  ECU (its status has left INIT), so that the gateway sees the START happen. A START the gateway never
  takes (it was not listening yet: a gateway that read the START as its first ECU frame after a startup
  stall takes it for one made before it joined) is made again once it lapses (START_TAKE_TIMEOUT), while
  the gateway stands by, up to AUTOSTART_TRIES times. An E-stop or a reset ends the autostart: from then on
  the operator starts the machine.
- Operator requests (bench request frames, role bench.request, E2E protected; and the same requests over
  Zenoh, through `operator_request`) follow one set of rules. An E-stop is honoured in every state,
  whatever its counter, at once. Any other request closer than the DBC's minimum spacing (100 ms) to the
  last one the ECU took is refused (REFUSED_TOO_SOON) and does nothing: a flood of valid frames moves
  nothing more than one request in 100 ms would. A START while one is under way (taken by the gateway and
  not yet finished: its approach and its cycle) is refused (REFUSED_CYCLE_RUNNING). The ECU echoes each
  request it handled (code, counter and the requesting tool's own number, ecu.request_client) with what it
  did (ecu.request_result), so the tool that sent it tells done from refused from never received, and
  never takes another tool's answer for its own.

A real machine's ECU takes this node's place on the bus; it speaks the same frames.
"""

from __future__ import annotations

import logging
import math

import can

from dbc.codec import BusContract, choice_table
from dbc.e2e import SequenceChecker, SequenceStatus
from exhil_lib.clock import TickFollower
from exhil_lib.frames import CanFrame
from exhil_lib.node_runtime import NodeRuntime

log = logging.getLogger("exhil.ecu")

# Operator requests are events at least this far apart (the DBC's GenMsgDelayTime of the request frame): one closer
# to the last request taken is refused, an E-stop apart
REQUEST_MIN_SPACING = 0.1
# a START the gateway has not begun (its status ACTIVE) within this long was not taken: another may be made
START_TAKE_TIMEOUT = 1.0
AUTOSTART_TRIES = 3          # STARTs an autostart makes before it gives up (the gateway never took one)

# what the ECU did with a request: the names of role ecu.request_result's value table
DONE, REFUSED_ESTOP, REFUSED_NO_GATEWAY, REFUSED_NOT_AUTO, UNKNOWN, TOO_SOON, CYCLE_RUNNING = (
    "DONE", "REFUSED_ESTOP_LATCHED", "REFUSED_NO_GATEWAY", "REFUSED_NOT_AUTO", "UNKNOWN_REQUEST", "REFUSED_TOO_SOON",
    "REFUSED_CYCLE_RUNNING")


# the ECU's status frame, in the order _send_status makes their values
STATUS_ROLES = ("ecu.mode", "ecu.enable", "ecu.estop", "ecu.gateway_alive", "ecu.reset_seq", "ecu.cycle_seq",
                "ecu.cycle_request", "ecu.request_code", "ecu.request_counter", "ecu.request_result",
                "ecu.request_client")


class EcuNode(NodeRuntime):
    name = "ecu"
    lockstep_waits_for = "tick frame (the plant's tick)"

    def __init__(self, bus: can.BusABC, contract: BusContract, profile, *, autostart: bool = False,
                 initial_mode: str = "OFF", paced_by_plant: bool = False, mute=None, telemetry=None,
                 enable_output=None):
        super().__init__(bus, contract, profile.timing)
        # the hardwired enable chain's output (exhil_lib.enable_chain.EnableOutput; None: none wired)
        self.enable_output = enable_output
        self._enabled_in = frozenset(enable_output.spec.enabled_in) if enable_output is not None else frozenset()
        self.modes = choice_table(contract, "ecu.mode")
        self.requests = {v: k for k, v in choice_table(contract, "bench.request").items()} \
            if contract.has_role("bench.request") else {}
        self.mode = initial_mode
        self.reset_seq = 0
        self.cycle_seq = 0
        self.cycle_request = False       # a start requested for the gateway that is alive now
        # (code, counter, client, result) of the last operator request handled (client 0: not a bus tool's)
        self.last_request: tuple[int, int, int, str] | None = None
        self.last_result: str | None = None
        self._request_taken_at = -math.inf          # when the last operator request was taken (not too soon)
        self._start = None                          # a START under way: "pending" (not begun) or "cycle"
        self._start_since = 0.0                     # when it was made
        self._start_seen_active = False             # the gateway has reported ACTIVE since it was made
        self._gateway_ready = False      # the current gateway has left INIT (a later INIT: it restarted)
        self.autostart = autostart
        self._autostart_pending = autostart          # AUTO, then START: see _autostart_if_due
        self._autostart_tries = 0                    # STARTs the autostart has made
        self.gateway_time = -math.inf
        self.gateway_state: int | None = None
        self.events: list[tuple[float, str]] = []
        self.ticks = 0
        self._last_status_slot = -1
        self._sim_new = False
        self._sim_tick = TickFollower(max_step=max(1, profile.timing.max_counter_delta))
        self.sim_ticks_refused = 0
        self._send_now = True
        ct = contract.cycle_time("ecu.mode") or 0.01
        self._status_every = max(1, int(round(ct / self.timing.period)))
        self._sim_message = contract.message_for_role("sim.tick") if contract.has_role("sim.tick") else None
        self._gateway_message = contract.message_for_role("gateway.state") if contract.has_role("gateway.state") else None
        self._request_message = contract.message_for_role("bench.request") if contract.has_role("bench.request") else None
        delta = profile.timing.max_counter_delta
        self._seq = {m: SequenceChecker(max_delta=delta, resync_after=self.timing.heartbeat_timeout)
                     for m in contract.codecs}
        if self._request_message is not None:     # requests are judged by their spacing, not their counter
            del self._seq[self._request_message]
        if self._sim_message is not None:                 # every tick: on the fast path
            self.inbox.route(contract.codecs[self._sim_message], self._sim_tick_reader())
        self._request_results = choice_table(contract, "ecu.request_result") \
            if contract.has_role("ecu.request_result") else {}
        self.request_codes = {name: code for code, name in self.requests.items()}
        self._status_roles = [r for r in STATUS_ROLES if contract.has_role(r)]
        # the values _send_status makes are STATUS_ROLES'; those of the roles the contract has (None: all)
        self._status_slots = None if len(self._status_roles) == len(STATUS_ROLES) else \
            [k for k, r in enumerate(STATUS_ROLES) if contract.has_role(r)]
        self._status_encoder = contract.encoder(self._status_roles, CanFrame.build)
        self._gw_states = {v: k for k, v in choice_table(contract, "gateway.state").items()} \
            if contract.has_role("gateway.state") else {}
        self._now = 0.0
        if self._gateway_message is not None:            # every status period: on the fast path
            self.inbox.route(contract.codecs[self._gateway_message], self._gateway_status_reader())
        # lockstep across processes: the ECU's time is the plant's tick (sim.tick frames)
        self.paced_by_plant = paced_by_plant
        # fault injection: the ECU's heartbeat goes silent over [start, start + duration) of its time
        self.mute = mute
        self.telemetry = telemetry.bind(self) if telemetry is not None else None   # exhil/telemetry

    # ---------------------------------------------------------------- state
    @property
    def enable(self) -> bool:
        return self.mode == "AUTO"

    @property
    def gateway_alive(self) -> bool:
        return self._now - self.gateway_time <= self.timing.heartbeat_timeout

    def _set_mode(self, mode: str, why: str) -> None:
        if mode != self.mode:
            log.info("ECU mode %s -> %s (%s) at t=%.3f s", self.mode, mode, why, self._now)
            self.events.append((self._now, f"{self.mode}->{mode}: {why}"))
            self.mode = mode
            self._send_now = True
            if mode != "AUTO":
                self._clear_cycle_request(f"left AUTO ({why})")

    def _clear_cycle_request(self, why: str) -> None:
        self._start = None                   # nothing under way any more: a new START may be made
        if self.cycle_request:
            self.cycle_request = False
            self._send_now = True
            self.events.append((self._now, f"cycle request {self.cycle_seq} withdrawn: {why}"))

    def request(self, name: str, argument: int = 0) -> bool:
        """Carry out a request of this ECU's own (autostart) or of its host program, without the operator
        rules' spacing (`operator_request` has them). True if done; the outcome's name (the
        ecu.request_result value table) is in `last_result`."""
        self.last_result = result = self._carry_out(name)
        if result != DONE:
            log.warning("ECU: %s refused (%s) at t=%.3f s", name, result, self._now)
        return result == DONE

    def operator_request(self, name: str, now: float, *, argument: int = 0, counter: int = 0, client: int = 0) -> str:
        """An operator's request (a bench request frame, or one over Zenoh): an E-stop at once; anything
        else refused if it comes closer than REQUEST_MIN_SPACING to the last request taken. Echoed on
        the bus in the next status frame (sent at once); returns the outcome's name."""
        self._now = now
        if name != "ESTOP" and now - self._request_taken_at < REQUEST_MIN_SPACING:
            self.last_result = result = TOO_SOON
            log.warning("ECU: %s refused: %.0f ms after the last request (at least %.0f ms apart)", name,
                        (now - self._request_taken_at) * 1000, REQUEST_MIN_SPACING * 1000)
        else:
            self._request_taken_at = now
            self.request(name, argument)
            result = self.last_result
        self.last_request = (self.request_codes.get(name, 0), counter, client, result)
        self._send_now = True
        return result

    def _start_under_way(self) -> bool:
        """A START made and not yet over: not begun by the gateway (for up to START_TAKE_TIMEOUT), or its
        approach and cycle running."""
        if self._start == "pending" and not self._start_seen_active \
                and self._now - self._start_since > START_TAKE_TIMEOUT:
            self._start = None                # the gateway never took it: another may be made
        return self._start is not None

    def _follow_start(self, state: str | None, cycle_time: float) -> None:
        """A START's course, from the gateway's status: ACTIVE while it approaches and runs the cycle (its
        cycle time above 0 during the cycle), anything else once it has ended or been aborted."""
        if self._start is None:
            return
        if self._start == "pending":
            if state == "ACTIVE":
                self._start_seen_active = True
                self._autostart_pending = False       # the gateway took it: the autostart's one cycle is under way
                if cycle_time > 0.0:
                    self._start = "cycle"
            elif self._start_seen_active:
                self._start = None            # aborted during the approach
        elif state != "ACTIVE" or cycle_time <= 0.0:
            self._start = None                # the cycle finished (or was aborted)

    def _carry_out(self, name: str) -> str:
        if name == "ESTOP":
            self._autostart_pending = False           # after an E-stop only the operator starts the machine
            self._set_mode("ESTOP", "E-stop")
            return DONE
        if name == "RESET":
            self._autostart_pending = False
            self.reset_seq = (self.reset_seq + 1) & 0x0F
            self._send_now = True
            self._clear_cycle_request("reset")
            if self.mode == "ESTOP":
                self._set_mode("OFF", "reset")
            self.events.append((self._now, "reset"))
            return DONE
        if self.mode == "ESTOP":
            return REFUSED_ESTOP
        if name == "MODE_OFF":
            self._set_mode("OFF", "request")
        elif name == "MODE_MANUAL":
            self._set_mode("MANUAL", "request")
        elif name == "MODE_AUTO":
            if not self.gateway_alive:
                return REFUSED_NO_GATEWAY
            self._set_mode("AUTO", "request")
        elif name == "START_CYCLE":
            if self.mode != "AUTO":
                return REFUSED_NOT_AUTO
            if not self.gateway_alive:
                return REFUSED_NO_GATEWAY
            if self._start_under_way():
                return CYCLE_RUNNING
            self.cycle_seq = (self.cycle_seq + 1) & 0xFF
            self.cycle_request = True
            self._start, self._start_since, self._start_seen_active = "pending", self._now, False
            self.events.append((self._now, f"start cycle {self.cycle_seq}"))
            self._send_now = True
        elif name == "STOP_CYCLE":
            self._set_mode("MANUAL", "stop cycle")
        else:
            return UNKNOWN
        return DONE

    def estop(self) -> None:
        self.request("ESTOP")

    def status(self) -> dict:
        """The ECU's state, as its telemetry status shows it."""
        return {"mode": self.mode, "enable": bool(self.enable), "estop": self.mode == "ESTOP",
                "gateway_alive": bool(self.gateway_alive), "reset_seq": self.reset_seq,
                "cycle_seq": self.cycle_seq, "ticks": self.ticks}

    def config(self) -> dict:
        """Static: telemetry's `info`."""
        return {"period_s": self.timing.period, "autostart": self.autostart, "paced_by_plant": self.paced_by_plant}

    # ---------------------------------------------------------------- bus
    def _on_frame(self, frame, msg, now: float) -> None:
        if frame is None or not frame.valid:
            return
        seq = self._seq.get(frame.message)
        status = seq.check(frame.counter, now) if (seq is not None and frame.counter is not None) \
            else SequenceStatus.INITIAL
        if frame.message == self._gateway_message:
            v = frame.values
            self._on_gateway_status(status, v.get("gateway.state", 0), v.get("gateway.cycle_time", 0.0), now)
        elif frame.message == self._request_message:
            # the counter is not checked: a repetition within 100 ms is too soon anyway, an E-stop is
            # honoured whatever its counter (repeating one can only stop the machine)
            name = self.requests.get(int(frame.values["bench.request"]), "NONE")
            if name == "NONE":
                return
            self.operator_request(name, now, argument=int(frame.values.get("bench.argument", 0)),
                                  counter=frame.counter or 0, client=int(frame.values.get("bench.client", 0)))

    def _on_gateway_status(self, status, gateway_state, cycle_time, now: float) -> None:
        """A valid status frame of the gateway, its counter's `status` (SequenceStatus)."""
        if status is not SequenceStatus.REPEATED:
            self.gateway_time = now
            self.gateway_state = int(gateway_state)
            state = self._gw_states.get(self.gateway_state)
            self._follow_gateway_session(state)
            if self._start is not None:
                self._follow_start(state, float(cycle_time))

    def _gateway_status_reader(self):
        """The gateway's status frames on their own fast path (dbc/fastpath.py decoder, no dict): what
        `_on_frame` does with them."""
        codec = self.contract.codecs[self._gateway_message]
        has_state, has_cycle = "gateway.state" in codec.roles, "gateway.cycle_time" in codec.roles
        wanted = ["gateway.state"] * has_state + ["gateway.cycle_time"] * has_cycle
        decode, seq = codec.decoder(wanted), self._seq.get(codec.name)
        k_cycle = 1 + has_state
        on_status = self._on_gateway_status

        def read(msg, now: float) -> None:
            if msg.is_remote_frame:                       # (the contract decodes none)
                return
            r = decode(msg.data)
            if r.__class__ is int:                        # BAD_LENGTH or BAD_CRC: not valid
                return
            counter = r[0]
            status = seq.check(counter, now) if (seq is not None and counter is not None) else SequenceStatus.INITIAL
            on_status(status, r[1] if has_state else 0, r[k_cycle] if has_cycle else 0.0, now)
        return read

    def _sim_tick_reader(self):
        """The ECU's clock in lockstep (the plant's sim.tick frames): a corrupt or repeated frame is not
        followed; a tick that jumps is (frames were lost: the plant has moved on), and said; a tick that
        goes back is not."""
        codec = self.contract.codecs[self._sim_message]
        decode, seq, follower = codec.decoder(["sim.tick"]), self._seq.get(codec.name), self._sim_tick

        def read(msg, now: float) -> None:
            r = decode(msg.data)
            if r.__class__ is int:                        # BAD_LENGTH or BAD_CRC: not a tick
                return
            counter = r[0]
            if seq is not None and counter is not None and seq.check(counter, now) is SequenceStatus.REPEATED:
                self._refuse_tick(f"tick counter {counter} repeated")
                return
            before = follower.value
            why = follower.follow(r[1])
            if why is not None:
                self._refuse_tick(why)
            if follower.value != before:
                self._sim_new = True
        return read

    def _refuse_tick(self, why: str) -> None:
        self.sim_ticks_refused += 1
        if self.sim_ticks_refused == 1 or self.sim_ticks_refused % 1000 == 0:
            log.warning("ECU: the plant's tick not followed (%d so far): %s", self.sim_ticks_refused, why)

    def _follow_gateway_session(self, state: str | None) -> None:
        """A gateway that reads INIT after it had left INIT has restarted: it is another gateway, and
        a cycle requested for the one before is not its to run."""
        if state == "INIT":
            if self._gateway_ready:
                self._gateway_ready = False
                self._clear_cycle_request("the gateway restarted")
        elif state is not None:
            self._gateway_ready = True

    def resync(self) -> None:
        """A backlog dropped unread: every message's next counter starts a new sequence."""
        for seq in self._seq.values():
            seq.reset()
        self._sim_tick.last_raw = None

    def lockstep_trigger(self, timeout: float):
        """Lockstep: the ECU's tick is the plant's (the sim.tick frame); returns the tick number.
        Before the first tick it keeps announcing itself: the plant waits for it."""
        idle = self._announce if self.ticks == 0 else None
        if not self.inbox.wait(lambda: self._sim_new, lambda: self._now, timeout, idle=idle):
            return False
        self.inbox.drain(self._now)          # behind the plant: catch up on the newest tick
        self._sim_new = False
        return self._sim_tick.value

    def start(self) -> None:
        """Announce the ECU on the bus before the first tick (peers wait for a first heartbeat)."""
        self._announce()

    def _announce(self) -> None:
        self.inbox.drain(self._now)
        self._autostart_if_due()
        self._write_enable_output()
        self._send_status()

    def _write_enable_output(self) -> None:
        """The enable chain's output, every tick: on in the modes that may move the machine (AUTO)."""
        if self.enable_output is not None:
            self.enable_output.write(self.mode in self._enabled_in)

    def finish(self) -> None:
        """On the way out: the enable output off (the valves' supply is cut now, not once it is stale)."""
        if self.enable_output is not None:
            self.enable_output.close()

    def _autostart_if_due(self) -> None:
        if not self._autostart_pending or self.mode == "ESTOP" or not self.gateway_alive:
            return
        if self.mode != "AUTO":
            self.request("MODE_AUTO")
        state = self._gw_states.get(self.gateway_state, "INIT")
        if self._autostart_tries == 0:
            if state != "INIT":                       # it has heard us: it sees the START
                self._autostart_tries = 1
                self.request("START_CYCLE")
        elif not self._start_under_way() and state == "STANDBY":
            # the last START lapsed untaken: the gateway was not listening when it came
            if self._autostart_tries >= AUTOSTART_TRIES:
                self._autostart_pending = False
                log.warning("ECU: autostart gave up: the gateway took none of %d STARTs", self._autostart_tries)
                return
            self._autostart_tries += 1
            log.info("ECU: autostart: START %d (the gateway did not take the last one)", self._autostart_tries)
            self.request("START_CYCLE")

    def step(self, t: float) -> None:
        self._now = t
        self.inbox.drain(t)
        self._sim_new = False
        if not self.gateway_alive:
            if self.mode == "AUTO":
                self._set_mode("MANUAL", "gateway heartbeat lost")
            self._gateway_ready = False
        if self._autostart_pending:                    # (_autostart_if_due's own first test)
            self._autostart_if_due()
        if self.enable_output is not None:             # (_write_enable_output's)
            self._write_enable_output()
        # the heartbeat is due by the clock's tick number, not by steps taken: a lockstep ECU that fell
        # behind skips ticks to catch up, and must not stretch its heartbeat period while it does
        slot = int(round(t / self.timing.period)) // self._status_every
        if self._send_now or slot != self._last_status_slot:
            self._send_status()
            self._last_status_slot = slot
        self.ticks += 1
        if self.telemetry is not None:
            self.telemetry.on_step(self, t)      # mode-change events; queued operator requests

    def _send_status(self) -> None:
        if self.mute is not None and self.mute[0] <= self._now < self.mute[0] + self.mute[1]:
            return
        code, counter, client, result = self.last_request or (0, 0, 0, None)
        mode = self.mode
        values = (self.modes[mode], int(self.enable), int(mode == "ESTOP"), int(self.gateway_alive), self.reset_seq,
                  self.cycle_seq, int(self.cycle_request), code, counter, self._request_results.get(result, 0), client)
        if self._status_slots is not None:          # (the contract lacks some of STATUS_ROLES)
            values = [values[k] for k in self._status_slots]
        for msg in self._status_encoder(values):
            self.send(msg)
        self._send_now = False
