"""Safe under faults: every fault ends in a known, safe, reported state.

- the fault matrix, one test per fault, over the bus with plant, ECU and gateway in separate processes
  (lockstep over udp_multicast here; a subset over SocketCAN vcan0 on a real kernel);
- the ECU interlock: no drive without the enable; AUTO needs a live gateway; E-stop latches;
- checks that need no bus: non-finite controller output, overrun streaks, bus errors and bus-off;
- a property-based test: random frames (any ID, DLC, payload) into every decoder and the gateway.
"""

from __future__ import annotations

import errno
import time

import can
from can.interfaces.virtual import VirtualBus
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import BusContract, choice_value
from exhil_lib.busio import send_frame
from exhil_lib.frames import CanFrame
from exhil.judging.faults import default_cases, run_matrix
from exhil_lib.profile import MACHINE_TIMING, BusSpec, load_profile
from exhil.running.run import RunConfig, build_gateway, resolve_profile, run_embedded_lockstep
from gateway.supervisor import Fault, Supervisor

PROFILE = load_profile("bench")
PERIOD = PROFILE.timing.period
CASES = {c.name: c for c in default_cases(PROFILE)}


def _check(result):
    assert result.detected, f"{result.name}: detected as {result.detected_as}, expected {result.code}; {result.detail}"
    assert result.time_to_neutral_ms is not None, f"{result.name}: no neutral command found; {result.detail}"
    if result.code == "valve:NEUTRAL_TIMEOUT":
        # the valve's own timeout (2 ms, checked by a 1 kHz timer task): neutral within 3 ms
        assert result.time_to_neutral_ms <= MACHINE_TIMING.valve_timeout * 1000 + PERIOD * 1000 + 1e-6
    else:
        # a neutral command on the bus within 2 control periods of the fault becoming detectable
        assert result.time_to_neutral_ms <= 2 * PERIOD * 1000 + 1e-6, result
    assert result.recovered, f"{result.name}: no recovery after the reset; {result.detail}"
    assert result.crashed == [], f"{result.name}: an exception escaped {result.crashed}"


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_fault_matrix(name, tmp_path):
    (result,) = run_matrix(PROFILE, cases=[CASES[name]], progress=lambda *_: None, workdir=tmp_path,
                           bus=f"udp_multicast:239.74.166.{10 + list(CASES).index(name)}:"
                               f"{43500 + list(CASES).index(name)}")
    _check(result)
    if result.code == "valve:NEUTRAL_TIMEOUT":
        # the cylinders stop once the valves are neutral: they ring on their oil springs, and only leakage
        # lets them creep
        m = result.measures
        assert m, result.detail
        assert all(d <= leak for d, leak in zip(m["drift_mm_s"], m["leakage_drift_mm_s"])), result.detail
        assert max(m["ringing_mm"]) < 2.0, result.detail


def test_a_recording_that_lost_frames_says_so():
    """The matrix judges from a second listener's recording; a listener that fell behind (its socket
    buffer overflowed) loses frames, which would look like a slow or missing reaction. The plant's
    sim.tick numbers show the gap, so the case is reported as a lossy measurement and run again."""
    from exhil.judging.judge import build_timeline
    contract = BusContract.from_profile(PROFILE)
    frames = [(0.0, m) for k in (0, 1, 2, 5, 6, 9) for m in contract.encode_roles({"sim.tick": k})]
    tl = build_timeline(frames, contract, PERIOD, "arm")
    assert tl.lost_ticks == 2 + 2 and tl.ticks == 10


def test_the_judge_sees_a_fault_when_the_gateway_supervisor_does():
    """"Detectable" is the gateway's own supervisor, built from the profile, fed the recorded frames: sensor
    noise from tick 100 on a smooth ramp is seen within a few samples (the supervisor's window holds the
    smooth ones before it; the copy of the rules the judge held before started its window at the injection
    and said 18 ticks here, 10 ticks late in the matrix), and a profile that allows more noise has none."""
    import dataclasses
    from exhil.judging.judge import build_timeline, detectable_tick
    from gateway.supervisor import Limits
    contract = BusContract.from_profile(PROFILE)
    rng = np.random.default_rng(1)
    frames = []
    for k in range(300):
        noise = 3e-4 * rng.standard_normal() if k >= 100 else 0.0
        frames += [(0.0, m) for m in contract.encode_roles(
            {"boom.position": 0.3 + 1e-4 * k + noise, "arm.position": 0.3, "bucket.position": 0.3}, CanFrame.build)]
        frames += [(0.0, m) for m in contract.encode_roles({"sim.tick": k}, CanFrame.build)]
    tl = build_timeline(frames, contract, PERIOD, "arm")
    case = CASES["sensor noise (0.3 mm)"]
    det = detectable_tick(case, tl, PROFILE, 100)
    assert det is not None and 100 <= det < 100 + Limits().noise_window // 2, det      # 104; the copy said 118
    assert detectable_tick(case, tl, dataclasses.replace(PROFILE, supervision={"noise_rms": 0.01}), 100) is None


@pytest.mark.vcan
@pytest.mark.parametrize("name", ["bad CRC", "frame loss, burst of 20", "E-stop in mid-motion",
                                  "gateway killed in mid-motion"])
def test_fault_matrix_over_vcan(name, tmp_path):
    (result,) = run_matrix(PROFILE, cases=[CASES[name]], progress=lambda *_: None, workdir=tmp_path,
                           bus="socketcan:vcan0")
    _check(result)


# ---------------------------------------------------------------------------- the ECU interlock
def test_no_drive_without_the_ecu_enable():
    """With the ECU left in OFF (no autostart) the gateway never sends a non-neutral command."""
    cfg = RunConfig()
    profile = resolve_profile(cfg)
    seen = []

    def on_tick(t, plant, ecu, gateway):
        if ecu.autostart:
            ecu.autostart = ecu._autostart_pending = False
        seen.append((gateway.command.driving, float(np.max(np.abs(plant.spools)))))

    from exhil.running import run as run_mod
    orig = run_mod.build_ecu
    run_mod.build_ecu = lambda bus, profile, **kw: orig(bus, profile, autostart=False)
    try:
        gateway, clock, wall, nodes = run_embedded_lockstep(cfg, profile, on_tick=on_tick, max_time=1.0)
    finally:
        run_mod.build_ecu = orig
    assert nodes["ecu"].mode == "OFF"
    assert not any(d for d, _ in seen)
    assert max(s for _, s in seen) == 0.0
    assert gateway.stats.neutral_ticks == gateway.stats.ticks


def test_ecu_refuses_auto_without_a_live_gateway_and_leaves_auto_when_it_goes_silent():
    from ecu_sim.node import EcuNode
    profile = load_profile("bench").with_bus(BusSpec.parse("virtual:ecu-interlock"))
    contract = BusContract.from_profile(profile)
    bus = can.Bus(interface="virtual", channel="ecu-interlock")
    gw_bus = can.Bus(interface="virtual", channel="ecu-interlock")
    try:
        ecu = EcuNode(bus, contract, profile)
        ecu.step(0.0)
        assert not ecu.request("MODE_AUTO") and ecu.mode == "OFF"      # no gateway heartbeat yet
        gw_contract = BusContract.from_profile(profile)
        for msg in gw_contract.encode_roles({"gateway.state": 1}, CanFrame.build):
            gw_bus.send(msg)
        ecu.step(0.001)
        assert ecu.request("MODE_AUTO") and ecu.mode == "AUTO" and ecu.enable
        t = 0.001
        while ecu.mode == "AUTO" and t < 1.0:
            t += PERIOD
            ecu.step(t)
        assert ecu.mode == "MANUAL" and not ecu.enable
        assert t - 0.001 <= profile.timing.heartbeat_timeout + 2 * PERIOD
        ecu.request("ESTOP")
        assert ecu.mode == "ESTOP" and not ecu.request("MODE_AUTO")     # latched until RESET
        ecu.request("RESET")
        assert ecu.mode == "OFF" and ecu.reset_seq == 1
    finally:
        bus.shutdown()
        gw_bus.shutdown()


# ---------------------------------------------------------------------------- checks without a bus
def _supervisor():
    return Supervisor(MACHINE_TIMING, np.array([0.59, 0.67, 0.62]))   # a real machine's timeouts


def test_overrun_streak_is_a_fault():
    sup = _supervisor()
    pos, times = np.full(3, 0.1), np.zeros(3)
    for k, overruns in enumerate([0, 1, 2]):
        v = sup.evaluate(k * PERIOD, pos, times, ecu_age=0.0, ecu_enabled=True, estop=False, overruns=overruns)
        assert v.fault is Fault.NONE
    v = sup.evaluate(3 * PERIOD, pos, times, ecu_age=0.0, ecu_enabled=True, estop=False, overruns=3)
    assert v.fault is Fault.OVERRUN_STREAK and not v.may_move


def test_error_frames_report_bus_error_and_bus_off():
    sup = _supervisor()
    sup.on_foreign_frame(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)), 0.0)
    assert sup.fault is Fault.BUS_ERROR
    sup = _supervisor()
    sup.on_foreign_frame(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)), 0.0)  # CAN_ERR_BUSOFF
    assert sup.fault is Fault.BUS_OFF


def test_a_failing_send_is_a_bus_error_not_a_crash():
    """The gateway's bus goes away under it: the loop keeps running, reports BUS_ERROR, drives nothing."""
    profile = resolve_profile(RunConfig()).with_bus(BusSpec.parse("virtual:gone"))
    bus = can.Bus(interface="virtual", channel="gone")
    gw = build_gateway(bus, profile, RunConfig())
    bus.shutdown()                       # every send now raises CanOperationError
    for k in range(5):
        gw.step(k * PERIOD)
    assert gw.send_errors >= 5
    assert gw.supervisor.fault is Fault.BUS_ERROR


class _QueueFullAtFirst(VirtualBus):
    """A virtual bus whose first `refusals` sends fail as SocketCAN's do when the transmit queue is full
    (python-can raises ENOBUFS at once, whatever the timeout)."""

    def __init__(self, *args, refusals: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.refusals = refusals

    def send(self, msg, timeout=None):
        if self.refusals > 0:
            self.refusals -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        super().send(msg, timeout)


def test_a_full_transmit_queue_is_waited_for_within_the_send_timeout_then_reported():
    """A frame the kernel cannot queue yet is sent once it can (within the node's send timeout), so a
    lockstep peer does not see a counter gap; past the timeout the error still reaches the node."""
    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
    with _QueueFullAtFirst(channel="enobufs", refusals=3) as tx, can.Bus(interface="virtual", channel="enobufs") as rx:
        send_frame(tx, msg, timeout=0.5)
        assert tx.refusals == 0 and rx.recv(1.0).arbitration_id == 0x123
        tx.refusals = 10 ** 6
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError):
            send_frame(tx, msg, timeout=0.01)
        assert time.monotonic() - t0 < 0.5
        tx.refusals = 0
    with can.Bus(interface="virtual", channel="gone2") as gone:
        gone.shutdown()
        t0 = time.monotonic()
        with pytest.raises(can.CanError):            # not a full queue: raised at once, not retried
            send_frame(gone, msg, timeout=5.0)
        assert time.monotonic() - t0 < 1.0


class _NanLaw:
    """A law of another package (no kernels: the gateway ticks it through the parts' methods) whose output
    turns NaN."""

    def __init__(self, law):
        self.law = law

    def reset(self, error0):
        self.law.reset(error0)

    def update(self, error):
        return self.law.update(error) * np.nan


@pytest.mark.parametrize("path", ["compiled", "by-parts"])
def test_a_non_finite_controller_output_is_a_fault(path):
    """The shipped law in the gateway's compiled tick (its gains turned NaN) and a Python law through the
    parts' methods (its output NaN): either way a fault, and neutral."""
    cfg = RunConfig()
    profile = resolve_profile(cfg)
    bad = {"hit": False}

    def on_tick(t, plant, ecu, gateway):
        if t >= 0.5 and not bad["hit"]:
            bad["hit"] = True
            if path == "compiled":
                gateway.controller._p[:] = np.nan                  # the law returns NaN from now on
            else:
                gateway.core.controller = _NanLaw(gateway.core.controller)
    gateway, *_ = run_embedded_lockstep(cfg, profile, on_tick=on_tick, max_time=0.6)
    assert gateway.supervisor.fault is Fault.NONFINITE_OUTPUT
    assert gateway.supervisor.fault_reason == "controller output is not finite"
    assert not gateway.command.driving and np.all(gateway.command.command == 0.0)


# ---------------------------------------------------------------------------- random frames
CONTRACT = BusContract.from_profile(PROFILE)
KNOWN_IDS = sorted({c.frame_id for c in CONTRACT.codecs.values()})

frames = st.builds(
    lambda fid, ext, data: can.Message(arbitration_id=fid & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                                       data=data),
    st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x1FFFFFFF)), st.booleans(), st.binary(max_size=8))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=50))
def test_random_frames_never_raise_and_never_move_the_machine(batch):
    """Random frames into every decoder and into a gateway that the ECU has enabled: nothing raises;
    a non-neutral command only ever goes out with three valid, fresh, plausible positions."""
    profile = resolve_profile(RunConfig()).with_bus(BusSpec.parse("virtual:fuzz"))
    bus = can.Bus(interface="virtual", channel="fuzz")
    out = can.Bus(interface="virtual", channel="fuzz")
    try:
        gw = build_gateway(bus, profile, RunConfig())
        gw.measurements.ecu_mode, gw.measurements.ecu_enable, gw.measurements.ecu_time = choice_value(gw.contract, "ecu.mode", "AUTO"), True, 0.0     # enabled from the start
        for k, msg in enumerate(batch):
            CONTRACT.decode(msg)                                             # must not raise
            out.send(msg)
            t = k * PERIOD
            gw.measurements.ecu_time = t
            gw.step(t)
            sent = gw.command.command
            if np.any(sent != 0.0):
                assert gw.command.driving
                assert np.all(np.isfinite(gw.measurements.tick_position))
                assert np.all(t - np.asarray(gw.measurements.position_time) <= profile.timing.sensor_timeout + 1e-9)
                assert gw.supervisor.fault is Fault.NONE
    finally:
        bus.shutdown()
        out.shutdown()


def test_100k_random_frames_through_decoders_and_supervisor():
    """The issue's bar: 100 000 random frames (known and unknown IDs, any DLC and payload; about half
    with a correct E2E CRC, so that they reach the plausibility checks) raise nothing and never give
    a non-neutral command without a valid, fresh sensor set."""
    rng = np.random.default_rng(20261213)
    profile = resolve_profile(RunConfig()).with_bus(BusSpec.parse("virtual:fuzz-bulk"))
    bus = can.Bus(interface="virtual", channel="fuzz-bulk")
    out = can.Bus(interface="virtual", channel="fuzz-bulk")
    decoded = valid = driven = 0
    try:
        gw = build_gateway(bus, profile, RunConfig())
        codecs = list(CONTRACT.codecs.values())
        for k in range(100_000):
            if rng.random() < 0.7:
                codec = codecs[rng.integers(len(codecs))]
                fid, ext = codec.frame_id, codec.message.is_extended_frame
                n = codec.message.length if rng.random() < 0.9 else int(rng.integers(0, 9))
            else:
                ext = bool(rng.random() < 0.5)
                fid = int(rng.integers(0, 0x1FFFFFFF if ext else 0x7FF))
                n = int(rng.integers(0, 9))
            data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
            msg = can.Message(arbitration_id=fid, is_extended_id=ext, data=data)
            if n >= 2 and rng.random() < 0.5:
                CONTRACT.reseal(msg)                       # a correct CRC over random content
            f = CONTRACT.decode(msg)
            decoded += f is not None
            valid += f is not None and f.valid
            out.send(msg)
            t = k * PERIOD
            gw.measurements.ecu_mode, gw.measurements.ecu_enable, gw.measurements.ecu_time = choice_value(gw.contract, "ecu.mode", "AUTO"), True, t
            gw.step(t)
            if np.any(gw.command.command != 0.0):
                driven += 1
                assert np.all(np.isfinite(gw.measurements.tick_position))
                assert np.all(t - np.asarray(gw.measurements.position_time) <= profile.timing.sensor_timeout + 1e-9)
                assert gw.supervisor.fault is Fault.NONE
        assert gw.stats.ticks == 100_000
        assert decoded > 50_000 and valid > 20_000          # the random frames did reach the checks
    finally:
        bus.shutdown()
        out.shutdown()
