"""Who may move the machine, the machine's side (issue 19): a late joiner reads the present.

- a node's inbox drops what queued before its loop by the frames' receive times (the kernel's), counts the
  kernel's drops, reads everything that arrived before a late tick, and its receivers start new sequences
  after a backlog as after a silence;
- a gateway stalled 2 s before its loop and 2 s in it, three CPU hogs beside it, latches nothing and says
  what it dropped; its frame log carries receive times;
- the fault matrix says which step of a recovery did not happen, and a recorder that fell behind keeps
  the end of the run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import time
from pathlib import Path

import can
import pytest

from dbc.codec import BusContract
from exhil_lib.busio import Inbox, kernel_drops, open_bus
from exhil_lib.frames import CanFrame
from exhil_lib.profile import BusSpec
from exhil.running.run import GATEWAY_READS, RunConfig, build_gateway, open_node_bus
from hil_tests.machine_safety_helpers import PERIOD, PROFILE, RELAXED, _spawn, _stop, _udp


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
        time.sleep(0.5)          # all 50 in rx's socket (0.05 s was short of it once in a loaded test command)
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

def _hogs(n: int):
    from exhil.running.launch import cpu_hogs
    return cpu_hogs(n)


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
    from exhil.judging.framelog import read_log
    frames, meta = read_log(log)
    rx = [m.timestamp for m in frames if m.is_rx]
    assert rx and t_start < rx[0] and max(rx) < t_end
    assert rx[0] != int(rx[0])                   # a receive time, not the log's whole-second base
    assert abs(meta["clock_offset"]) > 0          # where the gateway's time 0 lies in the log


# ---------------------------------------------------------------------------- the fault matrix's judge
def test_a_case_that_does_not_recover_says_which_step_did_not_happen():
    from exhil.judging.judge import Timeline, recovery
    tl = Timeline(PERIOD, "boom")
    assert recovery(tl)[1] == "no ECU status in the recording"
    tl.ecu = [(0, 2, False, 0), (100, 2, False, 0)]
    assert "never reported the RESET" in recovery(tl)[1]
    tl.ecu += [(200, 0, False, 1)]
    tl.status = [(150, 3, 1), (210, 3, 1)]
    assert "never cleared its fault" in recovery(tl)[1] and "SENSOR_TIMEOUT" in recovery(tl)[1]
    tl.status += [(220, 1, 0)]
    assert "never went back to AUTO" in recovery(tl)[1]
    tl.ecu += [(300, 2, False, 1)]
    tl.ecu_cycle = [(0, 1, True), (200, 1, False), (300, 1, False)]
    assert "no START" in recovery(tl)[1]
    tl.ecu_cycle += [(310, 2, True)]
    tl.valve = [(k, False, [0.0] * 3) for k in range(0, 400)]
    assert "never drove the valves after the START at tick 310" in recovery(tl)[1]
    tl.valve += [(420, True, [0.1] * 3)]
    ok, why = recovery(tl)
    assert ok and "driven 420" in why


def test_a_recorder_that_fell_behind_keeps_the_end_of_the_run():
    """The fault matrix and the lifecycle test judge a second listener's recording. On a loaded host (in
    user-mode Linux most) the listener falls behind, and the end of the run is still in its socket when
    the bench stops it: before the fix the recording was cut there, and a recovery that had happened, or a
    gateway's last status, was not in it (the vcan matrix's recovered=False with nothing to say)."""
    from exhil.judging.bus_recorder import Recorder
    spec = _udp(80)
    rec = Recorder(spec)
    tx = open_bus(spec)
    try:
        for k in range(3000):
            tx.send(can.Message(arbitration_id=0x300, data=k.to_bytes(4, "little"), is_extended_id=False))
    finally:
        rec.close()
        tx.shutdown()
    got = [int.from_bytes(m.data, "little") for _, m in rec.frames if m.arbitration_id == 0x300]
    assert got == list(range(3000))
