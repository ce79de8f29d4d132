"""The emulated CANopen devices against a master that is not the project's (issue 21): raw SDO from the
`canopen` library's RemoteNode over a python-can bus, writing the PDO parameters as a third-party master
may, and each write answered as CiA 301 asks of a device. The abort codes are those of lely-core's CiA 301
implementation (docs/hardware.md 1b says where they come from).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from dbc.canopen_map import canopen_config
from exhil_lib.profile import load_profile
from plant_server.canopen_devices import CanopenDevices

POSITIONS = [0.31, 0.42, 0.23]
SENSOR, VALVE = 0x12, 0x22                # arm_sensor, arm_valve
INVALID_VALUE, NO_OBJECT, NOT_MAPPABLE, PDO_LENGTH = 0x06090030, 0x06020000, 0x06040041, 0x06040042


@pytest.fixture
def bench():
    """The six devices on a thread on their own virtual bus, a RemoteNode per device on a second bus, and a
    tap that sees every frame the devices send."""
    cfg = canopen_config(load_profile("canopen"))
    channel = f"cia301-{uuid.uuid4().hex[:8]}"
    devices = CanopenDevices(cfg)
    device_bus = can.Bus(interface="virtual", channel=channel)
    feedback = [0.25, -0.5, 0.0]
    devices.start_thread(device_bus, lambda: (POSITIONS, feedback))
    tap = can.Bus(interface="virtual", channel=channel)
    net = canopen.Network(can.Bus(interface="virtual", channel=channel))
    net.connect()
    nodes = {s.node_id: net.add_node(s.node_id, str(s.eds)) for s in cfg.nodes}
    yield devices, net, nodes, tap
    net.disconnect()
    tap.shutdown()
    devices.stop_thread()
    device_bus.shutdown()


def _write(node, index, sub, value, size=4):
    """An expedited SDO download; the abort code, or None if the device took it."""
    try:
        node.sdo.download(index, sub, int(value).to_bytes(size, "little"))
        return None
    except SdoAbortedError as exc:
        return exc.code


def _read(node, index, sub=0):
    return int.from_bytes(node.sdo.upload(index, sub), "little", signed=index in (0x6004, 0x6301))


def test_a_reserved_or_unsupported_transmission_type_is_refused(bench):
    _, _, nodes, _ = bench
    sensor, valve = nodes[SENSOR], nodes[VALVE]
    for kind in (241, 245, 251, 252, 253):        # reserved; 252/253 RTR-only, and these devices offer no RTR
        assert _write(sensor, 0x1800, 2, kind, 1) == INVALID_VALUE, kind
    assert _write(valve, 0x1400, 2, 250, 1) == INVALID_VALUE
    assert _read(sensor, 0x1800, 2) == 254 and _read(valve, 0x1400, 2) == 255        # unchanged: the EDS defaults
    for kind in (0, 1, 240, 255, 254):
        assert _write(sensor, 0x1800, 2, kind, 1) is None, kind


def test_a_pdo_is_remapped_only_by_the_cia301_procedure(bench):
    devices, net, nodes, tap = bench
    node = nodes[SENSOR]
    assert not _read(node, 0x1800, 1) & 0x80000000 and _read(node, 0x1A00, 0) == 1    # the EDS default: valid, 6004h
    # while the PDO exists (COB-ID bit 31 = 0), neither its entries nor their count
    assert _write(node, 0x1A00, 2, 0x60040020) == INVALID_VALUE
    assert _write(node, 0x1A00, 0, 0, 1) == INVALID_VALUE
    assert _write(node, 0x1800, 1, 0xC0000192) is None                 # 1. invalidate it
    assert _write(node, 0x1A00, 1, 0x60040020) == INVALID_VALUE        # an entry while sub-index 0 is not 0
    assert _write(node, 0x1A00, 0, 0, 1) is None                       # 2. sub-index 0 = 0
    # 3. entries: only objects that exist, may be mapped (1000h may not; a dummy only into an RPDO), whole
    assert _write(node, 0x1A00, 1, 0x10000020) == NOT_MAPPABLE
    assert _write(node, 0x1A00, 1, 0x20000020) == NO_OBJECT
    assert _write(node, 0x1A00, 1, 0x60040010) == NOT_MAPPABLE         # 16 of 6004h's 32 bits
    assert _write(node, 0x1A00, 1, 0x00030010) == NOT_MAPPABLE
    for sub in (1, 2, 3):
        assert _write(node, 0x1A00, sub, 0x60040020) is None
    # 4. the count: 3 x 32 bits would not fit a classical frame's 64
    assert _write(node, 0x1A00, 0, 3, 1) == PDO_LENGTH
    assert _write(node, 0x1A00, 0, 9, 1) == PDO_LENGTH                 # more entries than it has
    assert _read(node, 0x1A00, 0) == 0
    assert _write(node, 0x1A00, 0, 2, 1) is None                       # 64 bits: the most a PDO carries
    assert _write(node, 0x1800, 2, 3, 1) is None                       # every 3rd SYNC
    assert _write(node, 0x1800, 1, 0x40000192) is None                 # 5. validate it
    while tap.recv(0) is not None:
        pass
    net.nmt.send_command(0x01)                                         # start all, then SYNC
    for _ in range(20):
        net.send_message(0x080, b"")
        time.sleep(0.002)
    time.sleep(0.05)
    frames = []
    while (m := tap.recv(0)) is not None:
        frames.append(m)
    pdo = [m for m in frames if m.arbitration_id == 0x192]
    assert len(pdo) == 20 // 3                                         # durand alone: every SYNC from the 3rd
    assert all(bytes(m.data) == round(POSITIONS[1] / 5e-6).to_bytes(4, "little", signed=True) * 2 for m in pdo)
    assert max(len(m.data) for m in frames) <= 8 and devices.oversized == 0


def test_a_cob_id_changes_only_while_its_pdo_does_not_exist(bench):
    _, _, nodes, _ = bench
    valve = nodes[VALVE]
    assert _read(valve, 0x1400, 1) == 0x222                            # RPDO1, valid, pre-defined connection set
    assert _write(valve, 0x1400, 1, 0x210) == INVALID_VALUE
    assert _write(valve, 0x1400, 1, 0x80000210) == INVALID_VALUE       # a new CAN-ID and bit 31 in one write
    assert _write(valve, 0x1800, 3, 20, 2) == INVALID_VALUE            # TPDO inhibit time, while it exists
    assert _read(valve, 0x1400, 1) == 0x222 and _read(valve, 0x1800, 3) == 0
    assert _write(valve, 0x1400, 1, 0x80000222) is None                # invalidate with the COB-ID it has
    assert _write(valve, 0x1400, 1, 0x80000210) is None                # then change it
    assert _write(valve, 0x1400, 1, 0xA0000210) == INVALID_VALUE       # 29-bit frames: not offered
    assert _write(valve, 0x1400, 1, 0x210) is None                     # then validate it
    assert _read(valve, 0x1400, 1) == 0x210


def test_after_nmt_reset_node_the_measurements_read_true_at_standstill(bench):
    _, net, nodes, _ = bench
    sensor, valve = nodes[SENSOR], nodes[VALVE]
    position, spool = round(POSITIONS[1] / 5e-6), round(-0.5 * 16384)
    assert _read(sensor, 0x6004) == position and _read(valve, 0x6301, 1) == spool
    states = []
    for node in (sensor, valve):
        node.nmt.add_heartbeat_callback(lambda state, nid=node.id: states.append((nid, state)))
        node.nmt.send_command(0x81)                                    # NMT reset node
    end = time.monotonic() + 2.0
    while not {(SENSOR, 0), (VALVE, 0)} <= set(states) and time.monotonic() < end:     # both booted up
        time.sleep(0.005)
    assert {(SENSOR, 0), (VALVE, 0)} <= set(states)
    assert _read(sensor, 0x6004) == position and _read(valve, 0x6301, 1) == spool


def test_durand_is_adapted_in_one_module_and_installed_by_the_device_set_not_on_import():
    """plant_server/durand_adapter.py is the only module of the project that imports durand, and durand's
    one scheduler of the process becomes the adapter's when a device set is built, not when it is imported
    (a fresh interpreter: ~1 s)."""
    root = Path(__file__).resolve().parent.parent
    importers = set()
    for path in root.glob("*/**/*.py"):
        if "hil_tests" in path.parts or ".git" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(n == "durand" or n.startswith("durand.") for n in names):
                importers.add(path.relative_to(root).as_posix())
    assert importers == {"plant_server/durand_adapter.py"}
    code = ("import durand\n"
            "from dbc.canopen_map import canopen_config\n"
            "from exhil_lib.profile import load_profile\n"
            "from plant_server import durand_adapter\n"
            "from plant_server.canopen_devices import CanopenDevices\n"
            "print(durand.get_scheduler() is durand_adapter._ROUTER)\n"
            "CanopenDevices(canopen_config(load_profile('canopen')))\n"
            "print(durand.get_scheduler() is durand_adapter._ROUTER)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=root)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]
