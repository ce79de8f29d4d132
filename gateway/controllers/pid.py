"""PID baseline: a discrete PID on the tracking error, derivative from the HOSM differentiator.

Per cylinder (boom, arm, bucket), every period T, with the tracking error e = y_ref - y (m):

    HOSM differentiator (gateway/controllers/hosm.py, the one FO-ASTSMC uses):   e_dot ~ z1
    control:        u   = kp e + kd e_dot + u_i
    integral:       u_i <- clip(u_i + T ki e, -integral_limit, +integral_limit)

The derivative is the HOSM estimate z1 of e' (no filtered difference): the same differentiator, with the
same kind of Lipschitz constant, as the sliding-mode laws, so every law sees the same quality of e'.

SIGN. e = y_ref - y > 0 means the cylinder lags its reference; a positive command extends it, so all
three gains are positive (negative feedback on this plant).

Anti-windup: the integral state u_i is the integral *term* (in command units), clamped to
+-integral_limit (at most 1, the command range): it cannot wind up beyond what the valve can use, and it
leaves the clamp as soon as the error changes sign.

Discrete order within one update: the differentiator takes e(t_k), its updated z1 (the estimate at
t_(k+1), as in FO-ASTSMC) is e_dot; the returned command uses the integral state *before* this period's
increment (explicit Euler, as FO-ASTSMC's u_int), then u_i advances.

The output is the feedback command only (normalised, not saturated here): the gateway adds the shared
velocity feedforward and saturates the sum to -1 .. 1. Pure math: no I/O, no clock.

Diagnostics: error_rate = z1 (m/s), error_accel = z2 (m/s^2); sliding and gain are NaN (no surface, fixed
gains).

Gains (gains/pid.toml; [common], overridden per joint by [boom], [arm], [bucket]):

    kp               proportional gain (command / m)
    ki               integral gain (command / (m s))
    kd               derivative gain (command s / m)
    integral_limit   clamp of |u_i| (command, in (0, 1])
    hosm_alpha0, hosm_alpha1, hosm_alpha2   differentiator gains (-), Levant's recursive (1.1, 1.5, 2)
    hosm_lipschitz   differentiator Lipschitz constant L, a bound on |e'''| (m/s^3)
"""

from __future__ import annotations

import numpy as np

from gateway.controllers.base import Controller, per_joint, register
from gateway.controllers import hosm

DEFAULTS = {
    "kp": None,
    "ki": 0.0,
    "kd": 0.0,
    "integral_limit": 1.0,
    **hosm.GAIN_DEFAULTS,
}

# Search space of the shared tuner (exhil/tune.py): "section.gain": (low, high, scale). Same convention and
# the same kind of ranges as the other laws: per-joint where the joints differ (kp, ki), common otherwise,
# the differentiator's L over the same range for every law.
SEARCH_SPACE = {
    "boom.kp": (1.0, 1000.0, "log"),                # command / m
    "arm.kp": (1.0, 1000.0, "log"),
    "bucket.kp": (1.0, 1000.0, "log"),
    "boom.ki": (30.0, 3.0e4, "log"),                # command / (m s)
    "arm.ki": (30.0, 3.0e4, "log"),
    "bucket.ki": (30.0, 3.0e4, "log"),
    "common.kd": (1.0e-4, 1.0, "log"),              # command s / m
    "common.hosm_lipschitz": (0.05, 50.0, "log"),   # m/s^3, the same range as FO-ASTSMC's
}
SEARCH_FIXED = {
    "common.integral_limit": 1.0,
    **hosm.SEARCH_FIXED,
}


@register("pid")
class Pid(Controller):
    """Discrete PID with a HOSM derivative and a clamped integral, three cylinders (module docstring)."""

    def __init__(self, gains: dict, period: float):
        super().__init__(gains, period)
        g = per_joint(gains, DEFAULTS)
        self.params = g
        if np.any(g["kp"] < 0) or np.any(g["ki"] < 0) or np.any(g["kd"] < 0):
            raise ValueError("kp, ki, kd must be >= 0 (positive error needs a positive command)")
        if np.any(g["integral_limit"] <= 0) or np.any(g["integral_limit"] > 1.0):
            raise ValueError("integral_limit must be in (0, 1]")
        self._diff = hosm.HosmDifferentiator.from_gains(g, period)
        f = lambda key: [float(v) for v in g[key]]  # noqa: E731
        self._kp = f("kp")
        self._kd = f("kd")
        self._ki_T = [self.period * v for v in f("ki")]
        self._ilim = f("integral_limit")
        self.integral = [0.0, 0.0, 0.0]
        self._out = np.zeros(3)
        self.diagnostics.clear(sliding=np.nan)

    def reset(self, error0) -> None:
        self._restart(error0)
        self.diagnostics.clear(sliding=np.nan)

    def update(self, error) -> np.ndarray:
        e = self._differentiate(error)
        diff = self._diff
        z1 = diff.z1
        integral, out = self.integral, self._out
        kp, kd, ki_T, ilim = self._kp, self._kd, self._ki_T, self._ilim
        for i in range(3):
            ei = e[i]
            ui = integral[i]
            out[i] = kp[i] * ei + kd[i] * z1[i] + ui
            ui += ki_T[i] * ei
            lim = ilim[i]
            integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
        self.diagnostics.show(z1, diff.z2)
        return out
