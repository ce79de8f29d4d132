"""PID baseline: a discrete PID on the tracking error, its derivative from the HOSM differentiator, its
integral clamped to the command range. Equations and gains: docs/controllers.md, "PID"."""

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

# Search space of the shared tuner (exhil/studies/tune.py): "section.gain": (low, high, scale). Same convention and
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
    """Discrete PID with a HOSM derivative and a clamped integral, three cylinders (docs/controllers.md)."""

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
