"""A CANopen machine (issue 13): the master's bring-up configures and starts the devices, and each refusal
is one clear line:

- the bring-up on a real python-can bus, the COB-ID change a strict device accepts, the refusals (wrong
  identity, SDO abort, missing node) and the preflight scan that only listens;
- the devices in a separate process over udp_multicast, and `exhil canopen devices` refusing a malformed
  injection;
- a listen-only gateway that brings up nothing, a gateway whose devices do not answer, its preflight, and
  the bench's fault injection refused on a CANopen profile.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import can
import pytest

from dbc.canopen_map import sync_frame
from dbc.codec import BusContract
from exhil_lib.errors import RunFailed, UserError
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from gateway.canopen_master import BringUpRefused, CanopenMaster, scan
from gateway.supervisor import Fault
from plant_server.canopen_devices import CanopenDevices
# the fixtures are imported so pytest finds them in this module
from hil_tests.canopen_helpers import POSITIONS, _channel, cfg, gateway_bus, profile, served


# ------------------------------------------------------------------------------------------- bring-up
def test_bringup_configures_and_starts_every_device(served, gateway_bus, cfg):
    report = CanopenMaster(gateway_bus, cfg).bring_up()
    dev = served.devices
    for spec in cfg.nodes:
        d = dev[spec.name]
        assert d.nmt_state == 5
        assert d.od.read(0x1017, 0) == 10                       # heartbeat 10 ms from the profile
        for p in spec.pdos:
            comm = (0x1800 if p.direction == "tpdo" else 0x1400) + p.number - 1
            mapping = comm + 0x200
            assert d.od.read(comm, 2) == p.transmission
            assert d.od.read(comm, 5) == round(p.event_timer * 1000)
            assert d.od.read(mapping, 0) == len(p.mapping)
            assert [d.od.read(mapping, k + 1) >> 8 for k in range(len(p.mapping))] == [(i << 8) | s for i, s in p.mapping]
            assert not d.od.read(comm, 1) & 0x80000000          # enabled
    for v in dev.valves:
        assert v.state == "ACTIVE"
    rep = {n.name: n for n in report.nodes}
    assert rep["bucket_valve"].dsm_state == "ACTIVE" and rep["arm_sensor"].identity["serial"] == 0x1012
    assert report.seconds < 5.0


def test_bringup_changes_a_cob_id_the_way_a_strict_device_accepts(served, gateway_bus, cfg):
    """The shared set-point RPDO (210h) replaces each valve's pre-defined one (220h + n, valid after the
    reset): the old COB-ID invalidated first, then the new one, invalid, then validated. The emulated devices
    refuse a COB-ID change while the PDO exists (hil_tests/test_canopen_cia301.py)."""
    tap = can.Bus(interface="virtual", channel=served.channel)
    try:
        CanopenMaster(gateway_bus, cfg).bring_up()
        writes = []
        while (m := tap.recv(0)) is not None:
            d = m.data
            if m.arbitration_id == 0x600 + 0x22 and d[0] & 0xE0 == 0x20 and d[1:4] == b"\x00\x14\x01":   # 1400h:01
                writes.append(int.from_bytes(d[4:8], "little"))
    finally:
        tap.shutdown()
    assert writes == [0x80000222, 0x80000210, 0x00000210]
    assert served.devices["arm_valve"].od.read(0x1400, 1) == 0x210


def _refusal(gateway_bus, cfg):
    with pytest.raises(BringUpRefused) as e:
        CanopenMaster(gateway_bus, cfg).bring_up()
    assert isinstance(e.value, RunFailed) and not isinstance(e.value, UserError) and "\n" not in str(e.value)
    return e.value


def test_bringup_refuses_a_wrong_identity(served, gateway_bus, cfg):
    served.devices.inject("arm_valve", "wrong_identity", product=0x409)
    err = _refusal(gateway_bus, cfg)
    assert err.fault is Fault.CANOPEN_IDENTITY and err.node == "arm_valve"
    assert "arm_valve (node 0x22)" in str(err) and "product code 0x00000409, the EDS says 0x00000408" in str(err)
    assert "cia408_valve.eds" in str(err)


def test_bringup_refuses_an_sdo_abort_naming_the_object(served, gateway_bus, cfg):
    served.devices.inject("bucket_sensor", "abort_sdo", index=0x1800, sub=2, code=0x08000022)
    err = _refusal(gateway_bus, cfg)
    assert err.fault is Fault.CANOPEN_SDO_ABORT and err.node == "bucket_sensor"
    assert "08000022h" in str(err) and "1800h:02" in str(err) and "Transmission type" in str(err)
    assert served.devices["bucket_sensor"].nmt_state == 0x7F        # nothing was started


def test_a_refused_bring_up_exits_1_in_one_line_and_a_wrong_command_line_2(tmp_path):
    """`exhil canopen bringup` against devices (their own process) of which one aborts an SDO download: the
    machine said no, the command line was right: one line on stderr and exit 1, as a run that failed
    (docs/operation.md, Endings). Before, it exited 2, the code of a user's mistake. A mistake in the
    command line (a profile without [canopen]) is still 2."""
    group = f"udp_multicast:239.74.173.{os.getpid() % 200 + 20}:{44800 + os.getpid() % 100}"
    devices = subprocess.Popen([sys.executable, "-m", "exhil.cli", "canopen", "devices", "--bus", group,
                                "--duration", "60", "--inject", "bucket_sensor:abort_sdo:index=0x1800,sub=2,code=0x08000022"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "CANopen devices of canopen" in devices.stdout.readline()
        p = subprocess.run([sys.executable, "-m", "exhil.cli", "canopen", "bringup", "--bus", group, "--hold", "0.1"],
                           capture_output=True, text=True, timeout=120)
    finally:
        devices.terminate()
        devices.wait(10)
    assert p.returncode == 1, (p.returncode, p.stdout, p.stderr)
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stdout + p.stderr, p.stderr
    assert "CANopen bring-up refused [CANOPEN_SDO_ABORT]" in p.stderr and "1800h:02" in p.stderr, p.stderr
    wrong = subprocess.run([sys.executable, "-m", "exhil.cli", "canopen", "bringup", "--profile", "bench"],
                           capture_output=True, text=True, timeout=120)
    assert wrong.returncode == 2 and "has no [canopen] table" in wrong.stderr


def test_bringup_refuses_a_missing_node(served, gateway_bus, cfg):
    served.devices.inject("boom_sensor", "go_silent")
    err = _refusal(gateway_bus, cfg)
    assert err.fault is Fault.CANOPEN_NODE_MISSING and err.node == "boom_sensor" and "no boot-up" in str(err)


def test_preflight_scan_listens_only_and_names_what_is_wrong(served, gateway_bus, cfg):
    tap = can.Bus(interface="virtual", channel=served.channel)
    try:
        served.devices.inject("arm_valve", "wrong_identity", product=0x406)
        checks = {c.name.split()[0]: c for c in scan(gateway_bus, cfg, 0.4)}
        assert all(c.status == "PASS" for c in checks.values()), checks
        assert "PRE_OPERATIONAL" in checks["boom_valve"].detail and "identity not read" in checks["boom_valve"].detail
        sent = []
        while (m := tap.recv(0)) is not None:
            sent.append(m)
        assert not [m for m in sent if m.arbitration_id < 0x80 or 0x600 <= m.arbitration_id < 0x680]   # no NMT, no SDO
        assert all(d.nmt_state == 0x7F for d in served.devices.devices.values())      # nothing started
        checks = {c.name.split()[0]: c for c in scan(gateway_bus, cfg, 0.3, read_identity=True)}
        assert checks["boom_sensor"].status == "PASS" and "matches cia406_linear_sensor.eds" in checks["boom_sensor"].detail
        bad = checks["arm_valve"]
        assert bad.status == "FAIL" and "matches cia406_linear_sensor.eds" in bad.detail and "cia408_valve.eds" in bad.detail
        served.devices.inject("bucket_valve", "go_silent")
        time.sleep(0.15)
        checks = {c.name.split()[0]: c for c in scan(gateway_bus, cfg, 0.3)}
        assert checks["bucket_valve"].status == "FAIL" and "not seen" in checks["bucket_valve"].detail
    finally:
        tap.shutdown()


# ------------------------------------------------------------------------------------------- processes
def test_devices_in_their_own_process_over_udp_multicast(cfg, profile):
    """The devices as a child process (`exhil canopen devices`), the master here: only the
    bus joins them. Needs IPv4 multicast on lo (run the tests in a network namespace with a 224/4 route)."""
    group = f"udp_multicast:239.74.171.{os.getpid() % 200 + 20}:43711"
    child = subprocess.Popen([sys.executable, "-m", "exhil.cli", "canopen", "devices", "--profile", "canopen",
                              "--bus", group, "--duration", "30", "--positions", ",".join(map(str, POSITIONS))],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    from exhil_lib.busio import open_bus
    bus = open_bus(profile.with_bus(group).bus)
    try:
        assert "CANopen devices of canopen" in child.stdout.readline()
        checks = scan(bus, cfg, 0.5)
        if not any(c.status == "PASS" for c in checks):
            pytest.fail("no device frames over udp_multicast: " + "; ".join(map(str, checks)))
        report = CanopenMaster(bus, cfg).bring_up()
        assert [n.nmt_state for n in report.nodes] == ["OPERATIONAL"] * 6
        assert [n.dsm_state for n in report.nodes if n.device == "valve"] == ["ACTIVE"] * 3
        contract = BusContract.from_profile(profile)
        got = {}
        for _ in range(50):
            bus.send(sync_frame(contract, CanFrame.build))
            time.sleep(0.002)
            while (m := bus.recv(0)) is not None:
                f = contract.decode(m)
                if f is not None:
                    got.update(f.values)
        for i, j in enumerate(JOINTS):
            assert got[f"{j}.position"] == pytest.approx(POSITIONS[i], abs=5e-6)
    finally:
        bus.shutdown()
        child.terminate()
        child.wait(timeout=10)


def test_the_device_runner_refuses_a_malformed_injection():
    from exhil.cli.canopen import inject_arg
    from exhil_lib.errors import BadValue
    assert inject_arg("arm_valve:wrong_identity:product=0x409") == ("arm_valve", "wrong_identity", {"product": 0x409})
    with pytest.raises(BadValue, match="NODE:ACTION"):
        inject_arg("nonsense")


def test_a_listen_only_gateway_brings_up_nothing_and_configures_nothing(profile, cfg):
    """exhil gateway --listen-only on a CANopen profile: its bring-up sends nothing (no NMT, no SDO),
    and its finish neither; the devices stay pre-operational."""
    from dataclasses import replace
    from exhil.running.run import RunConfig, build_gateway
    channel = _channel()
    prof = profile.with_bus(replace(profile.bus, interface="embedded", channel=channel))
    devices_bus = can.Bus(interface="embedded", channel=channel)
    tap = can.Bus(interface="embedded", channel=channel)
    gw_bus = can.Bus(interface="embedded", channel=channel)
    devices = CanopenDevices(cfg)
    devices.start_thread(devices_bus, lambda: (POSITIONS, [0.0, 0.0, 0.0]))
    try:
        for mode in ("listen-only", "dry-run"):
            gateway = build_gateway(gw_bus, prof, RunConfig(profile="canopen", gateway_mode=mode))
            assert gateway.adapter.name == "canopen"
            gateway.bring_up()
            gateway.finish()
        time.sleep(0.05)
        sent = []
        while (m := tap.recv(0)) is not None:
            sent.append(m.arbitration_id)
        assert not [i for i in sent if i in (0x000, 0x080, 0x210) or 0x600 <= i < 0x680]    # NMT, SYNC, RPDO, SDO
        assert all(d.nmt_state == 0x7F for d in devices.devices.values())
    finally:
        devices.stop_thread()
        for b in (devices_bus, tap, gw_bus):
            b.shutdown()


def test_gateway_preflight_on_a_canopen_profile_scans_the_nodes():
    """exhil gateway --preflight on a CANopen profile runs the per-node scan (preflight_lines): with no
    device on its bus, each node is named as not seen, and the gateway does not start. (On a bus that
    crosses processes: on the profile's embedded one a gateway process alone is refused in one line.)"""
    bus = f"udp_multicast:239.74.199.78:{47000 + (os.getpid() + 7) % 2000}"
    p = subprocess.run([sys.executable, "-m", "exhil.cli", "gateway", "--profile", "canopen", "--bus", bus,
                        "--preflight"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stdout + p.stderr
    for name, node_id in (("boom_sensor", 0x11), ("bucket_valve", 0x23)):
        assert any(line.startswith("FAIL") and f"{name} 0x{node_id:02X}" in line and "not seen" in line
                   for line in p.stdout.splitlines()), p.stdout
    assert "the gateway does not start" in p.stdout


def test_a_gateway_whose_devices_do_not_answer_refuses_to_start_on_one_line():
    """exhil gateway --profile canopen with no device on its bus: the bring-up refuses with its fault
    code and the first node it could not find, on one line, no traceback, and the loop never starts."""
    group = f"udp_multicast:239.74.176.{os.getpid() % 200 + 20}:{46300 + os.getpid() % 100}"
    p = subprocess.run([sys.executable, "-m", "exhil.cli", "gateway", "--profile", "canopen", "--bus", group,
                        "--stall-timeout", "0.5"], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "Traceback" not in p.stdout + p.stderr
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and "[CANOPEN_NODE_MISSING]" in lines[0] and "boom_sensor (node 0x11)" in lines[0], lines


def test_bench_fault_injection_on_a_canopen_profile_is_refused_on_one_line(profile):
    """exhil plant --fault on a CANopen profile: the bench's sensor and valve nodes it injects into are not
    in that plant's loop, so it refuses (one line, pointing at the CANopen fault cases) instead of ignoring it."""
    from exhil.running.run import build_plant
    from exhil_lib.errors import BadValue
    with pytest.raises(BadValue) as e:
        build_plant(None, profile, "s1", faults=["frozen:arm@1.0"])
    assert "\n" not in str(e.value) and "exhil faults --profile canopen" in str(e.value)
