"""Shared velocity feedforward and the valve output stage. Pure math, no I/O.

Every controller gets the same feedforward (or none, `mode = "none"`), so comparisons stay fair: the
feedforward turns the reference cylinder velocity into the valve command that would give it in steady
state, through the static flow equations of a critical-centre valve on an asymmetric cylinder at the
nominal supply pressure (no load force assumed: the gateway has no pressure sensors):

    extending:  v = Kv u sqrt((A1 Ps - A2 Pt) / (A1^3 + A2^3))
    retracting: v = Kv u sqrt((A2 Ps - A1 Pt) / (A1^3 + A2^3))

(from Q_in = Kv u sqrt(dp_in), Q_out = Kv u sqrt(dp_out), A1 p1 - A2 p2 = 0). The feedback controller
corrects what the load, friction and the supply sag change.

The rules are the numba kernels `feedforward_command` and `output_stage_apply` (issue 24), over each part's
`kernel_state`: the feedforward's (f8[3, 3]: the command per m/s extending, retracting, and [FF_ON, 0]
1.0 with mode "velocity", 0.0 with "none"), the output stage's (f8[4, 3]: deadband, eps, limit, sign). The
drive's kernels (gateway/drive.py) run the same rules (`feedforward_rows`, `output_stage_rows`) on a copy of
these constants in the drive chain's state; the Python methods keep their APIs.
"""

from __future__ import annotations

import math

import numpy as np

from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from exhil_lib.machine import JOINTS, Machine

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

FF_EXTEND, FF_RETRACT, FF_ON = 0, 1, 2          # rows of the feedforward's array (FF_ON: [2, 0])
OS_DEADBAND, OS_EPS, OS_LIMIT, OS_SIGN = 0, 1, 2, 3   # rows of the output stage's array


@njit(cache=True, nogil=True, inline="always")
def feedforward_rows(g, row, velocity, out) -> None:
    """Reference cylinder velocities (3,), m/s -> feedforward commands (3,), normalised, into out; the
    gains in rows row + FF_* of g."""
    if g[row + FF_ON, 0] == 0.0:
        for i in range(3):
            out[i] = 0.0
        return
    for i in range(3):
        v = velocity[i]
        out[i] = v * (g[row + FF_EXTEND, i] if v >= 0.0 else g[row + FF_RETRACT, i])


@njit(cache=True, nogil=True)
def feedforward_command(state, velocity, out) -> None:
    """VelocityFeedforward's kernel: feedforward_rows on its own array."""
    feedforward_rows(state[0], 0, velocity, out)


@njit(cache=True, nogil=True, inline="always")
def output_stage_rows(p, row, feedforward, feedback, out) -> None:
    """feedforward + feedback (3,) -> valve commands (3,), into out: clamped to +-1, the deadband
    compensated, limited, the wiring sign; a NaN is left for the supervisor to see. The constants in
    rows row + OS_* of p."""
    for i in range(3):
        u = feedforward[i] + feedback[i]
        if u != u:                      # NaN: leave it for the supervisor to see
            out[i] = u
            continue
        u = 1.0 if u > 1.0 else (-1.0 if u < -1.0 else u)
        d = p[row + OS_DEADBAND, i]
        if d > 0.0:
            u = (1.0 - d) * u + d * math.tanh(u / p[row + OS_EPS, i])
        lim = p[row + OS_LIMIT, i]
        u = lim if u > lim else (-lim if u < -lim else u)
        out[i] = p[row + OS_SIGN, i] * u


@njit(cache=True, nogil=True)
def output_stage_apply(state, feedforward, feedback, out) -> None:
    """ValveOutputStage's kernel: output_stage_rows on its own array."""
    output_stage_rows(state[0], 0, feedforward, feedback, out)


def _floats3(x) -> np.ndarray:
    return x if x.__class__ is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous \
        else np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(3))


class VelocityFeedforward:
    def __init__(self, machine: Machine, mode: str = "velocity", scale: float = 1.0):
        if mode not in ("velocity", "none"):
            raise ValueError(f"feedforward mode {mode!r}: use 'velocity' or 'none'")
        self.mode = mode
        self.scale = scale
        kv = machine.valves.flow_coefficient
        ps = machine.supply.relief_pressure
        pt = machine.supply.tank_pressure
        ext, ret = [], []
        for j in JOINTS:
            c = machine.cylinders[j]
            a1, a2 = c.cap_area, c.rod_area
            denom = a1**3 + a2**3
            ext.append(kv * math.sqrt((a1 * ps - a2 * pt) / denom))   # m/s per unit command
            ret.append(kv * math.sqrt((a2 * ps - a1 * pt) / denom))
        self.extend_gain = np.array(ext)
        self.retract_gain = np.array(ret)

        g = np.zeros((3, 3))
        g[FF_EXTEND] = [self.scale / x for x in ext]
        g[FF_RETRACT] = [self.scale / x for x in ret]
        g[FF_ON, 0] = 1.0 if mode == "velocity" else 0.0
        self.kernel_state = (g,)
        self._out = np.zeros(3)
        feedforward_command(self.kernel_state, np.zeros(3), self._out)     # warm: load or compile it now

    def command(self, velocity) -> list[float]:
        """Reference cylinder velocities (3,), m/s -> feedforward commands (3,), normalised."""
        feedforward_command(self.kernel_state, _floats3(velocity), self._out)
        return self._out.tolist()


class ValveOutputStage:
    """Deadband compensation, limits and wiring sign of the valve commands (from the profile).

    The compensation is a smooth inverse of the valve's dead zone dz(u) = sign(u) max(|u| - d, 0)/(1 - d):
    u_out = (1 - d) u + d tanh(u / eps), which is exact once |u| >> eps and has no jump at zero (a hard
    inverse would toggle by +-d around zero and chatter the spool).
    """

    def __init__(self, valves: dict, eps_fraction: float = 0.25):
        self.deadband = [float(valves[j].deadband) for j in JOINTS]
        self.limit = [float(valves[j].limit) for j in JOINTS]
        self.sign = [float(valves[j].sign) for j in JOINTS]
        self.eps = [max(d * eps_fraction, 1e-9) for d in self.deadband]
        p = np.zeros((4, 3))
        p[OS_DEADBAND], p[OS_EPS], p[OS_LIMIT], p[OS_SIGN] = self.deadband, self.eps, self.limit, self.sign
        self.kernel_state = (p,)
        self._out = np.zeros(3)
        output_stage_apply(self.kernel_state, np.zeros(3), np.zeros(3), self._out)   # warm: load or compile it

    def apply(self, feedforward, feedback) -> np.ndarray:
        """feedforward + feedback (3,) -> valve commands (3,). Returns the same array every call."""
        output_stage_apply(self.kernel_state, _floats3(feedforward), _floats3(feedback), self._out)
        return self._out
