"""A CANopen machine (issue 13), the closed loop: S1 with FO-ASTSMC over the emulated devices in lockstep
(the same numbers as the bus-free simulation), over udp_multicast and over SocketCAN vcan0 with the nodes
in their own processes; the plant's receive filter, the gateway's last frames of a run, and the cost of
the CANopen frame path against the bench's.
"""

from __future__ import annotations

import os
import subprocess
import sys

import can
import pytest

from dbc.canopen_map import canopen_config
from exhil_lib.profile import load_profile
# the fixtures are imported so pytest finds them in this module
from hil_tests.canopen_helpers import _channel, cfg, profile


# ------------------------------------------------------------------------------------------- the closed loop
def _run_canopen(profile_name="canopen", **kw):
    from exhil.running.run import RunConfig, run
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
    # the bus-free simulation (exhil/running/sim.py) gives the same numbers to the last digit: the same one-period
    # delay through the SYNC-triggered TPDOs and the synchronous RPDO as through the bench's frames, the
    # same quantisation (6005h:01 steps, 1/6311h:01 set points), and no position at tick 0 under SYNC
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    sim = simulate(RunConfig(scenario="s1", controller="fo-astsmc", profile=name))
    assert sim.fault is None
    assert sim.metrics["joints"] == out["joints"] and sim.metrics["average"] == out["average"]


def test_the_plant_reads_what_its_canopen_devices_read(profile, cfg):
    """The plant's receive filter on a CANopen profile passes NMT, SYNC, the set-point RPDO and every
    node's SDO requests besides its own frames, and nothing the gateway alone reads."""
    from dataclasses import replace
    from exhil.running.run import PLANT_READS, open_node_bus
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


def test_the_canopen_frame_path_costs_the_gateway_at_most_10_percent_more_than_the_bench():
    """exhil benchmark --profile canopen's frame path (python -m exhil.benchmarks.canopen): the gateway's read,
    device supervision and writes (set points and SYNC) per tick on each profile's own traffic, measured
    in alternating blocks, through the node's own parts; no fault latched on either."""
    from exhil.benchmarks.canopen import measure
    out = measure(200, ("bench", "canopen"))
    assert out["faults"] == {"bench": "NONE", "canopen": "NONE"}
    assert out["unknown_frames"] == {"bench": 0, "canopen": 0}
    assert out["ratio"]["canopen"] <= 1.10, out


@pytest.mark.vcan
def test_the_closed_loop_over_socketcan_vcan0_with_the_nodes_in_their_own_processes(tmp_path):
    """exhil run --profile canopen --bus socketcan:vcan0 on a real kernel (inside user-mode-linux where
    this one has no SocketCAN): the bring-up and the loop through the kernel's bus; the numbers of the
    bus-free simulation, to the last digit."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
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
