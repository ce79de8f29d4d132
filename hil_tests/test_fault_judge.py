"""The fault matrix's judge (issue 19; from test_machine_safety.py): a case that does not recover says
which step did not happen, and a recorder that fell behind keeps the end of the run."""

from __future__ import annotations

import can

from exhil_lib.busio import open_bus
from exhil_lib.profile import BusSpec, load_profile

PERIOD = load_profile("bench").timing.period


def _udp(n: int) -> BusSpec:
    return BusSpec.parse(f"udp_multicast:239.74.179.{n}:{44790 + n}")


# ---------------------------------------------------------------------------- the fault matrix's judge
def test_a_case_that_does_not_recover_says_which_step_did_not_happen():
    from exhil.faults import Timeline, recovery
    tl = Timeline(PERIOD, "boom")
    assert recovery(tl)[1] == "no ECU status in the recording"
    tl.ecu = [(0, 2, False, 0), (100, 2, False, 0)]
    assert "never reported the RESET" in recovery(tl)[1]
    tl.ecu += [(200, 0, False, 1)]
    tl.status = [(150, 3, 1), (210, 3, 1)]
    assert "never cleared its fault" in recovery(tl)[1] and "SENSOR_TIMEOUT" in recovery(tl)[1]
    tl.status += [(220, 1, 0)]
    assert "never went back to AUTO" in recovery(tl)[1]
    tl.ecu += [(300, 2, False, 1)]
    tl.ecu_cycle = [(0, 1, True), (200, 1, False), (300, 1, False)]
    assert "no START" in recovery(tl)[1]
    tl.ecu_cycle += [(310, 2, True)]
    tl.valve = [(k, False, [0.0] * 3) for k in range(0, 400)]
    assert "never drove the valves after the START at tick 310" in recovery(tl)[1]
    tl.valve += [(420, True, [0.1] * 3)]
    ok, why = recovery(tl)
    assert ok and "driven 420" in why


def test_a_recorder_that_fell_behind_keeps_the_end_of_the_run():
    """The fault matrix and the lifecycle test judge a second listener's recording. On a loaded host (in
    user-mode Linux most) the listener falls behind, and the end of the run is still in its socket when
    the bench stops it: before the fix the recording was cut there, and a recovery that had happened, or a
    gateway's last status, was not in it (the vcan matrix's recovered=False with nothing to say)."""
    from exhil.bus_recorder import Recorder
    spec = _udp(80)
    rec = Recorder(spec)
    tx = open_bus(spec)
    try:
        for k in range(3000):
            tx.send(can.Message(arbitration_id=0x300, data=k.to_bytes(4, "little"), is_extended_id=False))
    finally:
        rec.close()
        tx.shutdown()
    got = [int.from_bytes(m.data, "little") for _, m in rec.frames if m.arbitration_id == 0x300]
    assert got == list(range(3000))
