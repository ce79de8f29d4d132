"""The bus contract: the DBC, the role mapping, E2E protection, bus load."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.busload import bus_load, frame_bits
from dbc.codec import BusContract, IntelLayout
from dbc.e2e import SequenceChecker, SequenceStatus, crc8h2f, profile2_crc
from exhil_lib.machine import JOINTS
from exhil_lib.profile import load_profile

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def profile():
    return load_profile("bench")


@pytest.fixture
def contract(profile):
    return BusContract.from_profile(profile)


def test_dbc_loads_strictly_and_every_frame_is_specified(profile):
    db = cantools.database.load_file(str(profile.dbc_path), strict=True)
    names = {m.name for m in db.messages}
    assert {"BOOM_POS", "ARM_POS", "BUCKET_POS", "VALVE_CMD", "GATEWAY_STATUS", "ECU_STATUS"} <= names
    for m in db.messages:
        assert m.senders, f"{m.name} has no sender"
        for s in m.signals:
            assert s.receivers, f"{m.name}.{s.name} has no receiver"
        if "SimulationOnly" in m.dbc.attributes and m.dbc.attributes["SimulationOnly"].value:
            continue
        if m.send_type == "Event":
            assert m.dbc.attributes["GenMsgDelayTime"].value > 0, f"event frame {m.name} has no minimum interval"
        else:
            assert m.cycle_time, f"{m.name} has no GenMsgCycleTime"


def test_every_frame_carries_counter_and_crc(profile):
    db = cantools.database.load_file(str(profile.dbc_path))
    for m in db.messages:
        # the lockstep clock frame (SimulationOnly) too: the lockstep nodes' time follows it
        spec = profile.e2e.get(m.name)
        assert spec and spec["scheme"] == "autosar-p2", f"{m.name} is not E2E protected"
        counter = m.get_signal_by_name(spec["counter"])
        crc = m.get_signal_by_name(spec["crc"])
        # AUTOSAR profile 2 layout: CRC in byte 0, counter in the low nibble of byte 1
        assert (crc.start, crc.length) == (0, 8)
        assert (counter.start, counter.length) == (8, 4)


def test_position_resolution_is_10_um_or_finer_and_covers_every_stroke(contract):
    from exhil_lib.machine import load_machine
    m = load_machine()
    for j in JOINTS:
        sig = contract.signal(f"{j}.position")
        assert sig.scale <= 10e-6
        assert sig.maximum >= m.cylinders[j].stroke
        assert sig.unit == "m"


def test_cantools_dump_reads_the_dbc(profile):
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(profile.dbc_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "VALVE_CMD" in out.stdout and "Cycle time:     1 ms" in out.stdout


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 255))
def test_fast_crc_equals_cantools_autosar_profile2(payload, data_id):
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


_MESSAGES = [m for f in ("excavator.dbc", "foreign_j1939.dbc")
             for m in cantools.database.load_file(ROOT / "dbc" / f).messages]


@pytest.mark.parametrize("message", _MESSAGES, ids=lambda m: m.name)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_fast_layout_packs_and_unpacks_exactly_as_cantools(message, data):
    """The codec's fast path for little-endian integer signals gives cantools' bytes and cantools' values."""
    assert IntelLayout.suits(message), f"{message.name} would fall back to cantools' slower path"
    layout = IntelLayout(message)
    values = {}
    for sig in message.signals:
        lo = sig.minimum if sig.minimum is not None else sig.conversion.raw_to_scaled(
            -(1 << (sig.length - 1)) if sig.is_signed else 0, False)
        hi = sig.maximum if sig.maximum is not None else sig.conversion.raw_to_scaled(
            (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1, False)
        values[sig.name] = data.draw(st.floats(min_value=float(lo), max_value=float(hi)))
    expected = message.encode(values, scaling=True, padding=False, strict=False)
    assert bytes(layout.pack(values)) == expected
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    assert layout.unpack(payload) == message.decode_simple(payload, decode_choices=False, scaling=True)


def test_crc8h2f_check_value():
    # AUTOSAR SWS CRC library: CRC8H2F of "123456789" is 0xDF
    assert crc8h2f(b"123456789") == 0xDF


def test_position_round_trip_with_counter_and_crc(contract):
    res = contract.resolution("boom.position")
    for k, value in enumerate([0.0, 0.123456, 0.5899, 0.33333]):
        (msg,) = contract.encode_roles({"boom.position": value, "boom.sensor_status": 0})
        assert msg.arbitration_id == contract.frame_id("boom.position")
        frame = contract.decode(msg)
        assert frame.valid and frame.counter == k % 16
        assert abs(frame.values["boom.position"] - value) <= res / 2 + 1e-12
        assert msg.data[0] == compute_profile2_crc(bytes(msg.data), 1)


def test_valve_command_round_trip(contract):
    cmd = {"boom.valve_command": 0.5, "arm.valve_command": -0.25, "bucket.valve_command": -1.0,
           "boom.valve_enable": 1, "arm.valve_enable": 1, "bucket.valve_enable": 1}
    msgs = contract.encode_roles(cmd)
    assert len(msgs) == 1 and len(msgs[0].data) == 8
    frame = contract.decode(msgs[0])
    assert frame.valid
    for j in JOINTS:
        assert frame.values[f"{j}.valve_command"] == pytest.approx(cmd[f"{j}.valve_command"], abs=1 / 32000)
        assert frame.values[f"{j}.valve_enable"] == 1


def test_counter_rolls_over_after_15(contract):
    counters = [contract.decode(contract.encode_roles({"arm.position": 0.1})[0]).counter for _ in range(20)]
    assert counters == [k % 16 for k in range(20)]


def test_corrupted_frames_are_reported_not_raised(contract):
    (msg,) = contract.encode_roles({"bucket.position": 0.2})
    bad_crc = can.Message(arbitration_id=msg.arbitration_id, data=bytes([msg.data[0] ^ 0x01]) + bytes(msg.data[1:]),
                          is_extended_id=False)
    f = contract.decode(bad_crc)
    assert not f.crc_ok and f.values == {}
    flipped = bytearray(msg.data)
    flipped[3] ^= 0x10                                   # a payload bit: the CRC must catch it
    f = contract.decode(can.Message(arbitration_id=msg.arbitration_id, data=flipped, is_extended_id=False))
    assert not f.crc_ok
    short = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data[:3]), is_extended_id=False)
    f = contract.decode(short)
    assert not f.length_ok and not f.valid
    assert contract.decode(can.Message(arbitration_id=0x7EF, data=b"\x00")) is None   # unknown ID


def test_sequence_checker_classifies_counters():
    c = SequenceChecker(max_delta=2)
    assert c.check(14) is SequenceStatus.INITIAL
    assert c.check(15) is SequenceStatus.OK
    assert c.check(0) is SequenceStatus.OK              # roll-over
    assert c.check(0) is SequenceStatus.REPEATED
    assert c.check(2) is SequenceStatus.OK_SOME_LOST
    assert c.check(7) is SequenceStatus.WRONG_SEQUENCE


def test_worst_case_frame_lengths():
    # Davis et al. 2007: 8-byte standard frame 135 bits, extended 160 bits worst case
    assert frame_bits(8, False) == 135 and frame_bits(8, True) == 160
    assert frame_bits(8, False, worst_case=False) == 111 and frame_bits(8, True, worst_case=False) == 131


def test_bus_load_of_the_bench_dbc_is_at_most_half_of_1_mbit(profile):
    db = cantools.database.load_file(str(profile.dbc_path))
    percent, loads = bus_load(db, 1_000_000)
    # what the 1 kHz frames alone cost: one 8-byte valve frame and three 4-byte position frames
    assert sum(f.bits_per_second for f in loads if f.interval_ms == 1.0) == 135_000 + 3 * 95_000
    assert percent <= 50.0
    out = subprocess.run([sys.executable, "-m", "exhil.cli", "busload", "--bitrate", "1000000"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    last = out.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"bus load: \d+\.\d %", last), last
    assert float(last.split()[2]) == pytest.approx(percent, abs=0.05)


@pytest.mark.parametrize("profile_name", ["bench", "foreign-j1939"])
def test_nodes_name_roles_not_frames(profile_name):
    """No node hard-codes a frame ID, a message or signal name of either DBC: they go through roles."""
    db = cantools.database.load_file(str(load_profile(profile_name).dbc_path))
    names = {m.name for m in db.messages} | {s.name for m in db.messages for s in m.signals}
    for pkg in ("gateway", "plant_server", "ecu_sim"):
        for path in (ROOT / pkg).rglob("*.py"):
            text = path.read_text()
            for name in names:
                assert not re.search(rf"\b{name}\b", text), f"{path.relative_to(ROOT)} names {name}"
            for m in db.messages:
                assert not re.search(rf"\b0x0*{m.frame_id:X}\b", text, re.I), \
                    f"{path.relative_to(ROOT)} hard-codes frame ID 0x{m.frame_id:X}"


def test_a_mapping_to_a_missing_signal_is_refused(profile):
    from dbc.codec import ContractError
    bad = dict(profile.signals)
    bad["boom.position"] = "BOOM_POS.NoSuchSignal"
    with pytest.raises(ContractError, match="NoSuchSignal"):
        BusContract.from_files(profile.dbc_path, bad, profile.e2e)
