"""What the machine-safety tests (hil_tests/test_machine_safety_*.py, issue 19) share: the bench profile,
its timing relaxed for a loaded host, valve frames that drive every spool with the enable set, a
udp_multicast bus per test, node processes started and stopped, and a plant and an ECU in lockstep on a
virtual bus."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import can

from exhil_lib.machine import JOINTS
from exhil_lib.profile import BusSpec, load_profile
from exhil.running.run import ECU_READS, PLANT_READS, build_ecu, build_plant, open_node_bus

ROOT = Path(__file__).resolve().parent.parent
PROFILE = load_profile("bench")
PERIOD = PROFILE.timing.period
RELAXED = ["--timing=sensor_timeout=0.25", "--timing=valve_timeout=0.1", "--timing=heartbeat_timeout=0.3",
           "--timing=overrun_streak=1000", "--timing=max_counter_delta=15"]
ENABLED = {f"{j}.valve_command": 0.8 for j in JOINTS} | {f"{j}.valve_enable": 1 for j in JOINTS}


def _udp(n: int) -> BusSpec:
    return BusSpec.parse(f"udp_multicast:239.74.179.{n}:{44790 + n}")



def _spawn(log: Path, *argv, **kw):
    from exhil.running.launch import start_node
    return start_node(log.stem, list(argv), log, cwd=ROOT, **kw)


def _stop(*procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)



def _machine(channel: str, profile=PROFILE):
    profile = profile.with_bus(BusSpec.parse(f"virtual:{channel}"))
    plant = build_plant(open_node_bus(profile, PLANT_READS), profile, "s1")
    ecu = build_ecu(open_node_bus(profile, ECU_READS), profile, autostart=False)
    sender = can.Bus(interface="virtual", channel=channel)
    from exhil_lib.clock import LockstepClock
    clock = LockstepClock(PERIOD, lambda timeout: True)
    plant.use_clock(clock)
    ecu.use_clock(clock)
    return profile, plant, ecu, sender
