"""`exhil benchmark`'s own measurements (the whole benchmark is a minute of real time per repetition and is
run by hand: docs/performance.md). Here the parts a reader of its figures relies on."""

from __future__ import annotations

import os

import can
import numpy as np

from exhil.benchmarks.loop import PROBE_ID, floor_ticks, sensor_to_valve
from exhil_lib.busio import grow_receive_buffer
from exhil_lib.profile import BusSpec, load_profile


def test_the_least_tick_sends_one_frame_at_each_deadline_on_the_gateways_grid():
    """floor_ticks: one frame per deadline, on the bus (a second socket receives each), a period apart on
    the kernel's receive stamps, and a tick that is the time from the deadline to that send."""
    group, port = f"239.74.177.{os.getpid() % 200 + 20}", 46500 + os.getpid() % 100
    profile = load_profile("bench").with_bus(BusSpec.parse(f"udp_multicast:{group}:{port}"))
    rx = can.Bus(interface="udp_multicast", channel=group, port=port)
    try:
        grow_receive_buffer(rx, 4 << 20)
        out = floor_ticks(profile, 0.4)
        stamps = []
        while (m := rx.recv(0.2)) is not None:
            if m.arbitration_id == PROBE_ID:
                stamps.append(m.timestamp)
    finally:
        rx.shutdown()
    assert len(stamps) == 400
    gaps = np.diff(stamps)
    assert abs(np.median(gaps) - profile.timing.period) < 1e-4, np.median(gaps)
    # the send, measured from the deadline: more than nothing, less than a period at the median
    assert 0.0 < out["p50"] < 1000.0 and out["p50"] <= out["p99"] <= out["max"]


def test_sensor_to_valve_takes_the_last_position_before_each_valve_frame_after_a_full_set():
    """The latency: from the last position frame before a valve command frame to it, once each joint
    has been seen; a valve frame before the first full set counts nothing."""
    times = np.array([0.0, 1.0, 2.0, 2.5, 3.0, 10.0, 10.2, 11.0])
    kinds = np.array([0, 3, 1, 2, 3, 0, 2, 3])
    assert np.allclose(sensor_to_valve(times, kinds), [0.5, 0.8], rtol=0, atol=1e-12)
