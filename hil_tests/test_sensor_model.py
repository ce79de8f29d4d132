"""The position sensors as real ones are (plant_server/sensor_model.py): noise, the conditioner's
bandwidth, each sensor's own sampling clock, the frame's latency and jitter, lost frames.

Known answers computed here from the parameters. The model is called by the plant node and by the
bus-free simulation alike; that they stay equal is test_realistic_machine.py's (over the bus).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from exhil_lib.errors import BadValue
from exhil_lib.machine import Sensors, load_machine
from plant_server.sensor_model import SensorModel

T = 0.001


def _run(model, positions):
    """Feed a (n, 3) true-position history; return per tick the list of readings."""
    return [model.readings(np.asarray(p, float)) for p in positions]


def test_noise_only_draws_as_the_scenario_noise_always_has():
    """S3's sensor_noise: one normal(0, sigma, 3) per tick from default_rng(seed), added."""
    sigma, seed = 3e-6, 7
    model = SensorModel(Sensors(noise_rms=sigma, seed=seed), T)
    rng = np.random.default_rng(seed)
    truth = np.random.default_rng(1).uniform(0.1, 0.5, (200, 3))
    for p, readings in zip(truth, _run(model, truth)):
        expected = [a + n for a, n in zip(p.tolist(), rng.normal(0.0, sigma, 3).tolist())]
        assert readings == [(0, expected[0], False), (1, expected[1], False), (2, expected[2], False)]


def test_ideal_sensors_report_the_truth_on_their_tick():
    model = SensorModel(Sensors(), T)
    assert model.readings(np.array([0.1, 0.2, 0.3])) == [(0, 0.1, False), (1, 0.2, False), (2, 0.3, False)]


def test_ideal_sensors_without_noise_give_the_kernels_frames_without_calling_it():
    """readings() answers the ideal, noiseless model itself (the bench's 1 kHz path): the frames, the
    counters and the generator are what the kernel gives and leaves."""
    from plant_server.sensor_model import sensor_readings
    a, b = SensorModel(Sensors(), T), SensorModel(Sensors(), T)
    cap = b.frames_capacity
    out = np.zeros(cap, np.int64), np.zeros(cap), np.zeros(cap, np.bool_)
    truth = np.random.default_rng(5).uniform(0.1, 0.5, (50, 3))
    for p in truth:
        n = sensor_readings(b.kernel_state, b.rng, p, *out)
        assert a.readings(p) == list(zip(out[0][:n].tolist(), out[1][:n].tolist(), out[2][:n].tolist()))
    assert a.summary() == b.summary() and a.rng.random() == b.rng.random()
    assert all(np.array_equal(x, y) for x, y in zip(a.kernel_state, b.kernel_state))


def test_noise_rms_and_independence():
    model = SensorModel(Sensors(noise_rms=2e-6, seed=3, latency=1e-5), T)
    truth = np.full((20000, 3), 0.3)
    values = np.array([[v for _, v, _ in r] for r in _run(model, truth)[1:]]) - 0.3
    assert np.std(values, axis=0) == pytest.approx([2e-6] * 3, rel=0.03)
    lag1 = np.mean(values[1:, 0] * values[:-1, 0]) / np.var(values[:, 0])
    assert abs(lag1) < 0.03


def test_conditioner_bandwidth_is_a_first_order_low_pass():
    """A ramp through a first-order low pass lags it by its time constant 1 / (2 pi f); a step
    reaches 1 - 1/e after it."""
    bw = 250.0
    tau = 1.0 / (2.0 * math.pi * bw)
    model = SensorModel(Sensors(bandwidth=bw), T)
    speed = 0.1                                          # m/s
    truth = np.array([[0.1 + speed * k * T] * 3 for k in range(200)])
    out = _run(model, truth)
    last = out[-1][0][1]
    assert truth[-1, 0] - last == pytest.approx(speed * tau, rel=1e-6)
    model = SensorModel(Sensors(bandwidth=bw), T)
    step = np.array([[0.1] * 3] + [[0.2] * 3] * 40)
    out = _run(model, step)
    # the true position is linear between ticks (0.1 at tick 0, 0.2 from tick 1): ramp-invariant exact
    t = np.arange(41) * T
    expected = np.where(t <= T, 0.1 + 0.1 * t / T - 0.1 * tau / T * (1 - np.exp(-t / tau)),
                        0.2 - 0.1 * tau / T * (np.exp(-(t - T) / tau) - np.exp(-t / tau)))
    assert np.allclose([r[0][1] for r in out], expected, atol=1e-12)


def test_a_slow_clock_skips_ticks_and_a_fast_one_doubles_them_at_the_drift_rate():
    drift = (200.0, -300.0, 0.0)                        # ppm
    model = SensorModel(Sensors(clock_drift=drift, phase=(0.5, 0.5, 0.5)), T)
    n = 20000                                            # 20 s
    out = _run(model, np.full((n, 3), 0.3))
    per_tick = np.array([[sum(1 for j, _, _ in r if j == s) for s in range(3)] for r in out])
    # sensor 0 samples every T (1 + 200e-6): over 20 s it misses 20000 * 200e-6 / (1 + ...) = 4 ticks
    assert np.sum(per_tick[:, 0] == 0) == pytest.approx(n * 200e-6, abs=1)
    assert np.sum(per_tick[:, 0] == 2) == 0
    assert np.sum(per_tick[:, 1] == 2) == pytest.approx(n * 300e-6, abs=1)
    assert np.all(per_tick[:, 2] == 1)
    assert per_tick[:, 1].sum() == pytest.approx(n / (1 - 300e-6), abs=1)


def test_a_frame_later_than_its_sensors_phase_is_read_on_the_next_tick():
    """A sensor samples phase T before a tick; its frame arrives latency later: in time if latency <=
    phase T, else the gateway reads it one tick late (and holds the older value meanwhile)."""
    lat = 0.4e-3
    model = SensorModel(Sensors(phase=(0.3, 0.5, 0.9), latency=lat), T)
    truth = np.array([[0.1 + 0.01 * k] * 3 for k in range(50)])
    out = _run(model, truth)
    for k in range(2, 50):
        got = {j: v for j, v, _ in out[k]}
        assert set(got) == {0, 1, 2}
        # sensor 0 (0.3 T < latency): the sample taken 0.3 T before tick k - 1
        assert got[0] == pytest.approx(truth[k - 1, 0] - 0.3 * 0.01, abs=1e-12)
        # sensors 1 and 2 in time: their samples 0.5 T and 0.9 T before tick k
        assert got[1] == pytest.approx(truth[k, 1] - 0.5 * 0.01, abs=1e-12)
        assert got[2] == pytest.approx(truth[k, 2] - 0.9 * 0.01, abs=1e-12)
    assert model.frames_late == 49


def test_jitter_makes_a_share_of_frames_late_and_keeps_each_sensors_order():
    """Latency 0.25 ms + U(0, 0.3 ms) against a 0.45 ms phase: late when the jitter exceeds 0.2 ms,
    one frame in three."""
    model = SensorModel(Sensors(phase=(0.45, 0.45, 0.45), latency=0.25e-3, latency_jitter=0.3e-3, seed=5), T)
    n = 30000
    truth = np.array([[0.1 + 1e-5 * k] * 3 for k in range(n)])
    out = _run(model, truth)
    assert model.frames_late / (3 * n) == pytest.approx(1.0 / 3.0, abs=0.02)
    last = [-1.0] * 3
    for r in out:
        for j, v, _ in r:
            assert v > last[j]                            # never out of order
            last[j] = v


def test_lost_frames_are_flagged_at_their_rate():
    model = SensorModel(Sensors(frame_loss=0.01, seed=2, latency=1e-5), T)
    out = _run(model, np.full((20000, 3), 0.3))
    lost = sum(1 for r in out for _, _, is_lost in r if is_lost)
    assert lost == model.frames_lost
    assert lost / 60000 == pytest.approx(0.01, rel=0.15)


def test_the_realistic_machines_sensors_are_valid_and_seeded():
    s = load_machine("realistic").sensors
    a = _run(SensorModel(s, T), np.full((500, 3), 0.3))
    b = _run(SensorModel(s, T), np.full((500, 3), 0.3))
    assert a == b


def test_a_bad_phase_is_one_clear_error():
    with pytest.raises(BadValue, match="phase"):
        SensorModel(dataclasses.replace(Sensors(), phase=(0.2, 1.5, 0.0)), T)


def test_the_kernel_called_with_the_generator_gives_the_wrappers_frames():
    """The compiled simulation calls sensor_readings with the Generator itself; the node's readings()
    passes its bit generator's addresses. Same frames, same counters, same draws left."""
    from numba import njit

    from plant_server.sensor_model import sensor_readings

    @njit
    def loop(state, rng, truth, out_sensor, out_value, out_lost, frames):
        n_all = 0
        for k in range(truth.shape[0]):
            n = sensor_readings(state, rng, truth[k], out_sensor, out_value, out_lost)
            for i in range(n):
                frames[n_all + i, 0] = k
                frames[n_all + i, 1] = out_sensor[i]
                frames[n_all + i, 2] = out_value[i]
                frames[n_all + i, 3] = out_lost[i]
            n_all += n
        return n_all

    s = dataclasses.replace(load_machine("realistic").sensors, frame_loss=0.02, latency_jitter=1.5e-3)
    truth = 0.3 + np.cumsum(np.random.default_rng(3).normal(0.0, 1e-5, (3000, 3)), axis=0)
    a, b = SensorModel(s, T), SensorModel(s, T)
    expected = [(k, j, v, lost) for k, r in enumerate(_run(a, truth)) for j, v, lost in r]
    cap = b.frames_capacity
    frames = np.zeros((4 * len(truth), 4))
    n = loop(b.kernel_state, b.rng, truth, np.zeros(cap, np.int64), np.zeros(cap), np.zeros(cap, np.bool_), frames)
    got = [(int(k), int(j), v, bool(lost)) for k, j, v, lost in frames[:n].tolist()]
    assert got == expected and a.summary() == b.summary() and a.frames_lost > 0
    assert a.rng.random() == b.rng.random()


def test_frames_long_in_flight_on_a_fast_clock_all_arrive_in_order():
    """Latency + jitter of many periods and a sensor sampling faster than the ticks: the per-sensor
    queues hold them all (their capacity is sized from the configuration) and deliver each, in order."""
    s = Sensors(clock_drift=(-4e5, 0.0, 3e5), phase=(0.1, 0.5, 0.9), latency=7.3e-3, latency_jitter=6e-3, seed=8)
    model = SensorModel(s, T)
    n = 4000
    truth = np.array([[0.1 + 1e-5 * k] * 3 for k in range(n)])
    out = _run(model, truth)
    last = [-1.0] * 3
    delivered = [0, 0, 0]
    for r in out:
        for j, v, _ in r:
            assert v > last[j]
            last[j] = v
            delivered[j] += 1
    # every sample taken up to the last tick, less those still in flight (at most latency + jitter)
    taken = [math.floor(((n - 1) * T + p * T) / (T * (1 + d * 1e-6))) + 1
             for p, d in zip((0.1, 0.5, 0.9), (-4e5, 0.0, 3e5))]
    for j in range(3):
        in_flight_max = math.ceil(13.3e-3 / (T * (1 + s.clock_drift[j] * 1e-6))) + 1
        assert taken[j] - in_flight_max <= delivered[j] <= taken[j]


def test_a_clock_drift_that_stops_the_clock_is_one_clear_error():
    with pytest.raises(BadValue, match="clock_drift"):
        SensorModel(Sensors(clock_drift=(0.0, -1e6, 0.0)), T)


def test_a_copied_model_draws_from_its_own_generator():
    """readings() hands the kernel its Generator's addresses: a deep copy (or an unpickled model) must
    draw from its own copy, the same numbers as the original, without advancing the original."""
    import copy
    import pickle

    s = load_machine("realistic").sensors
    truth = np.full((300, 3), 0.3)
    a = SensorModel(s, T)
    _run(a, truth[:100])
    b, c = copy.deepcopy(a), pickle.loads(pickle.dumps(a))
    rest = _run(a, truth[100:])
    assert _run(b, truth[100:]) == rest and _run(c, truth[100:]) == rest
    assert a.summary() == b.summary() == c.summary()
