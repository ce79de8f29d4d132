"""Who may move the machine, the machine's side (issue 19): the E-stop as a machine has it.

- the hardwired enable chain: the ECU's enable output (a wire, not a frame) cuts the valves' supply in
  every mode but AUTO, and when the ECU is dead or was never there; across processes the wire fails safe;
  a wrong [safety] table is one line;
- on SocketCAN vcan0 (user-mode Linux): the wire between processes, and the gateway hearing only other
  senders on its own identifiers.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from dbc.codec import BusContract
from exhil_lib.busio import open_bus
from exhil_lib.enable_chain import SafetySpec, valve_supply, wire_dir, wire_name
from exhil_lib.errors import BadValue
from exhil_lib.frames import CanFrame
from exhil_lib.profile import BusSpec, load_profile
from exhil.running.run import GATEWAY_READS, PLANT_READS, RunConfig, build_gateway, build_plant, open_node_bus
from hil_tests.machine_safety_helpers import ENABLED, PERIOD, PROFILE, ROOT, _machine, _udp


# ---------------------------------------------------------------------------- the enable chain

def test_the_ecus_enable_output_cuts_the_valves_supply_whatever_the_frames_say():
    """Valve frames with a correct E2E and the enable set, every tick: the spools stay centred while the
    ECU is OFF, follow in AUTO, centre again in ESTOP, and when the ECU stops driving its output (dead:
    after its heartbeat timeout) the supply is cut. The valve nodes themselves take every frame (ACTIVE):
    it is the supply that stops them, as on a machine."""
    profile, plant, ecu, sender = _machine("chain-modes")
    contract, gw = BusContract.from_profile(profile), BusContract.from_profile(profile)
    t, seen = 0.0, {}
    try:
        def ticks(n, with_ecu=True):
            nonlocal t
            spools = []
            for _ in range(n):
                for m in contract.encode_roles(ENABLED, CanFrame.build):
                    sender.send(m)
                for m in gw.encode_roles({"gateway.state": 1}, CanFrame.build):
                    sender.send(m)
                plant.step(t)
                if with_ecu:
                    ecu.step(t)
                spools.append(float(np.max(np.abs(plant.spools))))
                t += PERIOD
            return spools
        seen["OFF"] = ticks(100)
        assert plant.valves[1].state == "ACTIVE"
        assert ecu.request("MODE_AUTO")
        seen["AUTO"] = ticks(20)
        ecu.request("ESTOP")
        seen["ESTOP"] = ticks(20)
        ecu.request("RESET") and ecu.request("MODE_AUTO")
        ticks(20)
        seen["dead"] = ticks(int(profile.timing.heartbeat_timeout / PERIOD) + 20, with_ecu=False)
    finally:
        for b in (plant.bus, ecu.bus, sender):
            b.shutdown()
    assert max(seen["OFF"]) == 0.0
    assert seen["AUTO"][-1] == pytest.approx(0.8)
    assert seen["ESTOP"][2:] == [0.0] * 18                    # the ECU's tick, then the plant's next one
    n_alive = int(profile.timing.heartbeat_timeout / PERIOD)
    assert seen["dead"][n_alive - 5] > 0.5 and seen["dead"][-1] == 0.0
    reasons = [why for _, on, why in plant.supply.events if not on]
    assert any("dead" in r for r in reasons) and any("off" in r for r in reasons)


def test_without_a_wire_the_valves_have_no_supply():
    """A plant whose profile has an enable chain but no ECU drives it (a broken wire, an ECU never
    started): no supply, the spools stay centred. A profile without a chain obeys its frames alone."""
    profile = PROFILE.with_bus(BusSpec.parse("virtual:chain-none"))
    plant = build_plant(open_node_bus(profile, PLANT_READS), profile, "s1")
    free = dataclasses.replace(profile, extra={**profile.extra, "safety": {"enable_chain": "none"}})
    free = free.with_bus(BusSpec.parse("virtual:chain-free"))
    plant_free = build_plant(open_node_bus(free, PLANT_READS), free, "s1")
    senders = [can.Bus(interface="virtual", channel=c) for c in ("chain-none", "chain-free")]
    try:
        from exhil_lib.clock import LockstepClock
        for p in (plant, plant_free):
            p.use_clock(LockstepClock(PERIOD, lambda timeout: True))
        contracts = [BusContract.from_profile(profile) for _ in senders]     # a counter each
        for k in range(50):
            for bus, contract in zip(senders, contracts):
                for m in contract.encode_roles(ENABLED, CanFrame.build):
                    bus.send(m)
            plant.step(k * PERIOD)
            plant_free.step(k * PERIOD)
        assert plant.supply is not None and plant_free.supply is None
        assert float(np.max(np.abs(plant.spools))) == 0.0 and not plant.supply.supplied
        assert float(np.max(np.abs(plant_free.spools))) == pytest.approx(0.8)
    finally:
        for b in (plant.bus, plant_free.bus, *senders):
            b.shutdown()


def test_the_wire_between_processes_fails_safe(tmp_path):
    """Across processes the wire is a small file in shared memory named after the bus: an ECU process
    that drives it powers the valves; killed (SIGKILL: no goodbye) the supply goes once the count stops;
    a graceful end turns it off at once and removes the file."""
    profile = PROFILE.with_bus(_udp(50))
    supply = valve_supply(profile)
    path = wire_dir() / wire_name(profile.bus)
    code = ("import sys, time\nfrom exhil_lib.enable_chain import enable_output\nfrom exhil_lib.profile import load_profile, BusSpec\n"
            f"out = enable_output(load_profile('bench').with_bus(BusSpec.parse({str(profile.bus)!r})))\n"
            "print('up', flush=True)\nend = time.monotonic() + float(sys.argv[1])\n"
            "while time.monotonic() < end:\n    out.write(True)\n    time.sleep(0.001)\nout.close()\n")

    def watch(seconds):
        states, t0 = [], time.monotonic()
        while time.monotonic() - t0 < seconds:
            states.append(supply.on(time.monotonic()))
            time.sleep(0.001)
        return states
    ecu = subprocess.Popen([sys.executable, "-c", code, "30"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert ecu.stdout.readline().strip() == "up"
        assert watch(0.3)[-1] is True
        ecu.kill()
        ecu.wait()
        after = watch(supply.stale_after + 0.2)
        assert after[0] is True and after[-1] is False          # stale once the count stopped
    finally:
        if ecu.poll() is None:
            ecu.kill()
    ecu = subprocess.Popen([sys.executable, "-c", code, "0.4"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert ecu.stdout.readline().strip() == "up"
    states = watch(0.3)
    ecu.wait(timeout=10)
    end = watch(0.02)
    supply.close()
    assert states[-1] is True and end[-1] is False and not path.exists()


def test_a_profile_safety_table_that_is_wrong_says_so_in_one_line():
    for table, text in (({"enable_chain": "relay"}, "enable_chain"), ({"stale_after": -1}, "stale_after"),
                        ({"enabled_in": "AUTO"}, "enabled_in"), ({"cut": 1}, "not a safety key")):
        profile = dataclasses.replace(PROFILE, extra={**PROFILE.extra, "safety": table})
        with pytest.raises(BadValue, match=text):
            SafetySpec.from_profile(profile)
    assert SafetySpec.from_profile(PROFILE).enable_chain == "pilot-cutoff"
    for name in ("foreign-j1939", "canopen", "canopen-cyclic", "realistic"):
        assert SafetySpec.from_profile(load_profile(name)).wired, name


# ---------------------------------------------------------------------------- on a kernel bus (vcan)
@pytest.mark.vcan
def test_over_vcan_the_wire_works_and_the_gateway_hears_only_others_on_its_identifiers():
    """On SocketCAN (vcan0, in user-mode Linux where this kernel has none): the enable chain's wire between
    an ECU process and the plant's reader (the guest's own /dev/shm), and the own-identifier watch: a
    socket does not receive its own frames, so the gateway's own are never taken for another's, and a
    frame from another socket on VALVE_CMD latches FOREIGN_SENDER."""
    from exhil_lib.clock import LockstepClock
    profile = PROFILE.with_bus(BusSpec.parse("socketcan:vcan0"))
    supply = valve_supply(profile)
    code = ("import time\nfrom exhil_lib.enable_chain import enable_output\nfrom exhil_lib.profile import load_profile, BusSpec\n"
            "out = enable_output(load_profile('bench').with_bus(BusSpec.parse('socketcan:vcan0')))\n"
            "print('up', flush=True)\nend = time.monotonic() + 1.0\n"
            "while time.monotonic() < end:\n    out.write(True)\n    time.sleep(0.001)\nout.close()\n")
    ecu = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert ecu.stdout.readline().strip() == "up"
        t0, states = time.monotonic(), []
        while time.monotonic() - t0 < 0.4:
            states.append(supply.on(time.monotonic()))
            time.sleep(0.002)
        assert states[-1] is True
    finally:
        ecu.wait(timeout=30)
    assert supply.on(time.monotonic()) is False
    supply.close()

    bus, other = open_node_bus(profile, GATEWAY_READS), open_bus(profile.bus)
    try:
        gw = build_gateway(bus, profile, RunConfig())
        gw.use_clock(LockstepClock(PERIOD, lambda timeout: True))
        for k in range(30):
            gw.step(k * PERIOD)
            time.sleep(0.001)
            gw.inbox.drain(k * PERIOD)
        assert gw.supervisor.fault.name == "NONE", gw.supervisor.fault_reason
        for m in BusContract.from_profile(profile).encode_roles(ENABLED, CanFrame.build):
            other.send(m)
        time.sleep(0.05)
        gw.inbox.drain(0.031)
        assert gw.supervisor.fault.name == "FOREIGN_SENDER"
    finally:
        bus.shutdown()
        other.shutdown()
