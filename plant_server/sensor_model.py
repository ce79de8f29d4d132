"""The cylinder position sensors as real ones are: what each sensor frame carries, and on which tick
it reaches the gateway. Pure math: no I/O, no clock (it counts the ticks it is called on).

Both the plant node (plant_server/node.py, `PlantNode._send_positions`) and the bus-free simulation
(exhil/running/sim.py) call `SensorModel.readings` once per tick with the plant's true positions at that tick,
and get the same frames with the same random draws in the same order; that is what keeps the
simulation bit-identical to the lockstep run over the bus (hil_tests/test_sensor_model.py,
test_realistic_machine.py).

Per sensor (machine file [sensors], exhil_lib.machine.Sensors; each part off at its default):
- the signal conditioner: a first-order low-pass of `bandwidth` Hz on the true position, discretised
  exactly for a position that is linear between ticks (ramp-invariant);
- its own sampling clock: a sample every T (1 + clock_drift 1e-6), the first `phase` T before tick 0,
  the value interpolated between the ticks around it (the plant is only known at its ticks), plus
  white noise of `noise_rms`;
- the frame: it arrives `latency` + U(0, latency_jitter) after its sample, never before the sensor's
  previous frame (a node sends in order); it reaches the gateway on the first tick at or after its
  arrival. A frame that arrives after a tick is read on the next one: in that tick the gateway holds
  the previous value, in the next it reads two frames of that sensor (and uses the newer). With a
  drifting clock a tick now and then sees no new sample, or two;
- `frame_loss`: a frame is lost with that probability. It is still built (its E2E counter advances:
  the receiver sees the gap, which the bench profile's max_counter_delta = 1 makes a fault).

Random draws, per tick: the noise of every sample taken in that tick (sensor order, then time), then
their jitter, then their loss, each as one vector draw and only when that part is on. With only
`noise_rms` set and the sensors in phase, that is one `normal(0, noise_rms, 3)` per tick, as the
scenario `sensor_noise` of S3 has always drawn.
"""

from __future__ import annotations

import math

import numpy as np

from exhil_lib.errors import BadValue

N_SENSORS = 3


class SensorModel:
    """The three position sensors of a machine; `readings(true_positions)` once per tick."""

    def __init__(self, sensors, period: float):
        self.config = sensors
        self.period = float(period)
        self.noise = float(sensors.noise_rms)
        self.rng = np.random.default_rng(int(sensors.seed))
        self.ideal = bool(sensors.ideal)
        self.frames_late = 0          # frames read one or more ticks after the tick they were due in
        self.frames_lost = 0
        self.ticks_without_frame = 0  # (sensor, tick) pairs in which a sensor delivered nothing
        T = self.period
        if not self.ideal:
            bw = float(sensors.bandwidth)
            if bw > 0.0:
                # ramp-invariant first-order low-pass: y_k = a y_k-1 + b0 x_k + b1 x_k-1
                tau = 1.0 / (2.0 * math.pi * bw)
                a = math.exp(-T / tau)
                c = tau / T * (1.0 - a)
                self._filt = (a, 1.0 - c, c - a)
            else:
                self._filt = None
            drift = _three(sensors.clock_drift, "sensors.clock_drift")
            phase = _three(sensors.phase, "sensors.phase")
            if any(not 0.0 <= p < 1.0 for p in phase):
                raise BadValue(f"sensors.phase: each in 0 .. 1 (of a period), got {phase}")
            self._sample_period = [T * (1.0 + d * 1e-6) for d in drift]
            self._first_sample = [-p * T for p in phase]
            self._latency = float(sensors.latency)
            self._jitter = float(sensors.latency_jitter)
            self._loss = float(sensors.frame_loss)
            if self._latency < 0.0 or self._jitter < 0.0 or not 0.0 <= self._loss < 1.0:
                raise BadValue("sensors: latency and latency_jitter >= 0, frame_loss in 0 .. 1")
            self._tick = 0
            self._sample_index = [0, 0, 0]
            self._x_prev: list[float] | None = None     # true positions at the previous tick
            self._y_prev = [0.0, 0.0, 0.0]              # conditioned positions at the previous tick
            self._queue: list[list] = [[], [], []]      # per sensor: [arrival, value, lost, due tick]
            self._last_arrival = [-math.inf] * 3

    def readings(self, true_positions) -> list[tuple[int, float, bool]]:
        """The frames that reach the gateway in this tick: (sensor index, position m, lost), oldest
        first. `true_positions`: the plant's positions at this tick (3,), m."""
        x = true_positions.tolist() if hasattr(true_positions, "tolist") else list(true_positions)
        if self.ideal:
            if self.noise > 0.0:
                noise = self.rng.normal(0.0, self.noise, 3).tolist()        # one draw per tick
                x = [p + n for p, n in zip(x, noise)]
            return [(0, x[0], False), (1, x[1], False), (2, x[2], False)]
        return self._readings(x)

    def _readings(self, x: list[float]) -> list[tuple[int, float, bool]]:
        T = self.period
        k = self._tick
        t = k * T
        if self._x_prev is None:                    # at rest before the first tick
            self._x_prev = list(x)
            self._y_prev = list(x)
        y = x
        if self._filt is not None:
            a, b0, b1 = self._filt
            y = [a * yp + b0 * xk + b1 * xp for yp, xk, xp in zip(self._y_prev, x, self._x_prev)]
        # samples taken since the previous tick, each sensor on its own clock
        new = []
        for j in range(N_SENSORS):
            m = self._sample_index[j]
            while True:
                s = self._first_sample[j] + m * self._sample_period[j]
                if s > t + 1e-9 * T:
                    break
                frac = (t - s) / T                                  # 0 .. 1: how far back from t
                new.append((j, s, y[j] - frac * (y[j] - self._y_prev[j])))
                m += 1
            self._sample_index[j] = m
        n = len(new)
        if n:
            noise = self.rng.normal(0.0, self.noise, n).tolist() if self.noise > 0.0 else None
            jitter = (self.rng.random(n) * self._jitter).tolist() if self._jitter > 0.0 else None
            lost = (self.rng.random(n) < self._loss).tolist() if self._loss > 0.0 else None
            for q, (j, s, value) in enumerate(new):
                if noise is not None:
                    value += noise[q]
                arrival = s + self._latency + (jitter[q] if jitter is not None else 0.0)
                if arrival < self._last_arrival[j]:
                    arrival = self._last_arrival[j]
                self._last_arrival[j] = arrival
                due = math.ceil((s - 1e-9 * T) / T)                 # the tick it would be read on at once
                self._queue[j].append((arrival, value, bool(lost[q]) if lost is not None else False, due))
        out = []
        limit = t + 1e-9 * T
        for j in range(N_SENSORS):
            queue = self._queue[j]
            got = 0
            while queue and queue[0][0] <= limit:
                arrival, value, is_lost, due = queue.pop(0)
                out.append((arrival, j, value, is_lost))
                if is_lost:
                    self.frames_lost += 1
                else:
                    got += 1
                    if due < k:
                        self.frames_late += 1
            if not got:
                self.ticks_without_frame += 1
        self._x_prev = x
        self._y_prev = y
        self._tick = k + 1
        out.sort(key=lambda r: (r[0], r[1]))
        return [(j, value, is_lost) for _, j, value, is_lost in out]

    def summary(self) -> dict:
        return {"frames_late": self.frames_late, "frames_lost": self.frames_lost,
                "ticks_without_frame": self.ticks_without_frame}


def _three(values, name: str) -> list[float]:
    v = [float(a) for a in (values if isinstance(values, (list, tuple)) else [values] * 3)]
    if len(v) != N_SENSORS:
        raise BadValue(f"{name}: one value per sensor (boom, arm, bucket), got {values}")
    return v
