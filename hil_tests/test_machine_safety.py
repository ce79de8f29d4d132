"""Who may move the machine, the machine's side (issue 19): a late joiner reads the present, the E-stop as a
machine has it, commands nobody sent.

- a node's inbox drops what queued before its loop by the frames' receive times (the kernel's), counts the
  kernel's drops, reads everything that arrived before a late tick, and its receivers start new sequences
  after a backlog as after a silence;
- a gateway stalled 2 s before its loop and 2 s in it, three CPU hogs beside it, latches nothing and says
  what it dropped; its frame log carries receive times;
- the hardwired enable chain: the ECU's enable output (a wire, not a frame) cuts the valves' supply in
  every mode but AUTO, and when the ECU is dead or was never there;
- the gateway latches FOREIGN_SENDER on a frame on its own identifiers that it did not send; the valves
  say NEUTRAL_TWO_SENDERS when two senders interleave on their command identifier;
- a forger on the bus in ESTOP and in OFF moves no cylinder beyond the sag of neutral valves;
- (the fault matrix's judge: test_fault_judge.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.codec import BusContract, choice_table
from exhil_lib.busio import Inbox, kernel_drops, open_bus
from exhil_lib.enable_chain import SafetySpec, valve_supply, wire_dir, wire_name
from exhil_lib.errors import BadValue
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import BusSpec, load_profile
from exhil.run import ECU_READS, GATEWAY_READS, PLANT_READS, RunConfig, build_ecu, build_gateway, build_plant, open_node_bus

ROOT = Path(__file__).resolve().parent.parent
PROFILE = load_profile("bench")
PERIOD = PROFILE.timing.period
RELAXED = ["--timing=sensor_timeout=0.25", "--timing=valve_timeout=0.1", "--timing=heartbeat_timeout=0.3",
           "--timing=overrun_streak=1000", "--timing=max_counter_delta=15"]
ENABLED = {f"{j}.valve_command": 0.8 for j in JOINTS} | {f"{j}.valve_enable": 1 for j in JOINTS}


def _udp(n: int) -> BusSpec:
    return BusSpec.parse(f"udp_multicast:239.74.179.{n}:{44790 + n}")


def _positions(contract, n=1):
    out = []
    for k in range(n):
        out += contract.encode_roles({"arm.position": 0.3 + 1e-5 * k, "arm.sensor_status": 0}, CanFrame.build)
    return out


# ---------------------------------------------------------------------------- the inbox
def test_a_late_tick_reads_everything_that_arrived_before_it():
    """A gateway whose deadline has passed when it comes to read (a starved host) still reads every frame
    queued before its tick. Before the fix it read nothing then: a starved gateway fell behind its own
    socket and acted on an E-stop 3 valve frames late (the lifecycle failure of a slow fresh-clone run)."""
    spec = _udp(1)
    rx, tx = open_bus(spec), open_bus(spec)
    try:
        seen = []
        inbox = Inbox(rx, BusContract.from_profile(PROFILE), lambda f, m, now: seen.append(now))
        inbox.use_receive_times(True)
        for m in _positions(BusContract.from_profile(PROFILE), 50):
            tx.send(m)
        time.sleep(0.05)
        clock = time.monotonic
        t0 = clock()
        n = inbox.read_until(t0 - 0.001, clock, lambda: clock() - t0)      # the deadline already passed
        assert n == 50 and len(seen) == 50
        assert all(s < 0 for s in seen)          # stamped with when they arrived: before this call
    finally:
        rx.shutdown()
        tx.shutdown()


def test_a_discard_drops_what_queued_by_receive_time_and_counts_the_kernels_drops():
    """Everything received before the discard is dropped unread however many frames it is, and the
    kernel's own drops at the socket (its receive buffer overflowed) are counted apart: the two add up to
    what was sent. The first frame after the discard starts a new sequence."""
    import socket
    spec = _udp(2)
    rx, tx = open_bus(spec), open_bus(spec)
    try:
        s = socket.socket(fileno=os.dup(rx.fileno()))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 * 1024)     # small: the kernel must drop
        s.close()
        resynced = []
        contract = BusContract.from_profile(PROFILE)
        inbox = Inbox(rx, contract, lambda f, m, now: None)
        inbox.on_backlog_dropped = lambda: resynced.append(True)
        before = kernel_drops(rx)
        sent = 3000
        for m in _positions(contract, sent):
            tx.send(m)
        time.sleep(0.1)
        n = inbox.discard_pending()
        assert inbox.drops_at_start - before > 0, "the kernel dropped nothing: the test shows nothing"
        assert n + inbox.drops_at_start - before == sent
        assert resynced == [True]
        assert inbox._recv(0.0) is None          # nothing stale left
    finally:
        rx.shutdown()
        tx.shutdown()


def _gateway(spec: BusSpec, **timing):
    profile = dataclasses.replace(PROFILE, timing=dataclasses.replace(PROFILE.timing, **timing)).with_bus(spec)
    bus = open_node_bus(profile, GATEWAY_READS)
    gw = build_gateway(bus, profile, RunConfig(mode="realtime"))
    from exhil_lib.clock import RealTimeClock
    clock = RealTimeClock(PERIOD)
    gw.use_clock(clock)
    clock.start()
    return gw, bus, clock


@pytest.mark.parametrize("stalled", [False, True], ids=["gateway ticking", "gateway stalled"])
def test_a_counter_gap_after_a_stall_of_the_gateway_is_a_new_sequence_not_a_fault(stalled):
    """The same counter gap (5 frames lost) 0.12 s after the last frame: a fault (E2E_SEQUENCE) while the
    gateway ticks all along; a new sequence when the gateway itself was stalled all that time (it sent
    nothing for longer than its valves wait: they are at neutral, and the frames were lost in its own
    socket, whose buffer a stall fills), as after a silence. Before the fix both were a fault."""
    spec = _udp(3 + stalled)
    gw, bus, clock = _gateway(spec, sensor_timeout=0.25, valve_timeout=0.1, max_counter_delta=1)
    tx = open_bus(spec)
    try:
        contract = BusContract.from_profile(PROFILE)
        codec = contract.codec_for_role("arm.position")

        gw.inbox.last_tick = clock.now()          # its loop has begun (NodeRuntime.run)

        def tick():                     # what its loop does: read, then the tick's time is the last tick's
            now = clock.now()
            gw.inbox.drain(now)
            gw.inbox.last_tick = now
        for k in range(10):
            tx.send(codec.encode({"arm.position": 0.3, "arm.sensor_status": 0}, CanFrame.build))
            time.sleep(0.001)
            tick()
        end = time.monotonic() + 0.12                                  # inside the sensor timeout
        while time.monotonic() < end:
            time.sleep(0.001)
            if not stalled:
                tick()
        codec.tx_counter = (codec.tx_counter + 5) & 15                 # 5 frames lost
        tx.send(codec.encode({"arm.position": 0.3, "arm.sensor_status": 0}, CanFrame.build))
        time.sleep(0.002)
        gw.inbox.drain(clock.now())
        assert gw.supervisor.fault.name == ("NONE" if stalled else "E2E_SEQUENCE"), gw.supervisor.fault_reason
        assert (gw.inbox.backlog_frames > 0) == stalled
    finally:
        bus.shutdown()
        tx.shutdown()


# ---------------------------------------------------------------------------- a late, stalled gateway
def _spawn(log: Path, *argv, **kw) -> subprocess.Popen:
    from exhil.run import _die_with_parent
    return subprocess.Popen([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, stdout=open(log, "w"),
                            stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent, **kw)


def _stop(*procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def _hogs(n: int) -> list[subprocess.Popen]:
    from exhil.run import _die_with_parent
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_die_with_parent) for _ in range(n)]


def _wait_line(path: Path, text: str, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.01)
    return False


@pytest.mark.slow
def test_a_gateway_stalled_before_and_in_its_loop_latches_nothing_and_says_what_it_dropped(tmp_path):
    """Plant and ECU running in their own processes (udp_multicast, real time), three CPU hogs beside them.
    A gateway is stopped (SIGSTOP) for 2 s once it reports its bus open, continued, then stopped again for
    2 s in its loop (longer than its socket's buffer holds: the kernel drops frames in both). It latches
    no fault, with a counter check that takes no lost frame (max_counter_delta 1); its report says how many
    frames it dropped as stale and how many the kernel dropped before and in its loop; its frame log stamps
    every frame with its receive time. Before the fix the in-loop stall latched E2E_SEQUENCE (the backlog's
    gap read as a jump), the report had no such counts and the log's frames read at start sat on a whole
    second. Costs ~25 s."""
    bus = "udp_multicast:239.74.179.40:44840"
    common = ["--bus", bus, "--mode", "realtime", "--no-telemetry", *RELAXED, "--timing=max_counter_delta=1"]
    hogs = _hogs(3)
    procs = [_spawn(tmp_path / "plant.log", "plant", *common), _spawn(tmp_path / "ecu.log", "ecu", "run", *common)]
    report, log = tmp_path / "gw.json", tmp_path / "gw.log"
    try:
        time.sleep(2.0)
        t_start = time.time()
        gw = _spawn(tmp_path / "gw.out", "--log-level", "info", "gateway", *common, "--forever", "--report",
                    str(report), "--log", str(log))
        procs.append(gw)
        assert _wait_line(tmp_path / "gw.out", "bus open", 60), (tmp_path / "gw.out").read_text()
        os.kill(gw.pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.kill(gw.pid, signal.SIGCONT)
        assert _wait_line(tmp_path / "gw.out", "dropped as stale", 60), (tmp_path / "gw.out").read_text()
        time.sleep(1.0)
        os.kill(gw.pid, signal.SIGSTOP)              # in its loop, longer than its socket's buffer holds
        time.sleep(2.0)
        os.kill(gw.pid, signal.SIGCONT)
        time.sleep(1.0)
        _stop(gw)
        t_end = time.time()
    finally:
        _stop(*procs)
        for h in hogs:
            h.kill()
            h.wait()
    out = (tmp_path / "gw.out").read_text()
    loop = json.loads(report.read_text())["loop"]
    assert loop["faults"]["latched"] == "NONE", (loop["faults"], out[-2000:])
    assert loop["stale_discarded"] > 1000 and loop["receive_times"]
    drops = loop["kernel_drops"]
    assert drops["at_start"] > 0 and drops["in_loop"] > 0, drops
    assert "Traceback" not in out
    from exhil.framelog import read_log
    frames, meta = read_log(log)
    rx = [m.timestamp for m in frames if m.is_rx]
    assert rx and t_start < rx[0] and max(rx) < t_end
    assert rx[0] != int(rx[0])                   # a receive time, not the log's whole-second base
    assert abs(meta["clock_offset"]) > 0          # where the gateway's time 0 lies in the log


# ---------------------------------------------------------------------------- the enable chain
def _machine(channel: str, profile=PROFILE):
    profile = profile.with_bus(BusSpec.parse(f"virtual:{channel}"))
    plant = build_plant(open_node_bus(profile, PLANT_READS), profile, "s1")
    ecu = build_ecu(open_node_bus(profile, ECU_READS), profile, autostart=False)
    sender = can.Bus(interface="virtual", channel=channel)
    from exhil_lib.clock import LockstepClock
    clock = LockstepClock(PERIOD, lambda timeout: True)
    plant.use_clock(clock)
    ecu.use_clock(clock)
    return profile, plant, ecu, sender


def test_the_ecus_enable_output_cuts_the_valves_supply_whatever_the_frames_say():
    """Valve frames with a correct E2E and the enable set, every tick: the spools stay centred while the
    ECU is OFF, follow in AUTO, centre again in ESTOP, and when the ECU stops driving its output (dead:
    after its heartbeat timeout) the supply is cut. The valve nodes themselves take every frame (ACTIVE):
    it is the supply that stops them, as on a machine."""
    profile, plant, ecu, sender = _machine("chain-modes")
    contract, gw = BusContract.from_profile(profile), BusContract.from_profile(profile)
    t, seen = 0.0, {}
    try:
        def ticks(n, with_ecu=True):
            nonlocal t
            spools = []
            for _ in range(n):
                for m in contract.encode_roles(ENABLED, CanFrame.build):
                    sender.send(m)
                for m in gw.encode_roles({"gateway.state": 1}, CanFrame.build):
                    sender.send(m)
                plant.step(t)
                if with_ecu:
                    ecu.step(t)
                spools.append(float(np.max(np.abs(plant.spools))))
                t += PERIOD
            return spools
        seen["OFF"] = ticks(100)
        assert plant.valves[1].state == "ACTIVE"
        assert ecu.request("MODE_AUTO")
        seen["AUTO"] = ticks(20)
        ecu.request("ESTOP")
        seen["ESTOP"] = ticks(20)
        ecu.request("RESET") and ecu.request("MODE_AUTO")
        ticks(20)
        seen["dead"] = ticks(int(profile.timing.heartbeat_timeout / PERIOD) + 20, with_ecu=False)
    finally:
        for b in (plant.bus, ecu.bus, sender):
            b.shutdown()
    assert max(seen["OFF"]) == 0.0
    assert seen["AUTO"][-1] == pytest.approx(0.8)
    assert seen["ESTOP"][2:] == [0.0] * 18                    # the ECU's tick, then the plant's next one
    n_alive = int(profile.timing.heartbeat_timeout / PERIOD)
    assert seen["dead"][n_alive - 5] > 0.5 and seen["dead"][-1] == 0.0
    reasons = [why for _, on, why in plant.supply.events if not on]
    assert any("dead" in r for r in reasons) and any("off" in r for r in reasons)


def test_without_a_wire_the_valves_have_no_supply():
    """A plant whose profile has an enable chain but no ECU drives it (a broken wire, an ECU never
    started): no supply, the spools stay centred. A profile without a chain obeys its frames alone."""
    profile = PROFILE.with_bus(BusSpec.parse("virtual:chain-none"))
    plant = build_plant(open_node_bus(profile, PLANT_READS), profile, "s1")
    free = dataclasses.replace(profile, extra={**profile.extra, "safety": {"enable_chain": "none"}})
    free = free.with_bus(BusSpec.parse("virtual:chain-free"))
    plant_free = build_plant(open_node_bus(free, PLANT_READS), free, "s1")
    senders = [can.Bus(interface="virtual", channel=c) for c in ("chain-none", "chain-free")]
    try:
        from exhil_lib.clock import LockstepClock
        for p in (plant, plant_free):
            p.use_clock(LockstepClock(PERIOD, lambda timeout: True))
        contracts = [BusContract.from_profile(profile) for _ in senders]     # a counter each
        for k in range(50):
            for bus, contract in zip(senders, contracts):
                for m in contract.encode_roles(ENABLED, CanFrame.build):
                    bus.send(m)
            plant.step(k * PERIOD)
            plant_free.step(k * PERIOD)
        assert plant.supply is not None and plant_free.supply is None
        assert float(np.max(np.abs(plant.spools))) == 0.0 and not plant.supply.supplied
        assert float(np.max(np.abs(plant_free.spools))) == pytest.approx(0.8)
    finally:
        for b in (plant.bus, plant_free.bus, *senders):
            b.shutdown()


def test_the_wire_between_processes_fails_safe(tmp_path):
    """Across processes the wire is a small file in shared memory named after the bus: an ECU process
    that drives it powers the valves; killed (SIGKILL: no goodbye) the supply goes once the count stops;
    a graceful end turns it off at once and removes the file."""
    profile = PROFILE.with_bus(_udp(50))
    supply = valve_supply(profile)
    path = wire_dir() / wire_name(profile.bus)
    code = ("import sys, time\nfrom exhil_lib.enable_chain import enable_output\nfrom exhil_lib.profile import load_profile, BusSpec\n"
            f"out = enable_output(load_profile('bench').with_bus(BusSpec.parse({str(profile.bus)!r})))\n"
            "print('up', flush=True)\nend = time.monotonic() + float(sys.argv[1])\n"
            "while time.monotonic() < end:\n    out.drive(True)\n    time.sleep(0.001)\nout.close()\n")

    def watch(seconds):
        states, t0 = [], time.monotonic()
        while time.monotonic() - t0 < seconds:
            states.append(supply.on(time.monotonic()))
            time.sleep(0.001)
        return states
    ecu = subprocess.Popen([sys.executable, "-c", code, "30"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert ecu.stdout.readline().strip() == "up"
        assert watch(0.3)[-1] is True
        ecu.kill()
        ecu.wait()
        after = watch(supply.stale_after + 0.2)
        assert after[0] is True and after[-1] is False          # stale once the count stopped
    finally:
        if ecu.poll() is None:
            ecu.kill()
    ecu = subprocess.Popen([sys.executable, "-c", code, "0.4"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert ecu.stdout.readline().strip() == "up"
    states = watch(0.3)
    ecu.wait(timeout=10)
    end = watch(0.02)
    supply.close()
    assert states[-1] is True and end[-1] is False and not path.exists()


def test_a_profile_safety_table_that_is_wrong_says_so_in_one_line():
    for table, text in (({"enable_chain": "relay"}, "enable_chain"), ({"stale_after": -1}, "stale_after"),
                        ({"enabled_in": "AUTO"}, "enabled_in"), ({"cut": 1}, "not a safety key")):
        profile = dataclasses.replace(PROFILE, extra={**PROFILE.extra, "safety": table})
        with pytest.raises(BadValue, match=text):
            SafetySpec.from_profile(profile)
    assert SafetySpec.from_profile(PROFILE).enable_chain == "pilot-cutoff"
    for name in ("foreign-j1939", "canopen", "canopen-cyclic", "realistic"):
        assert SafetySpec.from_profile(load_profile(name)).wired, name


# ---------------------------------------------------------------------------- commands nobody sent
def test_the_gateway_latches_foreign_sender_on_a_frame_it_did_not_send():
    """On a bus that does not hand a node its own frames (virtual here; SocketCAN), any frame on the
    gateway's own identifiers is another sender's; on udp_multicast, which does, its own come back and are
    told apart from another's by what it sent. Either way FOREIGN_SENDER is latched as the frame is read,
    and the next tick's valve frame is neutral. A listen-only gateway watches nothing."""
    from exhil_lib.clock import LockstepClock
    for name in ("virtual:own-ids", str(_udp(60))):
        profile = PROFILE.with_bus(BusSpec.parse(name))
        bus = open_node_bus(profile, GATEWAY_READS)
        listen = open_node_bus(profile, GATEWAY_READS)
        other = can.Bus(interface="virtual", channel="own-ids") if name.startswith("virtual") else open_bus(profile.bus)
        try:
            gw = build_gateway(bus, profile, RunConfig())
            quiet = build_gateway(listen, profile, RunConfig(gateway_mode="listen-only"))
            for node in (gw, quiet):
                node.use_clock(LockstepClock(PERIOD, lambda timeout: True))
            for k in range(30):                          # its own frames (and their echoes) are no fault
                gw.step(k * PERIOD)
                time.sleep(0.0005)
                gw.inbox.drain(k * PERIOD)
                quiet.inbox.drain(k * PERIOD)
            assert gw.supervisor.fault.name == "NONE", (name, gw.supervisor.fault_reason)
            contract = BusContract.from_profile(profile)
            for m in contract.encode_roles(ENABLED, CanFrame.build):
                other.send(m)
            time.sleep(0.01)
            gw.inbox.drain(0.031)
            quiet.inbox.drain(0.031)
            assert gw.supervisor.fault.name == "FOREIGN_SENDER" and "0x80" in gw.supervisor.fault_reason
            assert quiet.supervisor.fault.name == "NONE"
            gw.step(0.031)
            assert not gw.command.driving and gw.command.command is not None
        finally:
            for b in (bus, listen, other):
                b.shutdown()


def test_the_valves_tell_two_senders_from_one():
    """Two senders on the valves' command identifier, each with a correct E2E of its own: the counters
    interleave, and the valves go to NEUTRAL_TWO_SENDERS (even with a counter check that takes 15 lost
    frames). One sender that loses or reorders a frame now and then is not two; the state clears once
    one sender is left."""
    from plant_server.node import CommandSenders
    one = CommandSenders()
    counters = list(range(400))
    for k in range(20, 400, 40):                         # a reordered pair every 40 frames
        counters[k], counters[k + 1] = counters[k + 1], counters[k]
    for k in sorted(range(35, 400, 25), reverse=True):   # a lost frame every 25
        del counters[k]
    assert not any(one.see(c % 16) for c in counters)
    two = CommandSenders()
    flagged = [two.see(c % 16) for k in range(20) for c in (k, k + 7)]
    assert flagged.index(True) <= 6 and all(flagged[6:])
    for k in range(400):                                  # one sender left: cleared
        two.see((100 + k) % 16)
    assert not two.two

    profile = dataclasses.replace(PROFILE, timing=dataclasses.replace(PROFILE.timing, max_counter_delta=15))
    profile = dataclasses.replace(profile, extra={**profile.extra, "safety": {"enable_chain": "none"}})
    profile, plant, ecu, sender = _machine("two-senders", profile)
    a, b = BusContract.from_profile(profile), BusContract.from_profile(profile)
    b.codec_for_role("boom.valve_command").tx_counter = 9
    try:
        for k in range(20):
            for m in a.encode_roles(ENABLED, CanFrame.build) + b.encode_roles(ENABLED, CanFrame.build):
                sender.send(m)
            plant.step(k * PERIOD)
        assert [v.state for v in plant.valves] == ["NEUTRAL_TWO_SENDERS"] * 3
        assert float(np.max(np.abs(plant.spools))) == 0.0
        states = choice_table(a, "boom.valve_state")
        assert states["NEUTRAL_TWO_SENDERS"] == 4
    finally:
        for bus in (plant.bus, ecu.bus, sender):
            bus.shutdown()


@pytest.mark.slow
def test_a_forger_in_estop_and_off_moves_nothing_and_the_gateway_latches_at_once(tmp_path):
    """Plant, ECU and gateway in their own processes (udp_multicast, real time); a forger process sends
    valve frames with a correct E2E, every spool at 0.8 and the enable set, at 1 kHz for 1 s, with the ECU
    in OFF, then in ESTOP. No cylinder moves more than 0.5 mm beyond the sag the plant shows with its valves
    neutral and no forger (its rate over 1 s, for as long as the forger sent); the gateway latches
    FOREIGN_SENDER before its next valve frame after the first forged one (within one period). Before the
    fix the forger moved the arm 79-82 mm, the bucket 68 mm and the boom 30 mm in each (measured here with
    these relaxed timeouts; the issue saw the arm move 12.6 mm in ESTOP). Costs ~20 s."""
    from exhil.bus_recorder import Recorder
    spec = BusSpec.parse("udp_multicast:239.74.179.70:44870")
    common = ["--bus", str(spec), "--mode", "realtime", "--no-telemetry", *RELAXED]
    contract = BusContract.from_profile(PROFILE.with_bus(spec))
    rec = Recorder(spec)
    procs = [_spawn(tmp_path / "plant.log", "plant", *common), _spawn(tmp_path / "ecu.log", "ecu", "run", *common),
             _spawn(tmp_path / "gw.log", "gateway", *common, "--forever", "--report", str(tmp_path / "gw.json"))]
    forger_code = (
        "import sys, time\nfrom dbc.codec import BusContract\nfrom exhil_lib.busio import open_bus\n"
        "from exhil_lib.profile import load_profile, BusSpec\nfrom exhil_lib.frames import CanFrame\n"
        f"p = load_profile('bench').with_bus(BusSpec.parse({str(spec)!r}))\nc = BusContract.from_profile(p)\n"
        "c.codec_for_role('boom.valve_command').tx_counter = 5\nbus = open_bus(p.bus)\n"
        f"values = {ENABLED!r}\n"
        "t = time.monotonic()\nfor k in range(1000):\n    for m in c.encode_roles(values, CanFrame.build):\n        bus.send(m)\n"
        "    t += 0.001\n    time.sleep(max(0.0, t - time.monotonic()))\nbus.shutdown()\n")
    windows = {}
    try:
        gw_state = contract.frame_id("gateway.state")
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(m.arbitration_id == gw_state for _, m in rec.frames):
            time.sleep(0.05)
        time.sleep(1.0)
        for name in ("sag", "OFF", "ESTOP"):
            if name == "ESTOP":
                subprocess.run([sys.executable, "-m", "exhil.cli", "ecu", "estop", "--bus", str(spec)], cwd=ROOT,
                               capture_output=True, timeout=60)
                time.sleep(0.3)
            start = len(rec.frames)
            if name == "sag":
                time.sleep(1.0)
            else:
                subprocess.run([sys.executable, "-c", forger_code], cwd=ROOT, timeout=60, check=True)
            windows[name] = (start, len(rec.frames))
            time.sleep(0.2)
    finally:
        _stop(*procs)
        rec.close()
    frames = [m for _, m in rec.frames]
    ids = {contract.frame_id(f"{j}.position"): j for j in JOINTS}
    vid = contract.frame_id("boom.valve_command")

    def forged(k):                       # the forger's frames: the enable set (the gateway's is off)
        return frames[k].arbitration_id == vid and contract.decode(frames[k]).values.get("boom.valve_enable")

    def travel(a, b):
        """Each cylinder's travel (mm) over frames a..b, and how long that is (s, receive times)."""
        pos = {j: [] for j in JOINTS}
        for m in frames[a:b]:
            j = ids.get(m.arbitration_id)
            if j is not None:
                f = contract.decode(m)
                if f is not None and f.valid:
                    pos[j].append(f.values[f"{j}.position"])
        return {j: (max(v) - min(v)) * 1000 if v else None for j, v in pos.items()}, \
            frames[b - 1].timestamp - frames[a].timestamp
    sag, sag_s = travel(*windows["sag"])
    assert all(v is not None for v in sag.values()) and sag_s > 0.5, (sag, sag_s)
    for name in ("OFF", "ESTOP"):
        a, b = windows[name]
        sent = [k for k in range(a, b) if forged(k)]
        assert len(sent) > 500, (name, len(sent))          # the forger was heard for most of its second
        moved, seconds = travel(sent[0], sent[-1] + 1)
        # the same sag over the time the forger sent: neutral valves leak, nothing more
        allowed = {j: sag[j] * seconds / sag_s + 0.5 for j in JOINTS}
        assert all(moved[j] <= allowed[j] for j in JOINTS), (name, moved, allowed, seconds)
    # the gateway's valve frames (enable off) between the first forged one (enable on) and its fault
    fault = choice_table(contract, "gateway.fault")["FOREIGN_SENDER"]
    first = next(k for k in range(*windows["OFF"]) if forged(k))
    latched = next(k for k in range(first, len(frames)) if frames[k].arbitration_id == gw_state
                   and int(contract.decode(frames[k]).values["gateway.fault"]) == fault)
    own_between = [k for k in range(first, latched) if frames[k].arbitration_id == vid
                   and not contract.decode(frames[k]).values.get("boom.valve_enable")]
    assert len(own_between) <= 1, own_between
    report = json.loads((tmp_path / "gw.json").read_text())["loop"]["faults"]
    assert report["latched"] == "FOREIGN_SENDER"


# ---------------------------------------------------------------------------- on a kernel bus (vcan)
@pytest.mark.vcan
def test_over_vcan_the_wire_works_and_the_gateway_hears_only_others_on_its_identifiers():
    """On SocketCAN (vcan0, in user-mode Linux where this kernel has none): the enable chain's wire between
    an ECU process and the plant's reader (the guest's own /dev/shm), and the own-identifier watch: a
    socket does not receive its own frames, so the gateway's own are never taken for another's, and a
    frame from another socket on VALVE_CMD latches FOREIGN_SENDER."""
    from exhil_lib.clock import LockstepClock
    profile = PROFILE.with_bus(BusSpec.parse("socketcan:vcan0"))
    supply = valve_supply(profile)
    code = ("import time\nfrom exhil_lib.enable_chain import enable_output\nfrom exhil_lib.profile import load_profile, BusSpec\n"
            "out = enable_output(load_profile('bench').with_bus(BusSpec.parse('socketcan:vcan0')))\n"
            "print('up', flush=True)\nend = time.monotonic() + 1.0\n"
            "while time.monotonic() < end:\n    out.drive(True)\n    time.sleep(0.001)\nout.close()\n")
    ecu = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert ecu.stdout.readline().strip() == "up"
        t0, states = time.monotonic(), []
        while time.monotonic() - t0 < 0.4:
            states.append(supply.on(time.monotonic()))
            time.sleep(0.002)
        assert states[-1] is True
    finally:
        ecu.wait(timeout=30)
    assert supply.on(time.monotonic()) is False
    supply.close()

    bus, other = open_node_bus(profile, GATEWAY_READS), open_bus(profile.bus)
    try:
        gw = build_gateway(bus, profile, RunConfig())
        gw.use_clock(LockstepClock(PERIOD, lambda timeout: True))
        for k in range(30):
            gw.step(k * PERIOD)
            time.sleep(0.001)
            gw.inbox.drain(k * PERIOD)
        assert gw.supervisor.fault.name == "NONE", gw.supervisor.fault_reason
        for m in BusContract.from_profile(profile).encode_roles(ENABLED, CanFrame.build):
            other.send(m)
        time.sleep(0.05)
        gw.inbox.drain(0.031)
        assert gw.supervisor.fault.name == "FOREIGN_SENDER"
    finally:
        bus.shutdown()
        other.shutdown()
