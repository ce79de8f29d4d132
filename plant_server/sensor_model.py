"""The cylinder position sensors as real ones are: what each sensor frame carries, and on which tick
it reaches the gateway. Pure math: no I/O, no clock (it counts the ticks it is called on).

Both the plant node (plant_server/can_adapter.py, `send_sensors`) and the bus-free simulation
(exhil/running/sim.py) call `SensorModel.readings` once per tick with the plant's true positions at that tick,
and get the same frames with the same random draws in the same order; that is what keeps the
simulation bit-identical to the lockstep run over the bus (hil_tests/test_sensor_model.py,
test_realistic_machine.py). Sensors that pass the true positions through (`passes_through`: ideal and
noiseless; `readings` then draws and counts nothing) the node reads itself. The rule is the compiled kernel `sensor_readings` (numba, issue 24), over
the arrays of `SensorModel.kernel_state`; `readings` calls it and turns its out arrays into the list
of frames. A compiled loop calls the kernel itself: the state tuple first, then the Generator
`SensorModel.rng`, the true positions and out arrays of `SensorModel.frames_capacity` frames.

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
scenario `sensor_noise` of S3 has always drawn. The kernel draws them one number at a time from the
same Generator, in that order: numpy's vector draws are those scalar draws in a row, and numba's
Generator draws the same numbers as numpy's from the same bit generator (and advances it).

The frames in flight wait in a ring buffer per sensor of `queue_capacity` frames, sized at
construction for the longest latency + jitter the configuration allows (a sample of every sensor
interval in flight, with margin), so it cannot overflow; the kernel still counts an overflow
(C_OVERFLOW) and `readings` raises on it rather than drop a frame silently.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
from numba import njit
from numba.core import cgutils, types
from numba.extending import intrinsic

from exhil_lib.errors import BadValue
from exhil_lib.jit_cache import forget_unloadable_caches

forget_unloadable_caches(__file__)

N_SENSORS = 3

# kernel_state: the index of each array in the tuple
K_SCALARS = 0        # f8 (S_*): constants
K_COUNTS = 1         # i8 (C_*): the tick, the counters
K_SENSOR_F = 2       # f8 (F_*, 3): per sensor floats
K_SENSOR_I = 3       # i8 (I_*, 3): per sensor ints
K_Q_ARRIVAL = 4      # f8 (3, capacity): the frames in flight, per sensor, a ring buffer
K_Q_VALUE = 5        # f8 (3, capacity)
K_Q_DUE = 6          # i8 (3, capacity): the tick the frame would be read on at once
K_Q_LOST = 7         # b1 (3, capacity)
K_NEW_F = 8          # f8 (N_*, new capacity): scratch, the samples of this tick and their draws
K_NEW_SENSOR = 9     # i8 (new capacity): scratch, the sensor of each
K_OUT_ARRIVAL = 10   # f8 (frames capacity): scratch, the arrival of each frame out (for the sort)

# scalars
S_PERIOD = 0
S_NOISE = 1          # noise_rms, m
S_IDEAL = 2          # 1.0: the ideal path (noise only)
S_FILTER = 3         # 1.0: the conditioner's low-pass is on
S_FILT_A = 4         # y_k = a y_k-1 + b0 x_k + b1 x_k-1
S_FILT_B0 = 5
S_FILT_B1 = 6
S_LATENCY = 7
S_JITTER = 8
S_LOSS = 9
N_SCALARS = 10

# counts
C_TICK = 0
C_FRAMES_LATE = 1     # frames read one or more ticks after the tick they were due in
C_FRAMES_LOST = 2
C_TICKS_WITHOUT = 3   # (sensor, tick) pairs in which a sensor delivered nothing
C_STARTED = 4         # 1 once the first tick set the previous positions
C_OVERFLOW = 5        # frames a full queue could not take (never, by the capacity chosen)
N_COUNTS = 6

# per sensor floats
F_SAMPLE_PERIOD = 0
F_FIRST_SAMPLE = 1
F_X_PREV = 2          # true position at the previous tick
F_Y_PREV = 3          # conditioned position at the previous tick
F_LAST_ARRIVAL = 4
F_Y = 5               # scratch: conditioned position at this tick
N_SENSOR_F = 6

# per sensor ints
I_SAMPLE_INDEX = 0
I_HEAD = 1
I_LEN = 2
N_SENSOR_I = 3

# the scratch rows of this tick's samples
N_TIME = 0
N_VALUE = 1
N_NOISE = 2
N_JITTER = 3
N_LOSS = 4
N_NEW_F = 5


class SensorModel:
    """The three position sensors of a machine; `readings(true_positions)` once per tick."""

    def __init__(self, sensors, period: float):
        self.config = sensors
        self.period = float(period)
        self.noise = float(sensors.noise_rms)
        self.rng = np.random.default_rng(int(sensors.seed))
        self.ideal = bool(sensors.ideal)
        T = self.period
        scalars = np.zeros(N_SCALARS)
        scalars[S_PERIOD] = T
        scalars[S_NOISE] = self.noise
        scalars[S_IDEAL] = 1.0 if self.ideal else 0.0
        sensor_f = np.zeros((N_SENSOR_F, N_SENSORS))
        sensor_f[F_LAST_ARRIVAL] = -math.inf
        new_capacity = N_SENSORS               # the ideal path: one sample per sensor and tick
        queue_capacity = 1
        if not self.ideal:
            bw = float(sensors.bandwidth)
            if bw > 0.0:
                # ramp-invariant first-order low-pass: y_k = a y_k-1 + b0 x_k + b1 x_k-1
                tau = 1.0 / (2.0 * math.pi * bw)
                a = math.exp(-T / tau)
                c = tau / T * (1.0 - a)
                scalars[S_FILTER] = 1.0
                scalars[S_FILT_A], scalars[S_FILT_B0], scalars[S_FILT_B1] = a, 1.0 - c, c - a
            drift = _three(sensors.clock_drift, "sensors.clock_drift")
            phase = _three(sensors.phase, "sensors.phase")
            if any(not 0.0 <= p < 1.0 for p in phase):
                raise BadValue(f"sensors.phase: each in 0 .. 1 (of a period), got {phase}")
            if any(not d > -1e6 for d in drift):        # a sample period of 0 or less never ends a tick
                raise BadValue(f"sensors.clock_drift: each above -1e6 ppm, got {drift}")
            latency, jitter, loss = float(sensors.latency), float(sensors.latency_jitter), float(sensors.frame_loss)
            if latency < 0.0 or jitter < 0.0 or not 0.0 <= loss < 1.0:
                raise BadValue("sensors: latency and latency_jitter >= 0, frame_loss in 0 .. 1")
            scalars[S_LATENCY], scalars[S_JITTER], scalars[S_LOSS] = latency, jitter, loss
            sample_period = [T * (1.0 + d * 1e-6) for d in drift]
            sensor_f[F_SAMPLE_PERIOD] = sample_period
            sensor_f[F_FIRST_SAMPLE] = [-p * T for p in phase]
            # a frame in a queue at a tick was sampled within latency + jitter before the previous tick
            # or since: at most (T + latency + jitter) / sample period + 1 of them (+ margin for rounding)
            shortest = min(sample_period)
            queue_capacity = int(math.floor((T + latency + jitter) / shortest)) + 4
            new_capacity = N_SENSORS * (int(math.floor(T / shortest)) + 3)
            if queue_capacity > 1_000_000 or new_capacity > 1_000_000:
                raise BadValue(f"sensors: latency + latency_jitter ({latency + jitter:g} s) or the clock drift "
                               f"leave more than a million frames in flight per sensor; too many to model")
        self.queue_capacity = queue_capacity
        self.frames_capacity = max(N_SENSORS * queue_capacity, N_SENSORS)   # frames one tick can deliver
        self.kernel_state = (
            scalars, np.zeros(N_COUNTS, np.int64), sensor_f, np.zeros((N_SENSOR_I, N_SENSORS), np.int64),
            np.zeros((N_SENSORS, queue_capacity)), np.zeros((N_SENSORS, queue_capacity)),
            np.zeros((N_SENSORS, queue_capacity), np.int64), np.zeros((N_SENSORS, queue_capacity), np.bool_),
            np.zeros((N_NEW_F, new_capacity)), np.zeros(new_capacity, np.int64), np.zeros(self.frames_capacity))
        self._counts, self._scalars = self.kernel_state[K_COUNTS], self.kernel_state[K_SCALARS]
        self._out_sensor = np.zeros(self.frames_capacity, np.int64)
        self._out_value = np.zeros(self.frames_capacity)
        self._out_lost = np.zeros(self.frames_capacity, np.bool_)
        # numba unboxes a Generator argument in about 5 us (three ctypes.cast calls): readings() passes
        # its bit generator's addresses instead, read once here, and the kernel draws from the same state
        self._addressed_rng, self._rng_addresses = self.rng, generator_addresses(self.rng)
        self._warm_up()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()            # the addresses are this process's and this Generator's
        del state["_addressed_rng"], state["_rng_addresses"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._addressed_rng, self._rng_addresses = self.rng, generator_addresses(self.rng)

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel on copies, so the first tick does not."""
        state = tuple(a.copy() for a in self.kernel_state)
        rng = np.random.default_rng(0)
        sensor_readings(state, rng, np.zeros(N_SENSORS), self._out_sensor, self._out_value, self._out_lost)
        _sensor_readings_at(state, generator_addresses(rng), np.zeros(N_SENSORS),
                            self._out_sensor, self._out_value, self._out_lost)

    @property
    def passes_through(self) -> bool:
        """Ideal and noiseless: each tick's frames are the true positions, one per sensor in sensor order,
        none lost, and `readings` draws and counts nothing (a caller may read the positions itself)."""
        scalars = self._scalars
        return bool(scalars[S_IDEAL] != 0.0 and not scalars[S_NOISE] > 0.0)

    @property
    def frames_late(self) -> int:
        """Frames read one or more ticks after the tick they were due in."""
        return int(self._counts[C_FRAMES_LATE])

    @property
    def frames_lost(self) -> int:
        return int(self._counts[C_FRAMES_LOST])

    @property
    def ticks_without_frame(self) -> int:
        """(sensor, tick) pairs in which a sensor delivered nothing."""
        return int(self._counts[C_TICKS_WITHOUT])

    def readings(self, true_positions) -> list[tuple[int, float, bool]]:
        """The frames that reach the gateway in this tick: (sensor index, position m, lost), oldest
        first. `true_positions`: the plant's positions at this tick (3,), m."""
        x = np.ascontiguousarray(true_positions, dtype=np.float64)
        if x.shape != (N_SENSORS,):                                 # the kernel reads three, unchecked
            raise ValueError(f"true_positions: one per sensor (3,), got shape {x.shape}")
        scalars = self._scalars
        if scalars[S_IDEAL] != 0.0 and not scalars[S_NOISE] > 0.0:
            # the kernel's ideal path without noise, which draws nothing and counts nothing: each sensor
            # its true position, at once (a call into the kernel costs 8x this on the bench's 1 kHz path)
            x0, x1, x2 = x.tolist()
            return [(0, x0, False), (1, x1, False), (2, x2, False)]
        if self.rng is not self._addressed_rng:                     # (rebound: address the new one)
            self._addressed_rng, self._rng_addresses = self.rng, generator_addresses(self.rng)
        n = _sensor_readings_at(self.kernel_state, self._rng_addresses, x,
                                self._out_sensor, self._out_value, self._out_lost)
        if self._counts[C_OVERFLOW]:
            raise RuntimeError("sensor model: a frame queue overflowed (its capacity is a bug)")
        return list(zip(self._out_sensor[:n].tolist(), self._out_value[:n].tolist(), self._out_lost[:n].tolist()))

    def summary(self) -> dict:
        return {"frames_late": self.frames_late, "frames_lost": self.frames_lost,
                "ticks_without_frame": self.ticks_without_frame}


@njit(cache=True, nogil=True)
def sensor_readings(state, rng, true_positions, out_sensor, out_value, out_lost):
    """The frames that reach the gateway in this tick, written oldest first (by arrival, then sensor)
    into out_sensor / out_value / out_lost; returns how many. `true_positions`: the plant's positions
    at this tick (3,), m. `rng`: the model's Generator (SensorModel.rng), drawn as the module says."""
    scalars = state[K_SCALARS]
    noise_rms = scalars[S_NOISE]
    if scalars[S_IDEAL] != 0.0:
        if noise_rms > 0.0:
            noise = state[K_NEW_F][N_NOISE]
            for j in range(N_SENSORS):                      # one normal(0, noise_rms, 3) per tick
                noise[j] = rng.normal(0.0, noise_rms)
            for j in range(N_SENSORS):
                out_sensor[j] = j
                out_value[j] = true_positions[j] + noise[j]
                out_lost[j] = False
        else:
            for j in range(N_SENSORS):
                out_sensor[j] = j
                out_value[j] = true_positions[j]
                out_lost[j] = False
        return N_SENSORS
    counts = state[K_COUNTS]
    sf = state[K_SENSOR_F]
    si = state[K_SENSOR_I]
    q_arrival, q_value, q_due, q_lost = state[K_Q_ARRIVAL], state[K_Q_VALUE], state[K_Q_DUE], state[K_Q_LOST]
    new_f = state[K_NEW_F]
    new_sensor = state[K_NEW_SENSOR]
    out_arrival = state[K_OUT_ARRIVAL]
    capacity = q_arrival.shape[1]
    T = scalars[S_PERIOD]
    k = counts[C_TICK]
    t = k * T
    x_prev, y_prev, y = sf[F_X_PREV], sf[F_Y_PREV], sf[F_Y]
    if counts[C_STARTED] == 0:                              # at rest before the first tick
        for j in range(N_SENSORS):
            x_prev[j] = true_positions[j]
            y_prev[j] = true_positions[j]
        counts[C_STARTED] = 1
    if scalars[S_FILTER] != 0.0:
        a, b0, b1 = scalars[S_FILT_A], scalars[S_FILT_B0], scalars[S_FILT_B1]
        for j in range(N_SENSORS):
            y[j] = a * y_prev[j] + b0 * true_positions[j] + b1 * x_prev[j]
    else:
        for j in range(N_SENSORS):
            y[j] = true_positions[j]
    # samples taken since the previous tick, each sensor on its own clock
    n = 0
    for j in range(N_SENSORS):
        m = si[I_SAMPLE_INDEX, j]
        while True:
            s = sf[F_FIRST_SAMPLE, j] + m * sf[F_SAMPLE_PERIOD, j]
            if s > t + 1e-9 * T:
                break
            if n == new_sensor.shape[0]:                    # never, by the capacity chosen
                counts[C_OVERFLOW] += 1
                break
            frac = (t - s) / T                              # 0 .. 1: how far back from t
            new_sensor[n] = j
            new_f[N_TIME, n] = s
            new_f[N_VALUE, n] = y[j] - frac * (y[j] - y_prev[j])
            n += 1
            m += 1
        si[I_SAMPLE_INDEX, j] = m
    if n:
        # the draws, in numpy's order: every sample's noise, then their jitter, then their loss
        if noise_rms > 0.0:
            for q in range(n):
                new_f[N_NOISE, q] = rng.normal(0.0, noise_rms)
        jitter = scalars[S_JITTER]
        if jitter > 0.0:
            for q in range(n):
                new_f[N_JITTER, q] = rng.random() * jitter
        loss = scalars[S_LOSS]
        if loss > 0.0:
            for q in range(n):
                new_f[N_LOSS, q] = rng.random()
        latency = scalars[S_LATENCY]
        for q in range(n):
            j = new_sensor[q]
            s = new_f[N_TIME, q]
            value = new_f[N_VALUE, q]
            if noise_rms > 0.0:
                value += new_f[N_NOISE, q]
            arrival = s + latency + (new_f[N_JITTER, q] if jitter > 0.0 else 0.0)
            if arrival < sf[F_LAST_ARRIVAL, j]:
                arrival = sf[F_LAST_ARRIVAL, j]
            sf[F_LAST_ARRIVAL, j] = arrival
            length = si[I_LEN, j]
            if length >= capacity:
                counts[C_OVERFLOW] += 1
                continue
            slot = (si[I_HEAD, j] + length) % capacity
            q_arrival[j, slot] = arrival
            q_value[j, slot] = value
            q_lost[j, slot] = new_f[N_LOSS, q] < loss if loss > 0.0 else False
            q_due[j, slot] = math.ceil((s - 1e-9 * T) / T)  # the tick it would be read on at once
            si[I_LEN, j] = length + 1
    # the frames that have arrived, per sensor in order, then sorted by (arrival, sensor), stably
    out = 0
    limit = t + 1e-9 * T
    for j in range(N_SENSORS):
        got = 0
        head, length = si[I_HEAD, j], si[I_LEN, j]
        while length and q_arrival[j, head] <= limit:
            arrival = q_arrival[j, head]
            is_lost = q_lost[j, head]
            # insertion: after every frame whose (arrival, sensor) is not greater (stable)
            p = out
            while p > 0 and (out_arrival[p - 1] > arrival
                             or (out_arrival[p - 1] == arrival and out_sensor[p - 1] > j)):
                out_arrival[p] = out_arrival[p - 1]
                out_sensor[p] = out_sensor[p - 1]
                out_value[p] = out_value[p - 1]
                out_lost[p] = out_lost[p - 1]
                p -= 1
            out_arrival[p] = arrival
            out_sensor[p] = j
            out_value[p] = q_value[j, head]
            out_lost[p] = is_lost
            out += 1
            if is_lost:
                counts[C_FRAMES_LOST] += 1
            else:
                got += 1
                if q_due[j, head] < k:
                    counts[C_FRAMES_LATE] += 1
            head = (head + 1) % capacity
            length -= 1
        si[I_HEAD, j], si[I_LEN, j] = head, length
        if not got:
            counts[C_TICKS_WITHOUT] += 1
    for j in range(N_SENSORS):
        x_prev[j] = true_positions[j]
        y_prev[j] = y[j]
    counts[C_TICK] = k + 1
    return out


@njit(cache=True, nogil=True)
def _sensor_readings_at(state, rng_addresses, true_positions, out_sensor, out_value, out_lost):
    """sensor_readings with the Generator given by its bit generator's addresses (generator_addresses)."""
    rng = _generator_at(rng_addresses[0], rng_addresses[1], rng_addresses[2], rng_addresses[3],
                        rng_addresses[4], rng_addresses[5])
    return sensor_readings(state, rng, true_positions, out_sensor, out_value, out_lost)


def generator_addresses(rng: np.random.Generator) -> np.ndarray:
    """What numba's unboxing of a Generator reads from its bit generator, once: the addresses of its
    state, of its next_uint64 / next_uint32 / next_double functions and of the bitgen_t. Valid while
    `rng` lives (the SensorModel holds it)."""
    c = rng.bit_generator.ctypes

    def address(fn) -> int:
        return ctypes.cast(fn, ctypes.c_void_p).value
    return np.array([c.state_address, c.state.value, address(c.next_uint64), address(c.next_uint32),
                     address(c.next_double), c.bit_generator.value], dtype=np.int64)


_GENERATOR = types.NumPyRandomGeneratorType("generator")
_BIT_GENERATOR = types.NumPyRandomBitGeneratorType("bit_generator")


@intrinsic
def _generator_at(typingctx, state_address, state, next_uint64, next_uint32, next_double, bit_generator):
    """A Generator value built from those addresses, as numba's unboxing builds it (numba/core/boxing.py,
    unbox_numpy_random_generator) but with no Python object behind it (parent and meminfo NULL)."""
    sig = _GENERATOR(types.int64, types.int64, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        bitgen = cgutils.create_struct_proxy(_BIT_GENERATOR)(context, builder)
        bitgen.parent = cgutils.get_null_value(bitgen.parent.type)
        for name, value in zip(("state_address", "state", "fnptr_next_uint64", "fnptr_next_uint32",
                                "fnptr_next_double", "bit_generator"), args):
            setattr(bitgen, name, value)
        gen = cgutils.create_struct_proxy(_GENERATOR)(context, builder)
        gen.bit_generator = bitgen._getvalue()
        gen.meminfo = cgutils.get_null_value(gen.meminfo.type)
        gen.parent = cgutils.get_null_value(gen.parent.type)
        return gen._getvalue()
    return sig, codegen


def _three(values, name: str) -> list[float]:
    v = [float(a) for a in (values if isinstance(values, (list, tuple)) else [values] * 3)]
    if len(v) != N_SENSORS:
        raise BadValue(f"{name}: one value per sensor (boom, arm, bucket), got {values}")
    return v
