"""The closed loop over the CAN path: plant, ECU and gateway exchanging real frames through the DBC.

- embedded lockstep (python-can virtual bus, one process): the accuracy bar of a full S1 cycle, and
  the same numbers as the bus-free simulation (which is what makes tuning on it legitimate);
- separate processes in lockstep over udp_multicast here, and over SocketCAN vcan0 on a real kernel
  (marked `vcan`: inside user-mode-linux where this kernel has no SocketCAN);
- real time on the embedded bus.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from exhil_lib.machine import JOINTS
from exhil.running.run import RunConfig, resolve_profile, run, run_embedded_lockstep
from exhil.running.sim import simulate

pytestmark = pytest.mark.slow

RMSE_BAR_MM = 2.0      # issue 2: average RMSE of the three cylinders over S1, FO-ASTSMC
MAXE_BAR_MM = 10.0     # issue 2: no MAXE above this


def _same_metrics(a: dict, b: dict) -> None:
    for j in JOINTS:
        assert a["joints"][j]["rmse_mm"] == b["joints"][j]["rmse_mm"], j
        assert a["joints"][j]["maxe_mm"] == b["joints"][j]["maxe_mm"], j


@pytest.fixture(scope="module")
def s1_lockstep():
    return run(RunConfig(scenario="s1", controller="fo-astsmc", mode="lockstep"))


def test_s1_fo_astsmc_lockstep_meets_the_accuracy_bar(s1_lockstep):
    r = s1_lockstep
    assert r["bus"]["interface"] == "embedded" and r["processes"] == "single"
    assert r["samples"] == 22001                         # the whole 22 s cycle at 1 kHz
    assert r["average"]["rmse_mm"] <= RMSE_BAR_MM, r["joints"]
    for j in JOINTS:
        assert r["joints"][j]["maxe_mm"] <= MAXE_BAR_MM, (j, r["joints"][j])
    loop = r["loop"]
    assert loop["faults"]["latched"] == "NONE"
    assert loop["neutral_ticks"] == 0                    # driven from the first tick to the last
    # every tick: three position frames in, one valve command out (plus heartbeats)
    assert loop["frames_out"] >= loop["ticks"]
    assert loop["frames_in"] >= 3 * loop["ticks"]


def test_bus_free_simulation_equals_the_run_over_the_bus(s1_lockstep):
    sim = simulate(RunConfig(scenario="s1", controller="fo-astsmc"))
    _same_metrics(sim.metrics, s1_lockstep)


def _same_recording(sim, gateway) -> None:
    rec = gateway.recording()
    for key, arr in (("position", sim.position), ("command", sim.command)):
        assert np.array_equal(rec[key], arr), key


@pytest.mark.parametrize("scenario", ["s1", "cold-start"])
def test_bus_free_simulation_equals_the_run_over_the_bus_on_the_realistic_machine(scenario):
    """The realistic machine with every non-ideality on (profile realistic): mobile valves, lines,
    engine, LuGre seals, soil, sensors on their own clocks with late frames. The bus-free simulation
    gives the lockstep run's recording, tick by tick, bit for bit (so campaigns measure what the
    bench would)."""
    cfg = RunConfig(scenario=scenario, controller="fo-astsmc", profile="realistic")
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    assert gateway.loop_summary(clock)["faults"]["latched"] == "NONE"
    sim = simulate(cfg)
    _same_metrics(sim.metrics, gateway.metrics())
    _same_recording(sim, gateway)
    # the sensors' late frames really happened, the same ones on both sides
    assert sim.sensor_frames == nodes["plant"].sensors.summary()
    assert sim.sensor_frames["frames_late"] > 1000
    assert np.abs(sim.true_position - sim.position).max() < 0.05


@pytest.mark.parametrize("seed", [1, 3, 134072043])
def test_bus_free_simulation_equals_the_run_over_the_bus_for_other_sensor_seeds(seed):
    """The same equality for other sensor seeds (a campaign draws them), over 1.5 s of S1. With these
    seeds the boom sensor's first frame arrives after tick 0, so the gateway sends neutral until it has
    a position from every sensor and starts holding one tick later: the simulation must do the same."""
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job, run_config
    from exhil.campaign.spec import parse_campaign

    campaign = parse_campaign({"name": "seeds", "draws": 1, "scenarios": ["s1"], "controllers": ["fo-astsmc"],
                               "horizon": 1.5, "profile": "realistic",
                               "parameter": [{"path": "machine.sensors.seed", "dist": "fixed", "value": seed}]})
    cfg = run_config(make_job(campaign, 0, base_scenarios(campaign), gain_dicts(campaign)))
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    summary = gateway.loop_summary(clock)
    assert summary["faults"]["latched"] == "NONE"
    assert summary["neutral_ticks"] == 1          # the late first frame this test is about did happen
    sim = simulate(cfg)
    _same_metrics(sim.metrics, gateway.metrics())
    _same_recording(sim, gateway)
    assert sim.sensor_frames == nodes["plant"].sensors.summary()


def test_s2_bus_free_equals_bus_with_loads():
    cfg = RunConfig(scenario="s2", controller="fo-astsmc")
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    sim = simulate(cfg)
    _same_metrics(sim.metrics, gateway.metrics())
    assert np.abs(sim.loads).max() > 1000.0              # the S2 loads really acted on the plant


def test_lockstep_is_deterministic():
    cfg = RunConfig(scenario="s2", controller="fo-astsmc")
    runs = []
    for _ in range(2):
        gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), max_time=9.0)
        runs.append(gateway.recording())
    for key in ("reference", "position", "command"):
        assert np.array_equal(runs[0][key], runs[1][key]), key


def _run_cli(args, timeout):
    out = subprocess.run([sys.executable, "-m", "exhil.cli", *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def test_separate_processes_over_udp_multicast_in_lockstep(tmp_path):
    """Plant and ECU as their own processes on a bus that crosses processes: same numbers."""
    path = tmp_path / "out.json"
    out = _run_cli(["run", "--bus", "udp_multicast:239.74.163.21", "--mode", "lockstep", "--json", str(path)], 600)
    r = json.loads(path.read_text())
    assert r["processes"] == "multi" and r["bus"] == {"interface": "udp_multicast", "channel": "239.74.163.21"}
    _same_metrics(r, simulate(RunConfig(scenario="s1")).metrics)
    assert "RMSE (mm)" in out.stdout


@pytest.mark.vcan
def test_separate_processes_over_socketcan_vcan0_in_lockstep(tmp_path):
    """The SocketCAN path on a real kernel: plant and ECU in their own processes, frames on vcan0."""
    path = tmp_path / "out.json"
    _run_cli(["run", "--bus", "socketcan:vcan0", "--mode", "lockstep", "--json", str(path)], 1500)
    r = json.loads(path.read_text())
    assert r["bus"] == {"interface": "socketcan", "channel": "vcan0"} and r["processes"] == "multi"
    assert r["samples"] == 22001
    _same_metrics(r, simulate(RunConfig(scenario="s1")).metrics)
    assert r["average"]["rmse_mm"] <= RMSE_BAR_MM
    assert max(r["joints"][j]["maxe_mm"] for j in JOINTS) <= MAXE_BAR_MM


def test_realtime_on_the_embedded_bus(s1_lockstep):
    """Real time, three nodes on their own absolute-deadline clocks (threads), virtual bus."""
    cfg = RunConfig(scenario="s1", controller="fo-astsmc", mode="realtime",
                    # this shared VM stalls for several ms now and then: a stall must not end the run
                    timing_overrides={"sensor_timeout": 0.05, "valve_timeout": 0.05, "heartbeat_timeout": 0.2,
                                      "overrun_streak": 50})
    r = run(cfg)
    loop = r["loop"]
    # the cycle ran to its end: each of its deadlines either ran or was skipped by a realignment (this
    # VM's stalls skip a few per cent of them, more under load), and most ran
    assert r["samples"] + loop["skipped_deadlines"] >= 22001, loop
    assert r["samples"] >= 0.75 * 22001, loop
    assert 21.0 < r["wall_time_s"] < 26.0                 # paced by the wall clock, not faster, not much slower
    # absolute deadlines: no drift, however many deadlines a stall of this VM made the loop skip
    assert abs(loop["deadline_period_us"] - 1000.0) < 1.0, loop
    assert loop["faults"]["latched"] == "NONE"
    # the plant kept up with the wall clock: the periods its own stalls skipped were simulated late
    assert (r["plant"]["ticks"] + r["plant"]["caught_up_periods"]) * 0.001 >= r["cycle_duration_s"], r["plant"]
    # accuracy in real time stays near the lockstep figure (jitter and stalls cost a little)
    assert r["average"]["rmse_mm"] <= max(RMSE_BAR_MM, 1.5 * s1_lockstep["average"]["rmse_mm"])


def test_a_stalled_real_time_plant_simulates_the_time_it_missed():
    """The machine keeps moving while its simulator's loop stalls: the periods a real-time plant missed
    are simulated on the following ticks, one extra per tick, so that the plant does not fall ever
    further behind the gateway's clock (a tracking error that is only lag) and no sensor frame shows
    more than two periods of motion (which the gateway would take for a spike)."""
    import can
    from exhil.running.run import build_plant
    profile = resolve_profile(RunConfig(scenario="s1"))
    with can.Bus(interface="virtual", channel="stall-test", receive_own_messages=False) as bus:
        plant = build_plant(bus, profile, "s1")
        T = profile.timing.period
        plant.step(0.0)
        start = plant.state.time
        plant.step(T)
        assert plant.state.time - start == pytest.approx(T)
        t = T + 0.050                                   # a 50 ms stall: 49 deadlines skipped
        plant.step(t)
        assert plant.behind == 48 and plant.state.time - start == pytest.approx(3 * T)
        for _ in range(60):
            t += T
            plant.step(t)
        assert plant.behind == 0 and plant.caught_up == 49
        assert plant.state.time - start == pytest.approx(t)      # caught up with the wall clock
        plant.step(t + 5.0)                              # a 5 s stall: owed up to 1 s, the rest said lost
        assert plant.behind == 1000 - 1 and plant.lost_time == pytest.approx(5.0 - T - 1000 * T)


@pytest.mark.vcan
def test_a_socketcan_node_that_stalls_loses_no_frame_of_a_long_burst():
    """A node's SocketCAN socket holds what arrives while it is not reading: 2000 frames (a default
    receive buffer holds a few hundred), all read back afterwards, in order."""
    import can
    from exhil_lib.busio import SOCKETCAN_RCVBUF, open_bus
    from exhil_lib.profile import BusSpec
    reader = open_bus(BusSpec.parse("socketcan:vcan0"))
    try:
        import socket
        assert reader.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= SOCKETCAN_RCVBUF
        with can.Bus(interface="socketcan", channel="vcan0") as sender:
            for k in range(2000):
                sender.send(can.Message(arbitration_id=0x7A0, data=k.to_bytes(2, "little"), is_extended_id=False),
                            timeout=1.0)
        got = []
        while (m := reader.recv(0.5)) is not None:
            if m.arbitration_id == 0x7A0:
                got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(2000))
    finally:
        reader.shutdown()


def test_the_bus_free_simulation_latches_the_faults_the_gateway_latches(tmp_path):
    """The simulation runs the gateway's own supervisor and E2E counter check, not a copy of their
    rules: a lost sensor frame (max_counter_delta = 1 on the bench) ends both runs with the same fault,
    at the same tick, on the same joint, after the same recorded rows."""
    scenario = tmp_path / "lossy.toml"
    scenario.write_text('base = "s1"\n[plant]\nsensors.frame_loss = 2e-4\nsensors.seed = 3\n')
    cfg = RunConfig(scenario=str(scenario), controller="fo-astsmc")
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    sup = gateway.supervisor
    assert sup.fault.name == "E2E_SEQUENCE" and nodes["plant"].sensors.summary()["frames_lost"] >= 1
    sim = simulate(cfg)
    assert sim.fault == {"fault": sup.fault.name, "joint": sup.fault_joint, "reason": sup.fault_reason,
                         "t": sup.fault_time}
    rec = gateway.recording()
    assert len(sim.position) == len(rec["position"]) > 0
    _same_recording(sim, gateway)
    _same_metrics(sim.metrics, gateway.metrics())
