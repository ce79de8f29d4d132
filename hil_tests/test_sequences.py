"""Safe across restarts and operator sequences (issue 9): one regression test per defect found, each of
which failed before its fix.

- requests from separate `exhil ecu` processes all take effect, in order, and `exhil ecu status` shows it;
- no motion without a START the gateway saw after it joined and after the last RESET;
- a gateway that joins a running bus latches no fault (real processes, 20 of 20);
- a latched fault is on the bus (GATEWAY_STATUS) in the tick it is latched;
- the lockstep clock frame is protected and checked (a spoofed tick moves no node's time);
- a valve that timed out takes a restarted gateway's first frame as a new start;
- clear endings: a run with no result says why (exit 1, its --json too), never in a traceback; a gateway
  stopped with Ctrl-C prints no result for a partial cycle.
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
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import MACHINE_TIMING, BusSpec, load_profile
from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep

ROOT = Path(__file__).resolve().parent.parent
PROFILE = load_profile("bench")
PERIOD = PROFILE.timing.period
RELAXED = ["--timing=sensor_timeout=0.25", "--timing=valve_timeout=0.1", "--timing=heartbeat_timeout=0.3",
           "--timing=overrun_streak=1000", "--timing=max_counter_delta=15"]


def _exhil(*argv, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exhil.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


def _spawn(log: Path, *argv):
    from exhil.running.launch import start_node
    return start_node(log.stem, list(argv), log, cwd=ROOT)


def _stop(*procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def _wait_for(bus, contract, role: str, timeout: float = 30.0) -> bool:
    fid = contract.frame_id(role)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.1)
        if m is not None and m.arbitration_id == fid:
            return True
    return False


# ---------------------------------------------------------------------------- 1. requests from the shell
@pytest.mark.slow
def test_requests_from_separate_shell_commands_each_take_effect_in_order(tmp_path):
    """exhil ecu manual; estop; reset; auto; start (five processes, each counter from 0): each is done,
    in that order, and `exhil ecu status` shows AUTO, the cycle requested, the gateway driving it. Before
    the fix the ECU took the second request for a repetition of the first and dropped it."""
    bus = "udp_multicast:239.74.171.1:43711"
    common = ["--bus", bus, "--mode", "realtime", "--no-telemetry", *RELAXED]
    procs = [_spawn(tmp_path / "plant.log", "plant", *common), _spawn(tmp_path / "ecu.log", "ecu", "run", *common),
             _spawn(tmp_path / "gw.log", "gateway", *common, "--forever")]
    listener = can.Bus(interface="udp_multicast", channel="239.74.171.1", port=43711)
    contract = BusContract.from_profile(PROFILE)
    try:
        assert _wait_for(listener, contract, "gateway.state"), "the gateway never came up"
        answers = []
        for action in ("manual", "estop", "reset", "auto", "start"):
            r = _exhil("ecu", action, "--bus", bus, "--timeout", "2")
            answers.append((action, r.returncode, r.stdout.strip()))
        assert [a for a in answers if a[1] != 0 or " done " not in a[2]] == [], answers
        assert [a[2].split()[1] for a in answers] == ["MODE_MANUAL", "ESTOP", "RESET", "MODE_AUTO", "START_CYCLE"]
        time.sleep(0.3)
        st = _exhil("ecu", "status", "--bus", bus)
        status = json.loads(st.stdout)
        assert status["mode"] == "AUTO" and status["enable"] and not status["estop"]
        assert status["reset_seq"] == 1 and status["cycle_seq"] == 1 and status["cycle_request"]
        assert status["gateway"]["state"] == "ACTIVE" and status["gateway"]["fault"] in ("NONE", "ESTOP")
    finally:
        listener.shutdown()
        _stop(*procs)
    for log in tmp_path.glob("*.log"):
        assert "Traceback" not in log.read_text(), log


# (the ECU's request rules, spacing and E-stops: hil_tests/test_requests.py)


# ---------------------------------------------------------------------------- 2. no motion without START
def _embedded(cfg=None, *, autostart=False, on_tick=None, max_time=1.0):
    from exhil.running import run as run_mod
    orig = run_mod.build_ecu
    run_mod.build_ecu = lambda bus, profile, **kw: orig(bus, profile, autostart=autostart)
    frames = []
    state = {}

    def tap(t, plant, ecu, gateway):
        if "bus" not in state:
            state["bus"] = can.Bus(interface="embedded", channel=plant.bus.channel_id)
        while (m := state["bus"].recv(0)) is not None:
            frames.append((t, m))
        if on_tick is not None:
            on_tick(t, plant, ecu, gateway)

    cfg = cfg or RunConfig()
    try:
        gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg), on_tick=tap, max_time=max_time)
    finally:
        run_mod.build_ecu = orig
        if "bus" in state:
            state["bus"].shutdown()
    return gateway, nodes, frames


def _valve_enabled(frames, contract):
    vid = contract.frame_id("boom.valve_command")
    out = []
    for t, m in frames:
        if m.arbitration_id == vid:
            f = contract.decode(m)
            out.append((t, bool(f.values["boom.valve_enable"])))
    return out


def test_auto_without_start_moves_nothing():
    """The ECU in AUTO, no START: the valves stay neutral (before the fix the gateway took the first cycle
    sequence it heard for a request and ran the whole cycle)."""
    def on_tick(t, plant, ecu, gateway):
        if abs(t - 0.05) < 1e-9:
            assert ecu.request("MODE_AUTO")

    gateway, nodes, frames = _embedded(on_tick=on_tick, max_time=1.0)
    contract = gateway.contract
    assert nodes["ecu"].mode == "AUTO"
    assert not any(en for _, en in _valve_enabled(frames, contract))
    assert float(np.max(np.abs(nodes["plant"].spools))) == 0.0 and gateway.sequencer.phase == "idle"
    assert "no START" in gateway.why_no_result()


def test_a_start_before_a_reset_is_spent_and_a_start_after_it_runs():
    events = {}

    def on_tick(t, plant, ecu, gateway):
        k = round(t / PERIOD)
        if k == 10:
            ecu.request("MODE_AUTO")
            ecu.request("START_CYCLE")
        if k == 300:
            ecu.request("RESET")                      # no fault: the reset alone takes the START away
        if k == 310:
            events["after_reset"] = gateway.interlock.armed
            ecu.request("MODE_AUTO")
        if k == 600:
            events["before_start"] = gateway.interlock.armed
            ecu.request("START_CYCLE")
        if k == 620:
            events["after_start"] = gateway.interlock.armed

    gateway, nodes, frames = _embedded(on_tick=on_tick, max_time=0.7)
    enabled = _valve_enabled(frames, gateway.contract)
    assert any(en for t, en in enabled if t < 0.3)                     # the first START ran
    # the gateway disarms within 2 periods of the RESET and stays neutral until the next START
    assert not any(en for t, en in enabled if 0.3 + 2 * PERIOD < t < 0.6)
    assert events == {"after_reset": False, "before_start": False, "after_start": True}


def test_a_gateway_that_joins_after_a_start_does_not_run_it():
    """The START happened before this gateway heard the ECU: it is where the count stands, not a request."""
    from exhil.running.run import build_ecu, build_gateway, build_plant, open_node_bus, PLANT_READS, ECU_READS
    from exhil_lib.clock import LockstepClock
    profile = PROFILE.with_bus(BusSpec.parse("virtual:late-join"))
    buses = [open_node_bus(profile, r) for r in (PLANT_READS, ECU_READS, None)]
    try:
        plant = build_plant(buses[0], profile, "s1")
        ecu = build_ecu(buses[1], profile, autostart=False)
        clock = LockstepClock(PERIOD, lambda timeout: True)
        plant.use_clock(clock)
        ecu.use_clock(clock)
        gw_alive = BusContract.from_profile(profile)
        for m in gw_alive.encode_roles({"gateway.state": 1}, CanFrame.build):     # a previous gateway, alive
            buses[2].send(m)
        ecu.step(0.0)
        assert ecu.request("MODE_AUTO") and ecu.request("START_CYCLE") and ecu.cycle_request
        ecu.step(PERIOD)                                          # the START is on the bus
        buses[2].shutdown()
        buses[2] = open_node_bus(profile, None)                   # a new gateway joins now
        gateway = build_gateway(buses[2], profile, RunConfig())
        gateway.use_clock(clock)
        for k in range(2, 400):
            t = k * PERIOD
            plant.step(t)
            ecu.step(t)
            gateway.step(t)
        assert gateway.interlock.cycle_seq == 1 and not gateway.interlock.armed and gateway.stats.neutral_ticks == gateway.stats.ticks
    finally:
        for b in buses:
            b.shutdown()


# ---------------------------------------------------------------------------- 3. late joiners
@pytest.mark.slow
def test_a_gateway_that_joins_a_running_bus_latches_no_fault_20_of_20(tmp_path):
    """Plant and ECU running; 20 gateways started one after another, as a user types `exhil gateway`,
    each for 0.4 s: none latches a fault. Before the fix, 3 of 3 latched E2E_SEQUENCE at once: the set-up
    took seconds, the backlog overflowed the socket's receive buffer, and it was never flushed."""
    bus = "udp_multicast:239.74.171.2:43712"
    common = ["--bus", bus, "--mode", "realtime", "--no-telemetry", *RELAXED]
    procs = [_spawn(tmp_path / "plant.log", "plant", *common), _spawn(tmp_path / "ecu.log", "ecu", "run", *common)]
    results = []
    try:
        time.sleep(3.0)                                   # the bus has been running for a while
        for k in range(20):
            report = tmp_path / f"gw{k}.json"
            r = _exhil("gateway", *common, "--max-time", "0.4", "--report", str(report), timeout=60)
            faults = json.loads(report.read_text())["loop"]["faults"] if report.exists() else {"latched": "no report"}
            results.append((k, r.returncode, faults["latched"], faults.get("reason"), r.stdout[-300:] + r.stderr[-300:]))
    finally:
        _stop(*procs)
    bad = [r for r in results if r[2] != "NONE" or "Traceback" in r[4]]
    assert bad == [], bad


# ---------------------------------------------------------------------------- 4. the fault on the bus
def test_a_latched_fault_is_on_the_bus_in_the_tick_it_is_latched():
    """A bad CRC on the boom's sensor aborts the cycle: the gateway's last status frame before the run
    ends says E2E_CRC (before the fix the loop ended in the fault's own tick, the last status on the bus
    read ACTIVE, fault NONE)."""
    cfg = RunConfig()
    from exhil.running import run as run_mod
    orig = run_mod.build_plant
    run_mod.build_plant = lambda bus, profile, scenario, **kw: orig(bus, profile, scenario, faults=["crc:boom@0.5"])
    try:
        gateway, nodes, frames = _embedded(cfg, autostart=True, max_time=None)
    finally:
        run_mod.build_plant = orig
    contract = gateway.contract
    statuses = [contract.decode(m) for _, m in frames if m.arbitration_id == contract.frame_id("gateway.state")]
    assert gateway.sequencer.cycle_aborted and gateway.supervisor.fault.name == "E2E_CRC"
    last = statuses[-1].values
    faults = {v: k for k, v in choice_table(contract, "gateway.fault").items()}
    assert faults[int(last["gateway.fault"])] == "E2E_CRC"


# ---------------------------------------------------------------------------- 5. the lockstep clock frame
def _tick_frames(profile, ticks):
    contract = BusContract.from_profile(profile)
    codec = contract.codec_for_role("sim.tick")
    return [codec.encode({"sim.tick": k & 0xFFFF}, CanFrame.build) for k in ticks]


def test_a_spoofed_tick_moves_no_nodes_time_and_the_gateway_says_what_it_was():
    """The frame `7F0#8C09` (about +940 ticks, no CRC) once pushed the ECU out of AUTO and read as a
    +65535-tick jump for the gateway. Now the ECU does not follow it and the gateway latches
    LOCKSTEP_CLOCK, naming the frame; real ticks go on being followed."""
    from ecu_sim.node import EcuNode
    from exhil.running.run import build_gateway
    profile = PROFILE.with_bus(BusSpec.parse("virtual:spoof"))
    contract = BusContract.from_profile(profile)
    ecu_bus, gw_bus, plant_bus = (can.Bus(interface="virtual", channel="spoof") for _ in range(3))
    try:
        ecu = EcuNode(ecu_bus, contract, profile, paced_by_plant=True)
        gw = build_gateway(gw_bus, profile, RunConfig())
        real = _tick_frames(profile, range(0, 200))
        for m in real[:100]:
            plant_bus.send(m)
        ecu.inbox.drain(0.0)
        gw.inbox.drain(0.0)
        assert ecu._sim_tick.value == 99 and gw.inputs.sim_tick.value == 99
        plant_bus.send(can.Message(arbitration_id=0x7F0, data=bytes.fromhex("8C09"), is_extended_id=False))
        for m in real[100:]:
            plant_bus.send(m)
        ecu.inbox.drain(0.1)
        gw.inbox.drain(0.1)
        assert ecu._sim_tick.value == 199 and gw.inputs.sim_tick.value == 199
        assert gw.supervisor.fault.name == "LOCKSTEP_CLOCK" and "E2E" in gw.supervisor.fault_reason
        assert "65536" not in gw.supervisor.fault_reason
    finally:
        for b in (ecu_bus, gw_bus, plant_bus):
            b.shutdown()


def test_a_tick_that_goes_back_is_not_followed():
    from exhil_lib.clock import TickFollower
    s = TickFollower()
    assert s.follow(10) is None and s.follow(11) is None and s.value == 11
    assert "step of -1" in s.follow(10) and s.value == 11            # back: not followed
    assert "step of +5" in s.follow(16) and s.value == 16            # lost frames: followed, and said
    s2 = TickFollower()
    assert s2.follow(65534) is None and s2.follow(65535) is None and s2.follow(0) is None and s2.value == 65536


# ---------------------------------------------------------------------------- 6. valves resynchronise
def test_a_valve_that_timed_out_takes_a_restarted_gateways_first_frame():
    """A gateway restarted: its counter begins at 0 again. A valve whose commands timed out takes it as
    a new start, as E2E does after NODATA (before the fix: NEUTRAL_E2E)."""
    from exhil.running.run import build_plant
    # a real machine's valve timeout (2 ms): the bench profile's is longer
    profile = dataclasses.replace(PROFILE, timing=MACHINE_TIMING).with_bus(BusSpec.parse("virtual:valve-resync"))
    plant_bus, gw_bus = (can.Bus(interface="virtual", channel="valve-resync") for _ in range(2))
    try:
        plant = build_plant(plant_bus, profile, "s1")
        gw = BusContract.from_profile(profile)
        codec = gw.codec_for_role("boom.valve_command")
        cmd = {f"{j}.valve_command": 0.1 for j in JOINTS} | {f"{j}.valve_enable": 1 for j in JOINTS}
        codec.tx_counter = 7
        t = 0.0
        for _ in range(5):
            gw_bus.send(codec.encode(cmd, CanFrame.build))
            plant.step(t)
            t += PERIOD
        assert plant.valves[0].state == "ACTIVE"
        for _ in range(10):                           # the old gateway is gone: the valves time out
            plant.step(t)
            t += PERIOD
        assert plant.valves[0].state == "NEUTRAL_TIMEOUT"
        codec.tx_counter = 0                          # the new gateway's first frame
        gw_bus.send(codec.encode(cmd, CanFrame.build))
        plant.step(t)
        assert plant.valves[0].state == "ACTIVE"
    finally:
        plant_bus.shutdown()
        gw_bus.shutdown()


# ---------------------------------------------------------------------------- 7. endings
@pytest.mark.slow
def test_a_run_whose_cycle_never_starts_says_why_in_one_line_and_in_its_json(tmp_path):
    """A cycle that never starts (here a heartbeat timeout of one period: the gateway's heartbeat comes
    every 10 ms, so the ECU never finds it fresh and never goes to AUTO): exit code 1, one line that says
    why, the --json written with the reason. Before: a traceback, no JSON. (A timeout shorter than the
    period, which this test used before, is now refused as the user's mistake.)"""
    from exhil.studies.tune import short_scenario
    out = tmp_path / "r.json"
    r = _exhil("run", "--mode", "realtime", "--bus", "udp_multicast:239.74.171.4:43714",
               "--scenario", short_scenario("s1", 2.6, tmp_path),
               "--timing", "heartbeat_timeout=0.001", "--json", str(out))
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr
    assert "no result: the dig cycle never started" in r.stderr, r.stderr
    result = json.loads(out.read_text())
    assert result["completed"] is False and "never started" in result["why"]
    assert "average" not in result


@pytest.mark.slow
def test_a_gateway_stopped_with_ctrl_c_prints_no_result_for_a_partial_cycle(tmp_path):
    bus = "udp_multicast:239.74.171.3:43713"
    common = ["--bus", bus, "--mode", "realtime", "--no-telemetry", *RELAXED]
    procs = [_spawn(tmp_path / "plant.log", "plant", *common),
             _spawn(tmp_path / "ecu.log", "ecu", "run", "--autostart", *common)]
    try:
        gw = subprocess.Popen([sys.executable, "-m", "exhil.cli", "gateway", "--verbose", *common], cwd=ROOT,
                              text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        seen = []
        for line in gw.stdout:                        # its live line says when the cycle runs (a loaded host
            seen.append(line)                         # takes longer than any fixed delay to start it)
            if " ACTIVE " in line:
                break
        time.sleep(2.0)                               # a few seconds of the 22 s cycle
        gw.send_signal(signal.SIGINT)
        out, err = gw.communicate(timeout=30)
        out = "".join(seen) + out
    finally:
        _stop(*procs)
    assert gw.returncode == 130 and "Traceback" not in out + err
    assert "RMSE" not in out and "no result: the dig cycle did not finish (cycle" in out, out
