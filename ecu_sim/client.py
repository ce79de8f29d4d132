"""Talking to the machine ECU from a program or the CLI (`exhil ecu estop`, ...).

    with EcuClient(profile) as ecu:
        print(ecu.request("auto").message)      # or "manual", "off", "estop", "reset", "start", "stop"
        print(ecu.status())

Requests go out as bench request frames (role bench.request), E2E protected like every frame, each with
this client's own number (role bench.client, drawn at random when the client is made). The ECU echoes
the last request it handled (its code, counter and client) with what it did (role ecu.request_result),
so `request()` tells apart a request done, one refused (and why), one the ECU never received, and an ECU
that is not on the bus, and never takes another client's answer (or an old one) for its own.

An E-stop is sent before anything is read: the frame leaves within a send of the call, however long the
client has been open and however much has queued up on its socket meanwhile. The ECU takes requests at
least 100 ms apart (the frame's GenMsgDelayTime; E-stops apart): the client keeps that spacing between
its own requests, and one the ECU refused as too soon (another client's came just before) is sent again
once the spacing has passed, within the wait.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass

from dbc.codec import BusContract, choice_table
from ecu_sim.node import REQUEST_MIN_SPACING
from exhil_lib.busio import bus_traits, open_bus
from exhil_lib.errors import BadValue
from exhil_lib.frames import CanFrame

ACTIONS = {"off": "MODE_OFF", "manual": "MODE_MANUAL", "auto": "MODE_AUTO", "estop": "ESTOP",
           "reset": "RESET", "start": "START_CYCLE", "stop": "STOP_CYCLE"}

WHY = {"REFUSED_ESTOP_LATCHED": "the E-stop is latched: RESET first",
       "REFUSED_NO_GATEWAY": "no fresh gateway heartbeat (is the gateway running?)",
       "REFUSED_NOT_AUTO": "the ECU is not in AUTO",
       "UNKNOWN_REQUEST": "the ECU does not know this request",
       "REFUSED_TOO_SOON": f"another request came less than {REQUEST_MIN_SPACING * 1000:.0f} ms before it "
                           f"(another operator?)",
       "REFUSED_CYCLE_RUNNING": "a dig cycle is under way (its approach or the cycle): stop it, or wait for "
                                "its end"}

SPACING_MARGIN = 0.005      # s beyond the ECU's minimum spacing: its tick is 1 ms, its clock not ours


@dataclass
class RequestResult:
    accepted: bool
    message: str
    status: dict | None
    result: str | None = None          # the ECU's answer (role ecu.request_result), None if none came


class EcuClient:
    def __init__(self, profile, bus=None, *, client_id: int | None = None):
        self.contract = BusContract.from_profile(profile)
        self._own_bus = bus is None
        roles = [r for r in ("ecu.mode", "gateway.state") if self.contract.has_role(r)]
        self.bus = bus or open_bus(profile.bus, can_filters=self.contract.can_filters(roles))
        self._accept = bus_traits(self.bus).accept
        self.requests = choice_table(self.contract, "bench.request")
        self.modes = {v: k for k, v in choice_table(self.contract, "ecu.mode").items()}
        self.results = {v: k for k, v in choice_table(self.contract, "ecu.request_result").items()} \
            if self.contract.has_role("ecu.request_result") else {}
        self.gw_states = {v: k for k, v in choice_table(self.contract, "gateway.state").items()} \
            if self.contract.has_role("gateway.state") else {}
        self.gw_faults = {v: k for k, v in choice_table(self.contract, "gateway.fault").items()} \
            if self.contract.has_role("gateway.fault") else {}
        self._ecu_message = self.contract.message_for_role("ecu.mode")
        self._gw_message = self.contract.message_for_role("gateway.state") if self.gw_states else None
        self._request_codec = self.contract.codec_for_role("bench.request")
        # this client's own number in its frames (never 0: the ECU's echo of a request that came another way)
        self._sends_client = self.contract.has_role("bench.client")
        self.client_id = (client_id or 1 + secrets.randbelow(0xFFFF)) if self._sends_client else 0
        self._echoes_client = self._sends_client and self.contract.has_role("ecu.request_client")
        self._last_sent = -float("inf")        # monotonic time of this client's last request frame
        self._sent_wall = 0.0                  # ... and its wall-clock time (the kernel's receive stamps)
        self.gateway: dict | None = None       # the gateway's last status seen while reading

    def __enter__(self) -> "EcuClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._own_bus:
            self.bus.shutdown()

    def send(self, action: str, argument: int = 0) -> tuple[int, int]:
        """Send one request frame; returns its (request code, counter)."""
        name = ACTIONS.get(action, action)
        if name not in self.requests:
            raise BadValue(f"unknown ECU request {action!r}; known: {', '.join(ACTIONS)}")
        code = self.requests[name]
        counter = self._request_codec.tx_counter
        values = {"bench.request": code, "bench.argument": argument}
        if self._sends_client:
            values["bench.client"] = self.client_id
        for msg in self.contract.encode_roles(values, CanFrame.build):
            self.bus.send(msg, timeout=0.1)
        self._last_sent = time.monotonic()
        self._sent_wall = time.time()
        return code, counter

    def _read_status(self, timeout: float, since: float = 0.0) -> dict | None:
        """The next ECU status within `timeout` (gateway status frames read meanwhile are kept); frames
        received before `since` (wall-clock time, as the kernel stamps them) are passed over unread."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            msg = self.bus.recv(left)
            if msg is None:
                return None
            if 0.0 < msg.timestamp < since:
                continue                          # queued before the request left: it answers nothing
            if self._accept is not None and (msg.arbitration_id, msg.is_extended_id) not in self._accept:
                continue                          # not the ECU's or the gateway's status (unfiltered backends)
            frame = self.contract.decode(msg)
            if frame is None or not frame.valid:
                continue
            v = frame.values
            if frame.message == self._gw_message:
                self.gateway = {"state": self.gw_states.get(int(v["gateway.state"]), str(v["gateway.state"])),
                                "fault": self.gw_faults.get(int(v.get("gateway.fault", 0)), str(v.get("gateway.fault")))}
                continue
            if frame.message != self._ecu_message:
                continue
            out = {"mode": self.modes.get(int(v["ecu.mode"]), str(v["ecu.mode"])),
                   "enable": bool(v.get("ecu.enable", 0)), "estop": bool(v.get("ecu.estop", 0)),
                   "gateway_alive": bool(v.get("ecu.gateway_alive", 0)),
                   "reset_seq": int(v.get("ecu.reset_seq", 0)), "cycle_seq": int(v.get("ecu.cycle_seq", 0)),
                   "cycle_request": bool(v.get("ecu.cycle_request", 0))}
            if "ecu.request_result" in v:
                out["last_request"] = {"code": int(v["ecu.request_code"]), "counter": int(v["ecu.request_counter"]),
                                       "client": int(v.get("ecu.request_client", 0)),
                                       "result": self.results.get(int(v["ecu.request_result"]), "NONE")}
            return out

    def _discard_backlog(self, limit: int = 100_000) -> None:
        for _ in range(limit):
            if self.bus.recv(0.0) is None:
                return

    def status(self, timeout: float = 1.0) -> dict | None:
        """The ECU's status (and the gateway's, if it was heard meanwhile); None if the ECU is silent."""
        self._discard_backlog()                   # the present status, not one queued up since the client opened
        st = self._read_status(timeout)
        if st is not None:
            end = time.monotonic() + 0.05               # the gateway's status comes every 10 ms
            while self._gw_message is not None and self.gateway is None and time.monotonic() < end:
                self._read_status(end - time.monotonic())
            if self.gateway is not None:
                st["gateway"] = dict(self.gateway)
        return st

    def request(self, action: str, argument: int = 0, wait: float = 1.0) -> RequestResult:
        """Send one request and wait up to `wait` s for the ECU's answer to it. An E-stop leaves at once."""
        name = ACTIONS.get(action, action)
        if name not in self.requests:
            raise BadValue(f"unknown ECU request {action!r}; known: {', '.join(ACTIONS)}")
        if not self.results:                      # a profile without the ECU's answer: judge by its state
            return self._request_by_state(name, argument, wait)
        end = time.monotonic() + wait
        if name != "ESTOP":                       # this client's own requests keep the ECU's spacing
            self._sleep_until(min(self._last_sent + REQUEST_MIN_SPACING + SPACING_MARGIN, end))
        last = None
        while True:
            code, counter = self.send(name, argument)
            too_soon = False
            while time.monotonic() < end:
                st = self._read_status(end - time.monotonic(), since=self._sent_wall - 0.001)
                if st is None:
                    break
                last = st
                echo = st.get("last_request", {})
                if not self._answers(echo, code, counter):
                    continue                      # an older answer, or another client's
                result = echo["result"]
                if result == "DONE":
                    return RequestResult(True, f"ECU: {name} done (mode {st['mode']})", st, result)
                if result == "REFUSED_TOO_SOON":
                    too_soon = True               # another client's request was taken just before
                    break
                return RequestResult(False, f"ECU: {name} refused: {WHY.get(result, result)} "
                                            f"(mode {st['mode']})", st, result)
            again = self._last_sent + REQUEST_MIN_SPACING + SPACING_MARGIN
            if not too_soon or again >= end:
                break
            self._sleep_until(again)              # the spacing has passed: send it again (its next counter)
        if too_soon:
            return RequestResult(False, f"ECU: {name} refused: {WHY['REFUSED_TOO_SOON']} (mode {last['mode']})",
                                 last, "REFUSED_TOO_SOON")
        if last is None:
            return RequestResult(False, f"ECU: no answer to {name} within {wait} s (is the ECU on the bus "
                                        f"{self.bus.channel_info}?)", None)
        return RequestResult(False, f"ECU: {name} not acknowledged within {wait} s: the ECU is on the bus "
                                    f"(mode {last['mode']}) but did not answer this request (lost, or rejected "
                                    f"by its E2E check)", last)

    def _answers(self, echo: dict, code: int, counter: int) -> bool:
        """The ECU's echo is its answer to this client's frame (code, counter and, where the contract
        has it, this client's number)."""
        return (echo.get("code") == code and echo.get("counter") == counter and echo.get("result", "NONE") != "NONE"
                and (not self._echoes_client or echo.get("client") == self.client_id))

    @staticmethod
    def _sleep_until(t: float) -> None:
        left = t - time.monotonic()
        if left > 0:
            time.sleep(left)

    def _request_by_state(self, name: str, argument: int, wait: float) -> RequestResult:
        before = None
        if name == "ESTOP":
            self.send(name, argument)             # first: an E-stop waits for nothing
        else:
            self._discard_backlog()
            before = self._read_status(min(wait, 0.2))
            self.send(name, argument)
        end = time.monotonic() + wait
        last = None
        while time.monotonic() < end:
            st = self._read_status(end - time.monotonic(), since=self._sent_wall - 0.001)
            if st is None:
                break
            last = st
            if _done(name, before, st):
                return RequestResult(True, f"ECU: {name} done (mode {st['mode']})", st)
        if last is None:
            return RequestResult(False, f"ECU: no answer to {name} within {wait} s (is the ECU on the bus?)", None)
        return RequestResult(False, f"ECU: {name} did not take effect within {wait} s (mode {last['mode']}, "
                                    f"estop {last['estop']}, gateway alive {last['gateway_alive']})", last)


def _done(name: str, before: dict | None, st: dict) -> bool:
    if name == "ESTOP":
        return st["mode"] == "ESTOP"
    if name == "RESET":
        return before is not None and st["reset_seq"] != before["reset_seq"]
    if name == "START_CYCLE":
        return before is not None and st["cycle_seq"] != before["cycle_seq"]
    target = {"MODE_OFF": "OFF", "MODE_MANUAL": "MANUAL", "MODE_AUTO": "AUTO", "STOP_CYCLE": "MANUAL"}.get(name)
    return target is not None and st["mode"] == target
