"""A CANopen machine (issue 13), the parts that stand on their own, on a real python-can bus:

- (the EDS files, the emulated devices built from them and the generated DBC: test_canopen_contract.py);
- a listener that no one here wrote, the `canopen` library, sees the bus as CiA 301 specifies it: its
  RemoteNode, built from the shipped EDS, reads each device's identity and state over SDO, and decodes
  the heartbeats, the NMT commands, the PDOs and EMCY with the EDS;
- the master's bring-up configures and starts the devices, and each refusal is one clear line;
- (the device supervision and a loop made of the real parts: test_canopen_loop.py);
- the devices in a separate process over udp_multicast, and the closed loop over them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid

import can
import canopen
import pytest

from dbc.canopen_map import DSM_ACTIVE, canopen_config, sync_frame
from dbc.codec import BusContract
from exhil_lib.errors import RunFailed, UserError
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import load_profile
from gateway.canopen_master import BringUpRefused, CanopenMaster, scan
from gateway.supervisor import Fault
from plant_server.canopen_devices import CanopenDevices

POSITIONS = [0.31, 0.42, 0.23]


@pytest.fixture(scope="module")
def profile():
    return load_profile("canopen")


@pytest.fixture(scope="module")
def cfg(profile):
    return canopen_config(profile)


@pytest.fixture(scope="module")
def contract(profile):
    return BusContract.from_profile(profile)


def _channel() -> str:
    return f"canopen-{uuid.uuid4().hex[:8]}"


class Served:
    """The devices on a thread on their own virtual bus, as the plant serves them during a bring-up."""

    def __init__(self, cfg, channel):
        self.devices = CanopenDevices(cfg)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.feedback = [0.0, 0.0, 0.0]
        self.devices.start_thread(self.bus, lambda: (POSITIONS, self.feedback))

    def close(self):
        self.devices.stop_thread()
        self.bus.shutdown()


@pytest.fixture
def served(cfg):
    channel = _channel()
    s = Served(cfg, channel)
    s.channel = channel
    yield s
    s.close()


@pytest.fixture
def gateway_bus(served):
    bus = can.Bus(interface="virtual", channel=served.channel)
    yield bus
    bus.shutdown()


# ------------------------------------------------------------------------------------------- the listener
def _listener(channel, cfg):
    net = canopen.Network(can.Bus(interface="virtual", channel=channel))
    net.connect()
    nodes = {s.name: net.add_node(s.node_id, str(s.eds)) for s in cfg.nodes}
    nmt = []
    net.subscribe(0x000, lambda cob, data, ts: nmt.append((data[0], data[1])))
    return net, nodes, nmt


def _wait(pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def _with_rpdo_deadline(cfg, seconds):
    """The profile's configuration with another RPDO deadline (a threaded test cannot keep 3 ms)."""
    from dataclasses import replace
    return replace(cfg, nodes=tuple(replace(n, pdos=tuple(replace(p, event_timer=seconds) if p.direction == "rpdo"
                                                          else p for p in n.pdos)) for n in cfg.nodes))


def test_a_canopen_listener_sees_the_bus_as_cia_301_specifies(served, gateway_bus, cfg, contract):
    net, nodes, nmt = _listener(served.channel, cfg)
    try:
        # before the bring-up: heartbeats say pre-operational; identity and the valves' state over SDO
        assert _wait(lambda: all(n.nmt.state == "PRE-OPERATIONAL" for n in nodes.values()))
        for spec in cfg.nodes:
            n = nodes[spec.name]
            vendor, product, revision = spec.identity
            assert (n.sdo[0x1018][1].raw, n.sdo[0x1018][2].raw, n.sdo[0x1018][3].raw) == (vendor, product, revision)
            assert n.sdo[0x1018][4].raw == spec.serial
            assert n.sdo["Manufacturer device name"].raw == spec.od[0x1008].default
            if spec.device == "valve":
                assert n.sdo[0x6041].raw & 0x0F == 0b1000            # CiA 408 INIT before the bring-up
        report = CanopenMaster(gateway_bus, _with_rpdo_deadline(cfg, 0.1)).bring_up()
        assert [n.nmt_state for n in report.nodes] == ["OPERATIONAL"] * 6
        # the master's NMT commands decode as CiA 301 ones: a reset communication, then a start, per node
        ids = [s.node_id for s in cfg.nodes]
        assert [(0x82, i) for i in ids] == [c for c in nmt if c[0] == 0x82]
        assert [(0x01, i) for i in ids] == [c for c in nmt if c[0] == 0x01]
        assert _wait(lambda: all(n.nmt.state == "OPERATIONAL" for n in nodes.values()))
        for spec in cfg.devices("valve"):
            assert nodes[spec.name].sdo[0x6041].raw & 0x0F == DSM_ACTIVE
        # the listener learns the PDO layouts from the devices over SDO (its own reading of CiA 301)
        for n in nodes.values():
            n.tpdo.read()
        for spec in cfg.devices("valve"):
            nodes[spec.name].rpdo.read()
        got = {}
        for spec in cfg.devices("sensor"):
            nodes[spec.name].tpdo[1].add_callback(lambda m, j=spec.joint: got.setdefault(j, m["Position value"].raw))
        set_points = {"boom": 0.5, "arm": -0.25, "bucket": 0.125}
        # the gateway's side of the loop: set points through the contract, then SYNC, as the tick sends them
        sync = sync_frame(contract, CanFrame.build)
        for k in range(30):
            for msg in contract.encode_roles({f"{j}.valve_command": v for j, v in set_points.items()},
                                             CanFrame.build):
                gateway_bus.send(msg)
            gateway_bus.send(sync)
            time.sleep(0.002)
            if k == 20:
                applied = served.devices.spool_commands
        assert _wait(lambda: len(got) == 3)
        for i, j in enumerate(JOINTS):
            assert got[j] == round(POSITIONS[i] / 5e-6)                   # 6004h in 5 um steps
        for spec in cfg.devices("valve"):
            rpdo = nodes[spec.name].rpdo[1]
            assert rpdo["Spool position set-point.Set-point"].raw == round(set_points[spec.joint] * 16384)
        assert applied == pytest.approx([0.5, -0.25, 0.125])
        # EMCY decodes with the library's consumer
        served.devices.inject("arm_valve", "emcy", code=0x5000)
        assert _wait(lambda: any(e.code == 0x5000 for e in nodes["arm_valve"].emcy.log))
        # the set points stopped with the loop: each valve's RPDO deadline (here 100 ms) ran out, and the listener
        # sees its EMCY 8250h (RPDO timeout) and its status TPDO go to FAULT_DISABLED (RMHD 0001)
        for spec in cfg.devices("valve"):
            n = nodes[spec.name]
            assert _wait(lambda: any(e.code == 0x8250 for e in n.emcy.log))
            status = n.tpdo[1]
            assert _wait(lambda: status.is_received and status["Status word"].raw & 0x0F == 0b0001)
        assert served.devices.spool_commands == [0.0, 0.0, 0.0]
    finally:
        net.disconnect()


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
    from exhil.canopen_cli import inject_arg
    from exhil_lib.errors import BadValue
    assert inject_arg("arm_valve:wrong_identity:product=0x409") == ("arm_valve", "wrong_identity", {"product": 0x409})
    with pytest.raises(BadValue, match="NODE:ACTION"):
        inject_arg("nonsense")


# ------------------------------------------------------------------------------------------- the closed loop
def _run_canopen(profile_name="canopen", **kw):
    from exhil.run import RunConfig, run
    return run(RunConfig(scenario="s1", controller="fo-astsmc", profile=profile_name, **kw))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["canopen", "canopen-cyclic"])
def test_the_closed_loop_runs_s1_over_the_canopen_devices_in_lockstep(name):
    """exhil run --profile canopen: the gateway brings the emulated devices up (NMT, SDO, the valves'
    device state machine) on the embedded bus, then S1 runs with FO-ASTSMC through the PDOs (and SYNC)."""
    out = _run_canopen(name)
    assert out["completed"], out.get("why")
    assert out["bus"]["interface"] == "embedded" and out["processes"] == "single"
    assert out["average"]["rmse_mm"] <= 2.0
    assert all(j["maxe_mm"] <= 10.0 for j in out["joints"].values()), out["joints"]
    assert out["loop"]["ticks"] > 22000
    # the bus-free simulation (exhil/sim.py) gives the same numbers to the last digit: the same one-period
    # delay through the SYNC-triggered TPDOs and the synchronous RPDO as through the bench's frames, the
    # same quantisation (6005h:01 steps, 1/6311h:01 set points), and no position at tick 0 under SYNC
    from exhil.run import RunConfig
    from exhil.sim import simulate
    sim = simulate(RunConfig(scenario="s1", controller="fo-astsmc", profile=name))
    assert sim.fault is None
    assert sim.metrics["joints"] == out["joints"] and sim.metrics["average"] == out["average"]


def test_the_plant_reads_what_its_canopen_devices_read(profile, cfg):
    """The plant's receive filter on a CANopen profile passes NMT, SYNC, the set-point RPDO and every
    node's SDO requests besides its own frames, and nothing the gateway alone reads."""
    from dataclasses import replace
    from exhil.run import PLANT_READS, open_node_bus
    prof = profile.with_bus(replace(profile.bus, interface="embedded", channel=_channel()))
    bus = open_node_bus(prof, PLANT_READS)
    peer = can.Bus(interface="embedded", channel=prof.bus.channel)
    try:
        ids = [0x000, 0x080, 0x210, 0x611, 0x623, 0x010, 0x180]
        for i in ids + [0x191, 0x711, 0x591, 0x0A1]:
            peer.send(can.Message(arbitration_id=i, data=b"\0\0", is_extended_id=False))
        got = []
        while (m := bus.recv(0)) is not None:
            got.append(m.arbitration_id)
        assert got == ids
    finally:
        bus.shutdown()
        peer.shutdown()


@pytest.mark.slow
def test_on_exit_the_set_points_go_neutral_then_the_nodes_pre_operational(tmp_path):
    """The gateway's last frames of a run (its frame log): neutral set points and SYNC, then NMT
    enter-pre-operational to every node; no set point but neutral after the first neutral one."""
    log_path = tmp_path / "run.log"
    out = _run_canopen(log=[str(log_path)])
    assert out["completed"]
    sent = []
    for line in log_path.read_text().splitlines():
        ts, channel, frame, direction = line.split()
        if direction == "T":
            cob, _, data = frame.partition("#")
            sent.append((int(cob, 16), bytes.fromhex(data)))
    nmt = [k for k, (cob, _) in enumerate(sent) if cob == 0x000]
    cfg = canopen_config(load_profile("canopen"))
    assert len(nmt) == len(cfg.nodes) and nmt == list(range(len(sent) - len(nmt), len(sent)))
    assert sorted(data[1] for cob, data in sent[nmt[0]:]) == sorted(n.node_id for n in cfg.nodes)
    assert all(data[0] == 0x80 for cob, data in sent[nmt[0]:])            # CiA 301: enter pre-operational
    before = sent[:nmt[0]]
    assert before[-2:] == [(0x210, bytes(6)), (0x080, b"")]                  # neutral set points, then SYNC
    driving = [k for k, (cob, data) in enumerate(before) if cob == 0x210 and data != bytes(6)]
    assert all(data == bytes(6) for cob, data in before[driving[-1] + 1:] if cob == 0x210)


def test_a_listen_only_gateway_brings_up_nothing_and_configures_nothing(profile, cfg):
    """exhil gateway --listen-only on a CANopen profile: its bring-up sends nothing (no NMT, no SDO),
    and its finish neither; the devices stay pre-operational."""
    from dataclasses import replace
    from exhil.run import RunConfig, build_gateway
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


# ------------------------------------------------------------------------------------------- the fault matrix
def test_the_fault_matrix_has_the_canopen_cases(profile):
    """exhil faults --profile canopen: each device fault detected with its own code, the set points on the
    bus neutral within 2 periods of the frame (or the silence) that shows it, and the emulated valves'
    spools one period later; a fault at bring-up refuses to start the loop, on one line naming the node."""
    from exhil import faults_canopen
    results = faults_canopen.run_matrix(profile, progress=lambda *a: None)
    by_code = {r.code: r for r in results}
    assert set(by_code) == {"CANOPEN_HEARTBEAT_LOST", "CANOPEN_EMCY", "CANOPEN_NMT_STATE", "CANOPEN_VALVE_NOT_ACTIVE",
                            "CANOPEN_SDO_ABORT", "CANOPEN_IDENTITY", "CANOPEN_NODE_MISSING"}
    for r in results:
        assert r.ok and r.detected and r.detected_as == r.code, r
        assert not r.detail, r.detail
        if r.at == "loop":
            assert r.neutral_periods <= 2 and r.valves_neutral_periods <= r.neutral_periods + 1
        else:
            assert r.refused and "\n" not in r.reason and f"[{r.code}]" in r.reason
    assert by_code["CANOPEN_EMCY"].reason.startswith("arm_valve (node 0x22): EMCY 2310h (current)")
    assert "1800h:02" in by_code["CANOPEN_SDO_ABORT"].reason
    hb = by_code["CANOPEN_HEARTBEAT_LOST"]
    # the heartbeat is found lost one consumer time (30 ms) after the last one, not at the injection
    assert hb.detectable_tick - int(faults_canopen.INJECT_AT / profile.timing.period) > 20


def test_exhil_faults_on_the_canopen_profile_writes_its_matrix(tmp_path):
    out = tmp_path / "faults.json"
    p = subprocess.run([sys.executable, "-m", "exhil.cli", "faults", "--profile", "canopen", "--only", "EMCY",
                        "--only", "identity", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    import json
    rows = json.loads(out.read_text())["faults"]
    assert [(r["code"], r["ok"]) for r in rows] == [("CANOPEN_EMCY", True), ("CANOPEN_IDENTITY", True)]
    assert "| EMCY from a valve" in p.stdout and "loop refused to start" in p.stdout
    p = subprocess.run([sys.executable, "-m", "exhil.cli", "faults", "--profile", "canopen", "--only", "nothing"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode != 0 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_the_closed_loop_over_udp_multicast_with_the_nodes_in_their_own_processes():
    """exhil run --profile canopen --bus udp_multicast:...: the plant (serving its devices through the
    gateway's bring-up, then in lockstep) and the ECU as child processes, the gateway here; the same
    numbers as the embedded run, to the last digit."""
    group = f"udp_multicast:239.74.172.{os.getpid() % 200 + 20}:{43800 + os.getpid() % 100}"
    out = _run_canopen(bus=group)
    assert out["completed"], out.get("why")
    assert out["processes"] == "multi" and out["bus"]["interface"] == "udp_multicast"
    embedded = _run_canopen()
    assert out["joints"] == embedded["joints"]
    assert out["average"]["rmse_mm"] <= 2.0 and all(j["maxe_mm"] <= 10.0 for j in out["joints"].values())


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


def test_the_canopen_frame_path_costs_the_gateway_at_most_10_percent_more_than_the_bench():
    """exhil bench --profile canopen's frame path (python -m exhil.bench_canopen): the gateway's read,
    device supervision and writes (set points and SYNC) per tick on each profile's own traffic, measured
    in alternating blocks, through the node's own parts; no fault latched on either."""
    from exhil.bench_canopen import measure
    out = measure(200, ("bench", "canopen"))
    assert out["faults"] == {"bench": "NONE", "canopen": "NONE"}
    assert out["unknown_frames"] == {"bench": 0, "canopen": 0}
    assert out["ratio"]["canopen"] <= 1.10, out


@pytest.mark.vcan
def test_the_closed_loop_over_socketcan_vcan0_with_the_nodes_in_their_own_processes(tmp_path):
    """exhil run --profile canopen --bus socketcan:vcan0 on a real kernel (inside user-mode-linux where
    this one has no SocketCAN): the bring-up and the loop through the kernel's bus; the numbers of the
    bus-free simulation, to the last digit."""
    from exhil.run import RunConfig
    from exhil.sim import simulate
    path = tmp_path / "out.json"
    p = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", "canopen", "--bus", "socketcan:vcan0",
                        "--json", str(path)], capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stdout + p.stderr
    import json
    r = json.loads(path.read_text())
    assert r["bus"] == {"interface": "socketcan", "channel": "vcan0"} and r["processes"] == "multi"
    sim = simulate(RunConfig(scenario="s1", controller="fo-astsmc", profile="canopen"))
    assert r["joints"] == sim.metrics["joints"]
    assert r["average"]["rmse_mm"] <= 2.0 and all(j["maxe_mm"] <= 10.0 for j in r["joints"].values())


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
    from exhil.run import build_plant
    from exhil_lib.errors import BadValue
    with pytest.raises(BadValue) as e:
        build_plant(None, profile, "s1", faults=["frozen:arm@1.0"])
    assert "\n" not in str(e.value) and "exhil faults --profile canopen" in str(e.value)
