"""Foreign hardware by configuration only: dbc/foreign_j1939.dbc behind profiles/foreign-j1939.toml.

The same nodes (gateway, simulated machine, ECU) run on a J1939-style bus with 29-bit identifiers, one
command frame per valve section, sensors in mm with their own offsets and a reversed one, set points
in percent, and the J1939-71 counter + checksum; and the S1 closed loop meets the bench's bar there,
with the bench's numbers up to quantisation.
"""

from __future__ import annotations

import json
import subprocess
import sys

import can
import cantools
import pytest
from cantools.j1939 import frame_id_unpack
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.busload import bus_load, frame_bits
from dbc.codec import BusContract, ContractError, choice_value
from dbc.e2e import Scheme, j1939_checksum
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS, load_machine
from exhil_lib.profile import load_profile

RMSE_BAR_MM = 2.0      # issue 2, the same bar as the bench (hil_tests/test_closed_loop.py)
MAXE_BAR_MM = 10.0


@pytest.fixture(scope="module")
def profile():
    return load_profile("foreign-j1939")


@pytest.fixture(scope="module")
def bench():
    return load_profile("bench")


@pytest.fixture
def contract(profile):
    return BusContract.from_profile(profile)


def _sim_only(m) -> bool:
    return "SimulationOnly" in m.dbc.attributes and bool(m.dbc.attributes["SimulationOnly"].value)


# ------------------------------------------------------------------------------------ the DBC
def test_foreign_dbc_loads_strictly_and_every_frame_is_specified(profile):
    db = cantools.database.load_file(str(profile.dbc_path), strict=True)
    assert profile.dbc_path.name == "foreign_j1939.dbc"
    for m in db.messages:
        assert m.senders, f"{m.name} has no sender"
        for s in m.signals:
            assert s.receivers, f"{m.name}.{s.name} has no receiver"
        if _sim_only(m):
            continue
        if m.send_type == "Event":
            assert m.dbc.attributes["GenMsgDelayTime"].value > 0, f"event frame {m.name} has no minimum interval"
        else:
            assert m.cycle_time, f"{m.name} has no GenMsgCycleTime"


def test_cantools_dump_reads_it_as_j1939(profile):
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(profile.dbc_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "PGN:            0x0ef00" in out.stdout and "Cycle time:     1 ms" in out.stdout


def test_every_frame_is_29_bit_j1939(contract):
    for codec in contract.codecs.values():
        m = codec.message
        assert m.is_extended_frame and m.protocol == "j1939", m.name
        assert m.frame_id > 0x7FF


def test_three_sensors_one_pgn_three_source_addresses(contract):
    ids = [frame_id_unpack(contract.frame_id(f"{j}.position")) for j in JOINTS]
    pgns = {(i.pdu_format << 8) | i.pdu_specific for i in ids}
    assert pgns == {0xFF20}                                   # proprietary B, the same PG from each sensor
    assert len({i.source_address for i in ids}) == 3


def test_one_command_frame_per_valve_addressed_to_that_valve(contract):
    messages = [contract.message_for_role(f"{j}.valve_command") for j in JOINTS]
    assert len(set(messages)) == 3                            # one frame per valve
    for j in JOINTS:
        codec = contract.codec_for_role(f"{j}.valve_command")
        valve_roles = [r for r in codec.roles if r.endswith(".valve_command")]
        assert valve_roles == [f"{j}.valve_command"]          # and nothing of another valve on it
        cmd = frame_id_unpack(codec.frame_id)
        status = frame_id_unpack(contract.frame_id(f"{j}.valve_state"))
        assert cmd.pdu_format == 0xEF                         # proprietary A, destination specific
        assert cmd.pdu_specific == status.source_address      # to the section that reports its status
        assert cmd.source_address == frame_id_unpack(contract.frame_id("gateway.state")).source_address
    # the gateway's whole output per tick: three 4-byte frames
    msgs = contract.encode_roles({**{f"{j}.valve_command": 0.1 for j in JOINTS},
                                  **{f"{j}.valve_enable": 1 for j in JOINTS}})
    assert len(msgs) == 3 and {len(m.data) for m in msgs} == {4} and all(m.is_extended_id for m in msgs)


def test_every_role_of_the_bench_is_mapped_and_the_contract_differs(profile, bench):
    assert set(profile.signals) == set(bench.signals)         # every role the nodes use
    foreign = BusContract.from_profile(profile)
    ours = BusContract.from_profile(bench)
    for role in bench.signals:
        assert foreign.frame_id(role) != ours.frame_id(role), role
    assert profile.bus.bitrate == 1_000_000 and not profile.bus.fd


def test_position_resolution_is_10_um_or_finer_and_covers_every_stroke(profile, contract):
    machine = load_machine(profile.machine)
    for j in JOINTS:
        cal = profile.calibration[j]
        sig = contract.signal(f"{j}.position")
        assert sig.unit == "mm"
        assert sig.scale * cal.scale <= 10e-6                 # one raw step in metres
        ends = [cal.to_signal(-0.005), cal.to_signal(machine.cylinders[j].stroke + 0.005)]
        assert sig.minimum <= min(ends) and max(ends) <= sig.maximum, (j, ends)
    assert profile.calibration["arm"].sign == -1              # the reversed sensor


# that no node names a frame of this DBC either: hil_tests/test_dbc.py::test_nodes_name_roles_not_frames


# ------------------------------------------------------------------------------------ E2E
def spn4207(data: bytes, frame_id: int, checksum_byte: int) -> int:
    """SAE J1939-71 SPN 4207 (TSC1 message checksum), written out as the standard states it:
    Checksum = Byte1 + .. + Byte7 + (message counter & 0x0F) + the four message ID bytes;
    Message Checksum = (((Checksum >> 6) & 0x03) + (Checksum >> 3) + Checksum) & 0x07."""
    counter = data[checksum_byte] & 0x0F
    cs = sum(b for i, b in enumerate(data) if i != checksum_byte) + counter
    cs += sum((frame_id >> s) & 0xFF for s in (0, 8, 16, 24))
    return (((cs >> 6) & 0x03) + (cs >> 3) + cs) & 0x07


def test_j1939_checksum_worked_example():
    # TSC1 from source 0x03 (ID 0x0C000003): bytes 1..7 = 01 FF FF FF FF FF FF, counter 6:
    # 1 + 6*255 + 6 + (0x03 + 0x00 + 0x00 + 0x0C) = 1552; (1552>>6 & 3) + (1552>>3) + 1552 = 0 + 194 + 1552
    # = 1746; 1746 & 7 = 2
    frame = bytes([0x01, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x06])
    assert j1939_checksum(frame, 0x0C000003, 7) == 2 == spn4207(frame, 0x0C000003, 7)


@settings(max_examples=400, deadline=None)
@given(payload=st.binary(min_size=2, max_size=8), frame_id=st.integers(0, 0x1FFFFFFF), data=st.data())
def test_j1939_checksum_is_the_spn_4207_formula(payload, frame_id, data):
    b = data.draw(st.integers(0, len(payload) - 1))
    assert j1939_checksum(payload, frame_id, b) == spn4207(payload, frame_id, b)


def test_every_frame_that_moves_or_reports_the_machine_is_protected(profile, contract):
    db = cantools.database.load_file(str(profile.dbc_path))
    for m in db.messages:                 # the lockstep clock (SimulationOnly) too: nodes' time follows it
        spec = profile.e2e.get(m.name)
        assert spec and spec["scheme"] == "j1939-checksum", f"{m.name} is not protected"
        counter, checksum = m.get_signal_by_name(spec["counter"]), m.get_signal_by_name(spec["crc"])
        b = spec["checksum_byte"]
        assert b == m.length - 1                              # the last byte, as byte 8 of TSC1
        assert (counter.start, counter.length) == (8 * b, 4)  # counter: bits 1-4
        assert (checksum.start, checksum.length) == (8 * b + 4, 4)   # checksum: bits 5-8
        assert contract.codecs[m.name].e2e.scheme is Scheme.J1939


def test_round_trip_with_counter_and_checksum(profile, contract):
    cal = profile.calibration
    for k, y in enumerate([0.0, 0.123456, 0.5899, 0.33333, 0.67]):
        for j in JOINTS:
            (msg,) = contract.encode_roles({f"{j}.position": cal[j].to_signal(y), f"{j}.sensor_status": 0})
            assert msg.is_extended_id and msg.arbitration_id == contract.frame_id(f"{j}.position")
            frame = contract.decode(msg)
            assert frame.valid and frame.counter == k % 16
            assert abs(cal[j].to_position(frame.values[f"{j}.position"]) - y) <= 2.5e-6 + 1e-12
            assert msg.data[3] >> 4 == spn4207(bytes(msg.data), msg.arbitration_id, 3)
            assert (msg.data[2] >> 6) == 0b11                 # reserved bits sent as 1s (J1939)
    fresh = BusContract.from_profile(profile)
    counters = [fresh.decode(fresh.encode_roles({"arm.position": 100.0})[0]).counter for _ in range(20)]
    assert counters == [k % 16 for k in range(20)]           # 0, 1, .. 15, 0, ..


def test_valve_commands_in_percent_through_the_scaling(contract):
    assert contract.scale_factor("boom.valve_command") == 100.0
    assert contract.resolution("boom.valve_command") == pytest.approx(1 / 12800)
    for value in (0.5, -0.25, 1.0, -1.0, 0.0, 0.012345, 1.7, -3.0):
        (msg,) = contract.encode_roles({"arm.valve_command": value, "arm.valve_enable": 1})
        raw = msg.data[0] | msg.data[1] << 8
        expected = min(max(value, -1.0), 1.0)
        assert raw == round((expected * 100 + 251) * 128)     # J1939 SLOT percent: 1/128 %/bit, -251 %
        frame = contract.decode(msg)
        assert frame.values["arm.valve_command"] == pytest.approx(expected, abs=1 / 25600)
        assert frame.values["arm.valve_command"] == contract.quantise("arm.valve_command", value)
    (neutral,) = contract.encode_roles({"bucket.valve_command": 0.0, "bucket.valve_enable": 0})
    assert neutral.data[0] | neutral.data[1] << 8 == 32128    # 0 % exactly
    assert contract.decode(neutral).values == {"bucket.valve_command": 0.0, "bucket.valve_enable": 0}


def test_scaling_table_is_checked(profile):
    with pytest.raises(ContractError, match="maps no signal"):
        BusContract.from_files(profile.dbc_path, profile.signals, profile.e2e, scaling={"boom.nothing": 2.0})
    with pytest.raises(ContractError, match="non-zero"):
        BusContract.from_files(profile.dbc_path, profile.signals, profile.e2e, scaling={"boom.valve_command": 0})


def test_corruption_is_detected(contract):
    (msg,) = contract.encode_roles({"bucket.position": 321.0})
    ident = dict(arbitration_id=msg.arbitration_id, is_extended_id=True)
    bad = bytearray(msg.data)
    bad[3] ^= 0x10                                            # the checksum itself
    assert not contract.decode(can.Message(data=bad, **ident)).crc_ok
    bad = bytearray(msg.data)
    bad[3] = (bad[3] & 0xF0) | ((bad[3] + 1) & 0x0F)          # the counter (a repeated or skipped frame)
    assert not contract.decode(can.Message(data=bad, **ident)).crc_ok
    f = contract.decode(can.Message(data=bytes(msg.data[:3]), **ident))
    assert not f.length_ok and not f.valid
    # the same number as an 11-bit ID, or another source address: not this frame
    assert contract.decode(can.Message(arbitration_id=msg.arbitration_id & 0x7FF, data=msg.data,
                                       is_extended_id=False)) is None
    assert contract.decode(can.Message(arbitration_id=msg.arbitration_id ^ 0x0F, data=msg.data,
                                       is_extended_id=True)) is None
    # every single-bit error of the payload: the 3-bit J1939 checksum misses a few (it is a sum, not a
    # CRC; CAN's own CRC-15 guards the wire). Measured over many frames: detected >= 99.5 %.
    tot = missed = 0
    for value in range(0, 600, 7):
        (m,) = contract.encode_roles({"boom.position": value + 0.125, "boom.sensor_status": 0})
        for byte in range(4):
            for bit in range(8):
                d = bytearray(m.data)
                d[byte] ^= 1 << bit
                tot += 1
                missed += contract.decode(can.Message(arbitration_id=m.arbitration_id, data=d,
                                                      is_extended_id=True)).crc_ok
    assert missed / tot <= 0.005, (missed, tot)


def test_choices_by_name_not_number(contract, bench):
    """The foreign MCU numbers its modes and requests differently: the nodes use names."""
    ours = BusContract.from_profile(bench)
    assert choice_value(contract, "ecu.mode", "AUTO") != choice_value(ours, "ecu.mode", "AUTO")
    for role, names in {"ecu.mode": ["OFF", "MANUAL", "AUTO", "ESTOP"],
                        "bench.request": ["NONE", "MODE_OFF", "MODE_MANUAL", "MODE_AUTO", "ESTOP", "RESET",
                                          "START_CYCLE", "STOP_CYCLE"],
                        "gateway.state": ["INIT", "STANDBY", "ACTIVE", "FAULT", "JOG"],
                        "boom.valve_state": ["ACTIVE", "NEUTRAL_TIMEOUT", "NEUTRAL_E2E", "NEUTRAL_DISABLED"]}.items():
        for name in names:
            choice_value(contract, role, name)                # raises if a name is missing
    from gateway.supervisor import Fault
    for fault in Fault:                                       # the gateway writes its own fault codes
        assert choice_value(contract, "gateway.fault", fault.name) == int(fault)


def test_an_estop_request_over_the_foreign_bus(profile):
    """A service-tool request frame in, the MCU status frame out, both by role."""
    import uuid
    from ecu_sim.node import EcuNode
    from exhil_lib.busio import open_bus
    from exhil_lib.profile import BusSpec
    spec = BusSpec(interface="virtual", channel=f"foreign-{uuid.uuid4().hex[:8]}")
    contract = BusContract.from_profile(profile)
    ecu_bus, tool = open_bus(spec), open_bus(spec)
    try:
        ecu = EcuNode(ecu_bus, contract, profile)
        ecu.step(0.0)
        tool.send(contract.encode_roles({"bench.request": choice_value(contract, "bench.request", "ESTOP"),
                                         "bench.argument": 0}, CanFrame.build)[0])
        ecu.step(0.001)
        assert ecu.mode == "ESTOP"
        statuses = []
        while (m := tool.recv(0.05)) is not None:
            f = contract.decode(m)
            if f is not None and f.message == contract.message_for_role("ecu.mode"):
                statuses.append(f)
        last = statuses[-1]
        assert last.valid and last.values["ecu.mode"] == 8 and last.values["ecu.estop"] == 1   # foreign numbers
    finally:
        ecu_bus.shutdown()
        tool.shutdown()


# ------------------------------------------------------------------------------------ bus load
def test_bus_load(profile):
    db = cantools.database.load_file(str(profile.dbc_path))
    percent, loads = bus_load(db, 1_000_000)
    fast = [f for f in loads if f.interval_ms == 1.0]
    assert len(fast) == 6 and all(f.extended and f.length == 4 for f in fast)
    assert sum(f.bits_per_second for f in fast) == 6 * 120_000
    assert percent == pytest.approx(75.69, abs=0.01)          # MCU_STATUS 8 bytes, SVC_REQUEST 5 (client numbers)
    assert percent < 100.0                                    # schedulable at 1 Mbit/s ...
    assert bus_load(db, 500_000)[0] > 100.0                   # ... but not at 500 kbit/s at 1 kHz
    # Why not <= 50 % as on the bench: six 29-bit frames a millisecond (three sensors, three valves)
    # cost at least 6 x 90 bits even with one data byte each, worst-case stuffing: 54 % of 1 Mbit/s.
    # The bench gets 46.2 % with 11-bit IDs and all three spools in one frame.
    assert 6 * frame_bits(1, True) * 1000 / 1_000_000 > 0.5
    out = subprocess.run([sys.executable, "-m", "exhil.cli", "busload", "--profile", "foreign-j1939",
                          "--bitrate", "1000000"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    last = out.stdout.strip().splitlines()[-1]
    assert float(last.split()[2]) == pytest.approx(percent, abs=0.05)


# ------------------------------------------------------------------------------------ closed loop
def _same_metrics(a: dict, b: dict) -> None:
    for j in JOINTS:
        assert a["joints"][j]["rmse_mm"] == b["joints"][j]["rmse_mm"], j
        assert a["joints"][j]["maxe_mm"] == b["joints"][j]["maxe_mm"], j


def _meets_the_bar(r: dict) -> None:
    assert r["average"]["rmse_mm"] <= RMSE_BAR_MM, r["joints"]
    for j in JOINTS:
        assert r["joints"][j]["maxe_mm"] <= MAXE_BAR_MM, (j, r["joints"][j])


def _close(a: float, b: float, rel: float = 0.10, floor: float = 0.05) -> bool:
    return abs(a - b) <= max(floor, rel * abs(b))             # mm: quantisation and scaling only


@pytest.fixture(scope="module")
def foreign_s1():
    from exhil.running.run import RunConfig, run
    return run(RunConfig(profile="foreign-j1939"))


@pytest.fixture(scope="module")
def bench_s1():
    from exhil.running.run import RunConfig, run
    return run(RunConfig())


@pytest.mark.slow
def test_s1_on_the_foreign_profile_meets_the_bar_and_matches_the_bench(foreign_s1, bench_s1):
    r, b = foreign_s1, bench_s1
    assert r["profile"] == "foreign-j1939" and r["processes"] == "single"
    assert r["samples"] == 22001                              # ran to the end
    loop = r["loop"]
    assert loop["faults"]["latched"] == "NONE" and loop["neutral_ticks"] == 0
    assert loop["frames_out"] >= 3 * loop["ticks"]            # three valve frames a tick
    assert loop["frames_in"] >= 3 * loop["ticks"]
    for j in JOINTS:
        assert _close(r["joints"][j]["rmse_mm"], b["joints"][j]["rmse_mm"]), (j, r["joints"][j], b["joints"][j])
        # MAXE is one worst sample: more sensitive to the other command grid (1/128 % vs 1/32000)
        assert _close(r["joints"][j]["maxe_mm"], b["joints"][j]["maxe_mm"], 0.20, 0.10), (j, r["joints"][j], b["joints"][j])
    assert _close(r["average"]["rmse_mm"], b["average"]["rmse_mm"])
    _meets_the_bar(r)                     # the same bar as the bench (issue 2)


@pytest.mark.slow
def test_bus_free_simulation_equals_the_foreign_bus(foreign_s1):
    """The [scaling] and [calibration] quantisers reproduce the frames exactly."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    _same_metrics(simulate(RunConfig(profile="foreign-j1939")).metrics, foreign_s1)


def _run_cli(args, timeout):
    out = subprocess.run([sys.executable, "-m", "exhil.cli", *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


@pytest.mark.slow
def test_foreign_profile_in_separate_processes_over_udp_multicast(tmp_path):
    """Plant and MCU as their own processes: the same numbers as the embedded run (which equals the
    bus-free simulation, test above)."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    path = tmp_path / "out.json"
    _run_cli(["run", "--profile", "foreign-j1939", "--bus", "udp_multicast:239.74.170.1:43700",
              "--json", str(path)], 600)
    r = json.loads(path.read_text())
    assert r["processes"] == "multi" and r["profile"] == "foreign-j1939"
    assert r["samples"] == 22001
    _same_metrics(r, simulate(RunConfig(profile="foreign-j1939")).metrics)
    _meets_the_bar(r)


@pytest.mark.vcan
def test_foreign_profile_over_socketcan_vcan0(tmp_path):
    """29-bit frames through the kernel (extended-ID filters), plant and MCU in their own processes: the
    first seconds of S1, equal to the bus-free simulation bit for bit (the whole cycle on this profile is
    run over udp_multicast above; syscalls in user-mode Linux are slow)."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    from exhil.studies.tune import short_scenario
    scenario = short_scenario("s1", 5.0, tmp_path)
    path = tmp_path / "out.json"
    _run_cli(["run", "--profile", "foreign-j1939", "--bus", "socketcan:vcan0", "--mode", "lockstep",
              "--scenario", scenario, "--json", str(path)], 1500)
    r = json.loads(path.read_text())
    assert r["bus"] == {"interface": "socketcan", "channel": "vcan0"} and r["processes"] == "multi"
    sim = simulate(RunConfig(profile="foreign-j1939", scenario=scenario))
    assert r["samples"] == len(sim.position) > 3000          # S1 to its last waypoint before 5 s (3.65 s)
    _same_metrics(r, sim.metrics)
