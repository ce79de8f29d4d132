"""Who may move the machine, the machine's side (issue 19): commands nobody sent.

- the gateway latches FOREIGN_SENDER on a frame on its own identifiers that it did not send; the valves
  say NEUTRAL_TWO_SENDERS when two senders interleave on their command identifier;
- a forger on the bus in ESTOP and in OFF moves no cylinder beyond the sag of neutral valves.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from dbc.codec import BusContract, choice_table
from exhil_lib.busio import open_bus
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import BusSpec
from exhil.running.run import GATEWAY_READS, RunConfig, build_gateway, open_node_bus
from hil_tests.machine_safety_helpers import (ENABLED, PERIOD, PROFILE, RELAXED, ROOT, _machine, _spawn, _stop,
                                              _udp)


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
    from plant_server.can_adapter import CommandSenders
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
    FOREIGN_SENDER in the first tick that reads the forged frame (at most two own valve frames after it: the
    tick under way when it arrived, and that one). Before the
    fix the forger moved the arm 79-82 mm, the bucket 68 mm and the boom 30 mm in each (measured here with
    these relaxed timeouts; the issue saw the arm move 12.6 mm in ESTOP). Costs ~20 s."""
    from exhil.judging.bus_recorder import Recorder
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
        # the forger sends all its 1000 frames, later on a loaded host; the recorder in this process may lose
        # some of them there (378 heard once at a load of 9): the travel is judged over the whole time from
        # the first forged frame heard to the last
        assert len(sent) > 100 and frames[sent[-1]].timestamp - frames[sent[0]].timestamp > 0.5, (name, len(sent))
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
    # the tick that reads it sends its (neutral) valve frame, then the status with the fault; a forged frame
    # that arrives while a tick is under way (after that tick's read, before its valve frame: some 50 us of
    # each 1 ms, more on a loaded host) is read by the next tick, so that tick's own frame comes first too
    assert len(own_between) <= 2, own_between
    report = json.loads((tmp_path / "gw.json").read_text())["loop"]["faults"]
    assert report["latched"] == "FOREIGN_SENDER"
