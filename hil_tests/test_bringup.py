"""Bring-up on a real machine: listen-only, dry-run, jog, the pre-flight check, logs and replay."""

from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest

from dbc.codec import BusContract
from exhil_lib.clock import RealTimeClock
from exhil_lib.machine import JOINTS
from exhil_lib.profile import BusSpec
from exhil.running.run import (ECU_READS, PLANT_READS, RunConfig, build_ecu, build_plant, open_node_bus, resolve_profile,
                       run_embedded_lockstep)
from gateway.jog import JogRequest
from gateway.preflight import passed, preflight


def _run_with_listener(cfg, **kw):
    """An embedded lockstep run with a second listener on its bus; returns (gateway, nodes, frames)."""
    frames: list[can.Message] = []
    state = {}

    def on_tick(t, plant, ecu, gateway):
        if "bus" not in state:
            state["bus"] = can.Bus(interface="embedded", channel=plant.bus.channel_id)
        while (m := state["bus"].recv(0)) is not None:
            frames.append(m)

    try:
        gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg), on_tick=on_tick, **kw)
    finally:
        if "bus" in state:
            state["bus"].shutdown()
    return gateway, nodes, frames


def _gateway_frames(frames, contract):
    ids = {contract.frame_id(f"{j}.valve_command") for j in JOINTS} | {contract.frame_id("gateway.state")}
    return [m for m in frames if m.arbitration_id in ids]


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["listen-only", "dry-run"])
def test_listen_only_and_dry_run_put_no_frame_on_the_bus_for_a_whole_cycle(mode):
    cfg = RunConfig(gateway_mode=mode)
    contract = BusContract.from_profile(resolve_profile(cfg))
    gateway, nodes, frames = _run_with_listener(cfg, max_time=22.2)
    assert gateway.stats.ticks >= 22_000
    pos_id = contract.frame_id("boom.position")
    assert sum(m.arbitration_id == pos_id for m in frames) >= 22_000     # the listener heard the machine
    assert _gateway_frames(frames, contract) == []                       # and not one frame of the gateway
    assert gateway.frames_out == 0
    assert np.max(np.abs(nodes["plant"].spools)) == 0.0
    if mode == "dry-run":
        # the commands were computed through the dig cycle, as if enabled
        assert gateway.sequencer.phase in ("cycle", "done") and gateway.record.samples > 20_000
        assert np.nanmax(np.abs(gateway.record.command)) > 0.1
    else:
        assert gateway.sequencer.phase == "idle" and gateway.record.samples == 0


def test_jog_moves_one_cylinder_a_bounded_amount_then_stops():
    cfg = RunConfig()
    state = {"set": False}

    def on_tick(t, plant, ecu, gateway):
        if not state["set"] and t >= 0.2:
            gateway.drive.jog = JogRequest("arm", 0.5, 0.5, limit=0.1)       # asks for 0.5, gets 0.1
            state.update(set=True, start=plant.state.positions.copy())
        if state["set"] and "t_done" not in state and gateway.drive.jog.done:
            state["t_done"], state["end"] = t, plant.state.positions.copy()

    gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), on_tick=on_tick, max_time=1.5)
    jog = gateway.drive.jog
    assert jog.value == pytest.approx(0.1) and jog.done and "elapsed" in jog.why
    moved = state["end"] - state["start"]
    assert moved[1] > 0.003                               # the arm extended (positive command)
    assert abs(moved[0]) < 0.0005 and abs(moved[2]) < 0.0005   # the others held
    assert state["t_done"] - 0.2 == pytest.approx(0.5, abs=0.003)
    assert np.all(gateway.command.command == 0.0)          # neutral afterwards


def test_jog_dead_mans_handle_and_stroke_end():
    positions, strokes = np.array([0.3, 0.3, 0.3]), np.array([0.59, 0.67, 0.62])
    held = {"ok": True}
    jog = JogRequest("boom", -0.1, 2.0, alive=lambda: held["ok"])
    assert jog.command(0.0, positions, strokes)[0] == pytest.approx(-0.1)
    held["ok"] = False
    assert np.all(jog.command(0.01, positions, strokes) == 0.0) and jog.why == "dead man's handle released"
    jog = JogRequest("bucket", 0.1, 2.0)
    assert np.all(jog.command(0.0, np.array([0.3, 0.3, 0.615]), strokes) == 0.0)
    assert jog.why == "near the end of the stroke"
    assert JogRequest("arm", 0.1, 60.0).duration == 5.0   # never longer than 5 s


def test_preflight_passes_on_a_live_machine_and_names_what_is_missing():
    cfg = RunConfig(mode="realtime")
    profile = resolve_profile(cfg).with_bus(BusSpec.parse("virtual:preflight-test"))
    contract = BusContract.from_profile(profile)
    buses = [open_node_bus(profile, r, contract) for r in (PLANT_READS, ECU_READS)]
    listener = can.Bus(interface="virtual", channel="preflight-test")
    stop = threading.Event()
    plant, ecu = build_plant(buses[0], profile, "s1"), build_ecu(buses[1], profile, autostart=False)
    run_ecu = threading.Event()
    run_ecu.set()

    def machine():
        clock = RealTimeClock(profile.timing.period)
        clock.start()
        while not stop.is_set():
            t = clock.wait()
            plant.step(t)
            if run_ecu.is_set():
                ecu.step(t)

    th = threading.Thread(target=machine, daemon=True)
    th.start()
    try:
        time.sleep(0.3)
        checks = preflight(listener, profile, duration=0.8)
        assert passed(checks), "\n".join(map(str, checks))
        assert {c.name for c in checks} >= {"bus", "boom sensor", "arm sensor", "bucket sensor", "ECU"}
        run_ecu.clear()                                  # the ECU falls silent
        time.sleep(0.2)
        checks = preflight(listener, profile, duration=0.5)
        bad = [c for c in checks if c.status == "FAIL"]
        assert [c.name for c in bad] == ["ECU"] and "no ECU heartbeat" in bad[0].detail
    finally:
        stop.set()
        th.join(timeout=5)
        for b in (*buses, listener):
            b.shutdown()


def test_replay_of_a_logged_run_reproduces_the_commands_bit_for_bit(tmp_path):
    from exhil.judging.replay import replay
    logs = [str(tmp_path / "run.log"), str(tmp_path / "run.blf"), str(tmp_path / "run.asc")]
    cfg = RunConfig(scenario="s2", log=logs)
    gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), max_time=8.0)
    for path in logs:
        r = replay(path)
        assert r.ticks == gateway.stats.ticks
        assert r.frames_compared == gateway.stats.ticks           # one valve command frame per tick
        assert r.identical, r.mismatches[:3]
    # and the candump file is one that can-utils' format readers take
    first = (tmp_path / "run.log").read_text().splitlines()[0]
    assert first.startswith("(") and "#" in first and first.endswith((" R", " T"))


def test_a_log_of_an_embedded_run_names_its_channel_whatever_the_runs_private_one_ends_with(tmp_path, monkeypatch):
    """An embedded run puts its nodes on a private channel, the profile's plus a random suffix. BLF
    numbers a channel from its name's trailing digits (up to 65 535): a suffix ending in 5 or more
    digits (1 run in 10) killed the log's writer, and the replay found 0 ticks. The log names the
    profile's channel, so every run's BLF log replays."""
    import itertools
    import uuid
    import exhil.running.run as run_module
    from exhil.judging.replay import replay
    counter = itertools.count()
    monkeypatch.setattr(run_module.uuid, "uuid4", lambda: uuid.UUID(int=(0xA1234567 << 96) + next(counter)))
    logs = [str(tmp_path / "run.blf"), str(tmp_path / "run.log")]
    cfg = RunConfig(scenario="s2", log=logs)
    gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), max_time=1.0)
    assert "a1234567" in str(gateway.bus.channel_info)      # the private channel ends in digits
    assert gateway.frame_log.errors == []
    for path in logs:
        r = replay(path)
        assert r.ticks == gateway.stats.ticks and r.identical


def test_a_log_file_that_cannot_take_a_frame_is_named_and_the_others_are_complete(tmp_path):
    """The frame-log writer never dies for one file: the file that cannot take a frame (here a BLF
    channel number out of its range) ends there and is named; the other files get every frame."""
    from exhil.judging.framelog import FrameLog
    log = FrameLog([tmp_path / "a.blf", tmp_path / "a.log"], channel="bus-1234567")
    for k in range(100):
        log.tx(can.Message(arbitration_id=0x100 + k, data=bytes([k]) * 8, is_extended_id=False), k * 0.001)
    log.close()
    assert len(log.errors) == 1 and "a.blf" in log.errors[0]
    assert log.count == 100
    assert len((tmp_path / "a.log").read_text().splitlines()) == 100
