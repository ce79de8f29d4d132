"""A CANopen machine (issue 13): the device supervision detects each fault with its own code, and a loop
made of the real parts puts the set points on the bus to neutral in the tick of the frame that shows the
fault:

- a lockstep loop (MiniLoop) of the devices and the gateway's inbox, inputs, supervisor and device
  supervision over a virtual bus, on the SYNC profile and on the cyclic one;
- the fault matrix of the CANopen profile (`exhil faults --profile canopen`).
"""

from __future__ import annotations

import subprocess
import sys

import can
import pytest

from dbc.canopen_map import canopen_config
from dbc.codec import BusContract
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import load_profile
from gateway.assembly import counter_checks
from gateway.canopen_loop import CanopenAdapter
from exhil_lib.busio import Inbox
from gateway.device_supervision import DeviceSupervision
from gateway.inputs import GatewayInputs
from gateway.records import Measurements
from gateway.supervisor import Fault, Limits, Supervisor
from plant_server.canopen_devices import CanopenDevices
# the fixtures are imported so pytest finds them in this module
from hil_tests.canopen_helpers import POSITIONS, _channel, cfg, contract, profile


# ------------------------------------------------------------------------------------------- lockstep loop
class MiniLoop:
    """The devices in lockstep (no threads) and a gateway tick made of the real parts the node loop will
    use: the node's inbox and inputs (positions on their fast paths, every other frame decoded by the
    contract and handed to the inputs, which give each device frame to the CANopen device supervision),
    the Supervisor, the device supervision polled before the verdict, and the SYNC, over a virtual bus.
    The controller is a constant command."""

    def __init__(self, profile, cfg, command=(0.4, -0.3, 0.2)):
        self.channel = channel = _channel()
        self.plant_bus = can.Bus(interface="virtual", channel=channel)
        self.gw_bus = can.Bus(interface="virtual", channel=channel)
        self.contract = BusContract.from_profile(profile)
        self.devices = CanopenDevices(cfg)
        self.cfg = cfg
        self.canopen = CanopenAdapter(cfg, self.contract)
        self.supervisor = Supervisor(profile.timing, [1.0, 1.0, 1.0], Limits.from_profile(profile))
        self.meas = Measurements()
        self.inputs = GatewayInputs(self.contract, profile, self.supervisor, self.meas,
                                    counter_checks(self.contract, profile.timing), adapter=self.canopen)
        self.inbox = Inbox(self.gw_bus, self.contract, self.inputs.on_frame)
        self.inputs.route(self.inbox)
        self.command = command
        self.period = profile.timing.period
        self.k = 0
        self.sent: list[tuple[int, dict]] = []          # (tick, set points on the bus)

    def bring_up(self):
        self.devices.start_thread(self.plant_bus, lambda: (POSITIONS, self.devices.spool_commands))
        try:
            self.canopen.bring_up(self.gw_bus)
        finally:
            self.devices.stop_thread()
        self.inbox.discard_pending()                     # what the bring-up left queued
        self.devices.set_clock(0.0)
        self.canopen.start(0.0)

    def tick(self):
        t = self.k * self.period
        # plant: the frames of the last tick, then this tick's device frames
        while (m := self.plant_bus.recv(0)) is not None:
            self.devices.receive(m)
        for f in self.devices.tick(t, POSITIONS, self.devices.spool_commands):
            self.plant_bus.send(f)
        # gateway: read, supervise, write
        self.inbox.drain(t)
        meas = self.meas
        positions = {j: float(meas.position[i]) for i, j in enumerate(JOINTS) if meas.position_time[i] == t}   # read this tick
        self.canopen.check(t, self.supervisor)
        verdict = self.supervisor.evaluate(t, meas.position, meas.position_time, ecu_age=0.0,
                                           ecu_enabled=True, estop=False)
        values = {f"{j}.valve_command": (self.command[i] if verdict.may_move else 0.0) for i, j in enumerate(JOINTS)}
        for msg in self.contract.encode_roles(values, CanFrame.build):
            self.gw_bus.send(msg)
        self.canopen.after_commands(t, self.gw_bus.send)
        self.sent.append((self.k, values))
        self.k += 1
        return positions, verdict

    def run(self, n):
        for _ in range(n):
            out = self.tick()
        return out

    def close(self):
        self.plant_bus.shutdown()
        self.gw_bus.shutdown()


@pytest.fixture
def loop(profile, cfg):
    lp = MiniLoop(profile, cfg)
    lp.bring_up()
    yield lp
    lp.close()


def test_lockstep_loop_runs_the_pdos_through_the_contract(loop):
    positions, verdict = loop.run(50)
    assert verdict.may_move and verdict.fault is Fault.NONE
    assert positions == {j: round(p / 5e-6) * 5e-6 for j, p in zip(JOINTS, POSITIONS)}
    assert loop.devices.spool_commands == pytest.approx([0.4, -0.3, 0.2], abs=1 / 16384)
    assert loop.supervisor.fault is Fault.NONE


@pytest.mark.parametrize("node, action, kw, fault", [
    ("arm_valve", "emcy", {"code": 0x2310}, Fault.CANOPEN_EMCY),
    ("boom_valve", "enter_pre_operational", {}, Fault.CANOPEN_NMT_STATE),
    ("bucket_valve", "leave_active", {"to": "DISABLED"}, Fault.CANOPEN_VALVE_NOT_ACTIVE),
    ("arm_sensor", "stop_heartbeat", {}, Fault.CANOPEN_HEARTBEAT_LOST),
])
def test_each_device_fault_puts_the_set_points_to_neutral_in_its_tick(loop, node, action, kw, fault):
    loop.run(20)
    assert loop.supervisor.fault is Fault.NONE
    injected_at = loop.k
    loop.devices.inject(node, action, **kw)
    for _ in range(60):
        _, verdict = loop.tick()
        if verdict.fault is not Fault.NONE:
            break
    assert verdict.fault is fault, loop.supervisor.history_summary()
    detected_at = loop.k - 1
    reason = loop.supervisor.fault_reason
    spec = loop.cfg.node(node)
    assert f"{node} (node 0x{spec.node_id:02X})" in reason
    assert loop.supervisor.fault_joint == JOINTS.index(spec.joint) + 1
    if fault is Fault.CANOPEN_EMCY:
        assert "2310h" in reason and "current" in reason
    # the set points of the tick that saw the fault are neutral on the bus
    assert all(v == 0.0 for v in loop.sent[detected_at][1].values())
    if fault is Fault.CANOPEN_HEARTBEAT_LOST:
        # no frame shows a lost heartbeat: it is found the tick after the consumer time has run out
        assert (detected_at - injected_at) * loop.period <= loop.cfg.heartbeat_consumer_time + loop.cfg.heartbeat_time + 0.002
    else:
        # the frame that shows it is read by the gateway the tick after the plant sent it (one period)
        assert detected_at - injected_at <= 2
    loop.run(3)
    assert loop.devices.spool_commands == [0.0, 0.0, 0.0]


def test_a_malformed_emcy_is_counted_and_latches_a_fault_in_its_tick(loop, cfg):
    """A 3-byte EMCY (CiA 301: 8), as a device that is not ours might send it: the gateway does not skip it."""
    loop.run(20)
    other = can.Bus(interface="virtual", channel=loop.channel)
    try:
        other.send(can.Message(arbitration_id=0x80 + 0x22, data=b"\x10\x23\x02", is_extended_id=False))
        sent_at = loop.k
        for _ in range(5):
            _, verdict = loop.tick()
            if verdict.fault is not Fault.NONE:
                break
    finally:
        other.shutdown()
    assert verdict.fault is Fault.CANOPEN_EMCY, loop.supervisor.history_summary()
    reason = loop.supervisor.fault_reason
    assert "arm_valve (node 0x22)" in reason and "malformed EMCY (3 bytes, error code 2310h" in reason
    assert loop.canopen.supervision.summary()["arm_valve"]["malformed_emcy"] == 1
    assert loop.k - 1 == sent_at and all(v == 0.0 for v in loop.sent[-1][1].values())   # neutral in that tick


def test_a_valve_without_set_points_goes_to_its_fault_state_on_its_deadline(loop):
    loop.run(10)
    valve = loop.devices["boom_valve"]
    assert valve.state == "ACTIVE"
    deadline = valve.od.read(0x1400, 5) / 1000.0
    # the gateway stops sending; the plant runs on alone (as after a killed gateway)
    t = loop.k * loop.period
    emcys = []
    for k in range(10):
        frames = loop.devices.tick(t + (k + 1) * loop.period, POSITIONS, [0, 0, 0])
        emcys += [f for f in frames if f.arbitration_id == 0x80 + valve.node_id]
        if valve.state != "ACTIVE":
            break
    assert valve.state == "FAULT_DISABLED" and (k + 1) * loop.period <= deadline + loop.period + 1e-9
    assert loop.devices.spool_commands == [0.0, 0.0, 0.0]
    assert emcys and int.from_bytes(emcys[0].data[:2], "little") == 0x8250       # CiA 301: RPDO timeout


def test_device_supervision_is_pure_and_latches_nothing_itself(cfg, contract):
    sup = DeviceSupervision.from_contract(cfg, contract)
    hb = contract.encode_roles({"boom_valve.nmt_state": 0x7F})[0]
    assert sup.on_frame(contract.decode(hb), 0.0) and sup.poll(0.0) == []      # before start: bring-up states
    sup.start(1.0)
    assert sup.poll(1.02) == []
    faults = sup.poll(1.2)
    assert {f.fault for f in faults} == {Fault.CANOPEN_HEARTBEAT_LOST} and len(faults) == 6
    assert sup.poll(1.3) == []                                      # each loss reported once
    ok = contract.encode_roles({"boom_valve.nmt_state": 0x05})[0]
    sup.on_frame(contract.decode(ok), 1.31)
    reset = contract.encode_roles({"boom_valve.emcy_code": 0, "boom_valve.emcy_register": 0})[0]
    sup.on_frame(contract.decode(reset), 1.31)
    assert sup.poll(1.31) == []                                     # code 0000h: errors gone, no fault


# ------------------------------------------------------------------------------------------- cyclic profile
def test_cyclic_profile_sends_positions_on_the_event_timer_without_sync():
    profile = load_profile("canopen-cyclic")
    cfg = canopen_config(profile)
    assert not cfg.sync
    lp = MiniLoop(profile, cfg)
    try:
        lp.bring_up()
        assert lp.canopen.frames_after_commands == ()
        seen = 0
        for _ in range(20):
            positions, verdict = lp.tick()
            seen += len(positions) == 3
        assert seen >= 18 and verdict.may_move
        assert lp.devices.spool_commands == pytest.approx([0.4, -0.3, 0.2], abs=1 / 16384)
    finally:
        lp.close()


# ------------------------------------------------------------------------------------------- the fault matrix
def test_the_fault_matrix_has_the_canopen_cases(profile):
    """exhil faults --profile canopen: each device fault detected with its own code, the set points on the
    bus neutral within 2 periods of the frame (or the silence) that shows it, and the emulated valves'
    spools one period later; a fault at bring-up refuses to start the loop, on one line naming the node."""
    from exhil.judging import faults_canopen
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
