"""Operator requests to the ECU (issue 19, item 4): what the ECU takes, and which answer is whose.

- the ECU takes requests at least 100 ms apart (BENCH_REQUEST's GenMsgDelayTime): one closer to the last
  it took is answered REFUSED_TOO_SOON on the bus and does nothing; an E-stop is never refused; a flood
  of 500 valid frames in one second is taken at most once per 100 ms;
- a START while one is under way (its approach and its cycle) is refused, REFUSED_CYCLE_RUNNING; one
  after the cycle has finished is taken;
- a client takes only the answer to its own frame (the ECU echoes the client's number): a stale answer
  of another client with the same code and counter never answers its request; two clients, each a new
  process with its counter from 0, each get their own answer, the second sent again once the spacing
  has passed;
- an E-stop leaves before the client reads anything, even with its receive buffer full (a client open
  for minutes): the E-stop frame is the client's first operation on the bus, and how long after the call
  it left is printed (`python -m exhil.benchmarks.estop` measures it as a benchmark).

The Zenoh path through the same rules: hil_tests/test_telemetry_process.py and test_command_access.py.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

import can
import pytest

from dbc.codec import BusContract, choice_table
from exhil_lib.frames import CanFrame
from exhil_lib.profile import BusSpec, load_profile

PROFILE = load_profile("bench")
PERIOD = PROFILE.timing.period


class _Bench:
    """An EcuNode stepped by the test on a virtual bus, a tool that sends request frames with its own
    contract (its own counter) and reads the ECU's status frames back off the bus."""

    def __init__(self, channel: str):
        from ecu_sim.node import EcuNode
        self.profile = PROFILE.with_bus(BusSpec.parse(f"virtual:{channel}"))
        self.contract = BusContract.from_profile(self.profile)
        self.ecu_bus, self.tool_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
        self.ecu = EcuNode(self.ecu_bus, self.contract, self.profile)
        self.tool = BusContract.from_profile(self.profile)
        self.codes = choice_table(self.tool, "bench.request")
        self.names = {v: k for k, v in self.codes.items()}
        self.results = {v: k for k, v in choice_table(self.tool, "ecu.request_result").items()}
        self._ecu_message = self.tool.message_for_role("ecu.mode")

    def send(self, name: str, client: int = 7) -> None:
        for m in self.tool.encode_roles({"bench.request": self.codes[name], "bench.argument": 0, "bench.client": client}, CanFrame.build):
            self.tool_bus.send(m)

    def echo(self) -> tuple:
        """(request, counter, client, result) of the last ECU status on the bus."""
        last = None
        while (m := self.tool_bus.recv(0.0)) is not None:
            f = self.tool.decode(m)
            if f is not None and f.valid and f.message == self._ecu_message:
                last = f.values
        assert last is not None, "no ECU status on the bus"
        return (self.names.get(int(last["ecu.request_code"])), int(last["ecu.request_counter"]),
                int(last["ecu.request_client"]), self.results[int(last["ecu.request_result"])])

    def close(self) -> None:
        self.ecu_bus.shutdown()
        self.tool_bus.shutdown()


@contextlib.contextmanager
def _bench(name: str):
    b = _Bench(f"requests-{name}-{os.getpid()}")
    try:
        yield b
    finally:
        b.close()


# ---------------------------------------------------------------------------- the ECU's rules
def test_a_request_too_soon_is_refused_on_the_bus_and_an_estop_never_is():
    """Before the fix 500 valid frames in under a second were all taken."""
    with _bench("spacing") as b:
        b.send("MODE_MANUAL")
        b.ecu.step(0.0)
        assert b.ecu.mode == "MANUAL" and b.echo() == ("MODE_MANUAL", 0, 7, "DONE")
        b.send("MODE_OFF")                              # 1 ms later: too soon, nothing done
        b.ecu.step(0.001)
        assert b.ecu.mode == "MANUAL" and b.echo() == ("MODE_OFF", 1, 7, "REFUSED_TOO_SOON")
        b.send("ESTOP")                                 # an E-stop: at once, whatever came before
        b.ecu.step(0.002)
        assert b.ecu.mode == "ESTOP" and b.echo() == ("ESTOP", 2, 7, "DONE")
        b.send("ESTOP")                                 # and again 1 ms later: never refused
        b.ecu.step(0.003)
        assert b.echo() == ("ESTOP", 3, 7, "DONE")
        b.send("RESET")                                 # 47 ms after the E-stop it took: too soon
        b.ecu.step(0.050)
        assert b.ecu.mode == "ESTOP" and b.ecu.reset_seq == 0 and b.echo()[3] == "REFUSED_TOO_SOON"
        b.send("RESET")                                 # 101 ms after it: taken
        b.ecu.step(0.104)
        assert b.ecu.mode == "OFF" and b.ecu.reset_seq == 1 and b.echo() == ("RESET", 5, 7, "DONE")


def test_a_flood_of_valid_requests_is_taken_at_most_once_per_spacing():
    with _bench("flood") as b:
        taken = 0
        for k in range(500):                            # 500 frames in 1 s, each valid (CRC, counter)
            b.send("MODE_MANUAL" if k % 2 == 0 else "MODE_OFF")
            b.ecu.step(k * 0.002)
            taken += b.echo()[3] == "DONE"
        modes = [text for _, text in b.ecu.events if "->" in text]
        assert 9 <= taken <= 10 and len(modes) <= 10, (taken, modes)


def _short_scenario(tmp_path) -> str:
    """The first phase of S1 (2.6 s) as a scenario of its own: a cycle that ends soon."""
    p = tmp_path / "short.toml"
    p.write_text('name = "short"\nduration = 2.6\nvia_velocities = "smooth"\n'
                 "[start]\nt = 0.0\njoints_deg = [22.3, -64.0, 6.5]\n"
                 '[[phases]]\nname = "contacting"\nwaypoints = [\n'
                 "  { t = 0.65, joints_deg = [18.9, -60.6, 7.2] },\n"
                 "  { t = 1.95, joints_deg = [5.9, -46.1, 10.4] },\n"
                 "  { t = 2.60, joints_deg = [2.8, -42.0, 11.2] },\n]\n")
    return str(p)


def test_a_start_while_one_is_under_way_is_refused_and_one_after_the_cycle_is_taken(tmp_path):
    """In lockstep on the embedded bus, the operator's requests through the ECU's rules (as a bench request
    frame or a Zenoh request reaches them). Before the fix two STARTs 84 ms apart both started a cycle: the
    gateway ran the second after the first."""
    from exhil.running import run as run_mod
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep

    out: dict = {}
    phases: list[str] = []

    def on_tick(t, plant, ecu, gw):
        k = round(t / PERIOD)
        if not phases or phases[-1] != gw.sequencer.phase:
            phases.append(gw.sequencer.phase)
        if k == 20:
            out["auto"] = ecu.operator_request("MODE_AUTO", t)
        elif k == 200:
            out["start"] = ecu.operator_request("START_CYCLE", t)
        elif k == 284:
            out["again 84 ms later"] = ecu.operator_request("START_CYCLE", t)
        elif k == 1500:
            out["during the cycle"] = (gw.sequencer.phase, ecu.operator_request("START_CYCLE", t))
        if gw.sequencer.phase == "done" and "done at" not in out:
            out["done at"] = k
        elif "done at" in out and k == out["done at"] + 50:
            out["after the cycle"] = ecu.operator_request("START_CYCLE", t)
            out["cycle_seq"] = ecu.cycle_seq

    orig = run_mod.build_ecu
    run_mod.build_ecu = lambda bus, profile, **kw: orig(bus, profile, autostart=False)
    try:
        cfg = RunConfig(scenario=_short_scenario(tmp_path))
        gw, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), on_tick=on_tick, max_time=3.4)
    finally:
        run_mod.build_ecu = orig
    assert out["auto"] == "DONE" and out["start"] == "DONE", out
    assert out["again 84 ms later"] == "REFUSED_TOO_SOON", out
    assert out["during the cycle"] == ("cycle", "REFUSED_CYCLE_RUNNING"), out
    assert out["after the cycle"] == "DONE" and out["cycle_seq"] == 2, out
    assert phases[:3] == ["idle", "cycle", "done"] and phases[3:] and phases[-1] in ("approach", "cycle"), \
        phases                                                      # one cycle, then the second START's


# ---------------------------------------------------------------------------- whose answer
def _fake_ecu_status(bus, contract, echo: tuple, stop: threading.Event) -> threading.Thread:
    """ECU status frames every 10 ms that echo `echo` = (request, counter, client, result)."""
    codes = choice_table(contract, "bench.request")
    results = choice_table(contract, "ecu.request_result")
    values = {"ecu.mode": choice_table(contract, "ecu.mode")["OFF"], "ecu.request_code": codes[echo[0]],
              "ecu.request_counter": echo[1], "ecu.request_client": echo[2], "ecu.request_result": results[echo[3]]}

    def run():
        while not stop.is_set():
            for m in contract.encode_roles(values, CanFrame.build):
                bus.send(m)
            time.sleep(0.01)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_a_stale_answer_of_another_client_never_answers_a_new_request():
    """Another client's RESET, counter 0, answered DONE, is what the ECU's status still shows (the ECU has
    not handled this one: lost, or not yet). A new client's first RESET has the same code and counter 0.
    Before the fix it took that answer for its own."""
    from ecu_sim.client import EcuClient
    channel = f"requests-stale-{os.getpid()}"
    profile = PROFILE.with_bus(BusSpec.parse(f"virtual:{channel}"))
    contract = BusContract.from_profile(profile)
    for echoed_client, accepted in ((4242, False), (777, True)):     # another client's answer, then its own
        stop = threading.Event()
        ecu_bus = can.Bus(interface="virtual", channel=channel)
        try:
            with EcuClient(profile, client_id=777) as client:
                th = _fake_ecu_status(ecu_bus, contract, ("RESET", 0, echoed_client, "DONE"), stop)
                r = client.request("reset", wait=0.3)
                stop.set()
                th.join(5)
        finally:
            ecu_bus.shutdown()
        assert r.accepted is accepted, (echoed_client, r.message)
        if not accepted:
            assert "did not answer this request" in r.message, r.message


def test_two_clients_each_get_their_own_answer_and_the_spacing_is_kept():
    """Two terminals, each a new client with its counter from 0, a RESET each 20 ms apart; then one client's
    two requests back to back. The ECU ticks in a thread of the test (1 ms)."""
    from ecu_sim.client import EcuClient
    from ecu_sim.node import EcuNode
    channel = f"requests-two-{os.getpid()}"
    profile = PROFILE.with_bus(BusSpec.parse(f"virtual:{channel}"))
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    ecu = EcuNode(ecu_bus, BusContract.from_profile(profile), profile)
    stop = threading.Event()

    def tick():
        t0 = time.monotonic()
        while not stop.is_set():
            ecu.step(time.monotonic() - t0)
            time.sleep(0.001)
    th = threading.Thread(target=tick, daemon=True)
    th.start()
    answers = {}
    try:
        with EcuClient(profile) as a, EcuClient(profile) as b:
            assert a.client_id != b.client_id and 0 not in (a.client_id, b.client_id)

            def ask(name, client, action):
                answers[name] = (client.request(action, wait=1.0), time.monotonic())
            ta = threading.Thread(target=ask, args=("A", a, "reset"))
            tb = threading.Thread(target=ask, args=("B", b, "reset"))
            ta.start()
            time.sleep(0.02)
            tb.start()
            ta.join(5)
            tb.join(5)
            t0 = time.monotonic()
            first, second = a.request("manual", wait=1.0), a.request("off", wait=1.0)
            back_to_back = time.monotonic() - t0
    finally:
        stop.set()
        th.join(5)
        ecu_bus.shutdown()
    (ra, _), (rb, _) = answers["A"], answers["B"]
    assert ra.accepted and rb.accepted, (ra.message, rb.message)
    assert ecu.reset_seq == 2                                       # both RESETs done, each once
    assert first.accepted and second.accepted and ecu.mode == "OFF", (first.message, second.message)
    assert back_to_back >= 0.1                                      # the client kept the spacing itself


# ---------------------------------------------------------------------------- an E-stop leaves first
def test_an_estop_leaves_before_the_client_reads_anything_even_with_a_full_receive_buffer():
    """A client open, unread, while the bus carried 20 000 frames: its socket is full (as a terminal's
    open for minutes). Before the fix it read all of that before sending the E-stop: 200-290 ms late on
    a busy bench, 60-240 ms here (python -m exhil.benchmarks.estop). Now the E-stop is its first operation."""
    from ecu_sim.client import EcuClient
    from exhil.benchmarks.estop import _queued
    from exhil_lib.busio import open_bus
    port = 44000 + os.getpid() % 1000
    spec = BusSpec.parse(f"udp_multicast:239.74.19.{os.getpid() % 200 + 20}:{port}")
    profile = PROFILE.with_bus(spec)
    contract = BusContract.from_profile(profile)
    ops: list[str] = []
    with EcuClient(profile) as client:
        sender = open_bus(spec)
        try:
            frame = contract.encode_roles({"boom.position": 0.1, "boom.sensor_status": 0}, CanFrame.build)[0]
            for _ in range(20_000):
                sender.send(frame)
        finally:
            sender.shutdown()
        queued = _queued(client.bus)
        assert queued is not None and queued > 1_000_000, queued        # the backlog is really there
        listener = can.Bus(interface="udp_multicast", channel=spec.channel, port=port)
        try:
            send, recv = client.bus.send, client.bus.recv
            client.bus.send = lambda *a, **k: (ops.append("send"), send(*a, **k))[1]
            client.bus.recv = lambda *a, **k: (ops.append("recv"), recv(*a, **k))[1]
            t_call = time.time()
            client.request("estop", wait=0.05)
            request_id = contract.frame_id("bench.request")
            stamp = None
            end = time.monotonic() + 5
            while stamp is None and time.monotonic() < end:
                m = listener.recv(0.5)
                if m is not None and m.arbitration_id == request_id:
                    stamp = m.timestamp
        finally:
            listener.shutdown()
    assert ops and ops[0] == "send", ops[:5]
    assert stamp is not None, "the E-stop frame never reached the bus"
    leaves = stamp - t_call
    print(f"\nthe E-stop left {leaves * 1000:.2f} ms after the call, its client's socket holding {queued} bytes")
    assert leaves < 0.05


# ---------------------------------------------------------------------------- the autostart
class _StandbyGateway:
    """A gateway on the bench's bus that stands by (STANDBY in its status every 10 ms) and takes no START
    unless told: what the ECU sees of a gateway that read the START as its first ECU frame after a
    startup stall (it took it for one made before it joined, and ignores it)."""

    def __init__(self, b: _Bench):
        self.b = b
        self.states = {k: v for k, v in choice_table(b.tool, "gateway.state").items()}
        self.state = "STANDBY"

    def step(self, k: int) -> None:
        if k % 10 == 0:
            for m in self.b.tool.encode_roles({"gateway.state": self.states[self.state], "gateway.fault": 0,
                                               "gateway.cycle_time": 0.0}, CanFrame.build):
                self.b.tool_bus.send(m)


def _autostart_ticks(b: _Bench, gateway: _StandbyGateway, seconds: float, start_k: int = 0, on_tick=None) -> int:
    for k in range(start_k, start_k + int(round(seconds / PERIOD))):
        gateway.step(k)
        if on_tick is not None:
            on_tick(k)
        b.ecu.step(k * PERIOD)
        while b.tool_bus.recv(0.0) is not None:       # the ECU's own status frames: not read here
            pass
    return start_k + int(round(seconds / PERIOD))


def test_an_autostart_makes_its_start_again_when_the_gateway_never_took_it_and_gives_up_after_three():
    """Two benches started at once on a loaded host: the ECU's START came as the gateway's first ECU frame
    after its 0.55 s startup stall, the gateway took it for one made before it joined, and the run ended
    'no START from the ECU' (before the fix the autostart made one START only). Now it makes it again once
    it lapses (1 s untaken), while the gateway stands by, at most three times."""
    from ecu_sim.node import AUTOSTART_TRIES, START_TAKE_TIMEOUT
    with _bench("autostart") as b:
        b.ecu.autostart = b.ecu._autostart_pending = True
        gateway = _StandbyGateway(b)
        k = _autostart_ticks(b, gateway, 0.1)
        assert b.ecu.mode == "AUTO" and b.ecu.cycle_seq == 1          # AUTO, then the first START
        k = _autostart_ticks(b, gateway, START_TAKE_TIMEOUT + 0.05, k)
        assert b.ecu.cycle_seq == 2, "the untaken START was not made again once it lapsed"
        _autostart_ticks(b, gateway, 4.0, k)
        assert b.ecu.cycle_seq == AUTOSTART_TRIES == 3, f"{b.ecu.cycle_seq} STARTs: the autostart must give up"


def test_an_autostart_whose_start_the_gateway_took_makes_no_other_and_an_estop_ends_it():
    from ecu_sim.node import START_TAKE_TIMEOUT
    with _bench("autostart-taken") as b:
        b.ecu.autostart = b.ecu._autostart_pending = True
        gateway = _StandbyGateway(b)
        k = _autostart_ticks(b, gateway, 0.1)
        gateway.state = "ACTIVE"                                      # it took the START: its approach
        k = _autostart_ticks(b, gateway, 0.2, k)
        gateway.state = "STANDBY"                                     # ... aborted, or the cycle over
        _autostart_ticks(b, gateway, 3 * START_TAKE_TIMEOUT, k)
        assert b.ecu.cycle_seq == 1, "an autostart runs one cycle: the gateway took the first START"
    with _bench("autostart-estop") as b:
        b.ecu.autostart = b.ecu._autostart_pending = True
        gateway = _StandbyGateway(b)
        k = _autostart_ticks(b, gateway, 0.1)
        assert b.ecu.cycle_seq == 1
        b.send("ESTOP")
        k = _autostart_ticks(b, gateway, 0.2, k)
        assert b.ecu.mode == "ESTOP"
        b.send("RESET")
        k = _autostart_ticks(b, gateway, 0.2, k)
        assert b.ecu.mode == "OFF"
        _autostart_ticks(b, gateway, 3 * START_TAKE_TIMEOUT, k)
        assert b.ecu.mode == "OFF" and b.ecu.cycle_seq == 1, "after an E-stop only the operator starts the machine"
