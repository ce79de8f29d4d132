"""AFSMC baseline: adaptive fuzzy sliding mode control, standard form: a sliding mode law whose switching
term is a fuzzy system of seven rules, its consequents adapted online. Equations, the reasoning behind
them, the sign convention and the gains: docs/controllers.md, "AFSMC"."""

from __future__ import annotations

import math

import numpy as np

from gateway.controllers.base import Controller, joint_array, per_joint, register
from gateway.controllers import hosm

RULES = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
CENTRES = (-1.0, -2.0 / 3.0, -1.0 / 3.0, 0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)

DEFAULTS = {
    "lambda": None,
    "s_scale": None,
    "membership_width": 1.0 / 3.0,
    "k_fuzzy": None,
    "gamma": None,
    "leakage": 0.0,
    "theta_max": 1.0,
    **hosm.GAIN_DEFAULTS,
}

# Search space of the shared tuner (exhil/studies/tune.py): "section.gain": (low, high, scale). Per joint: the
# switching gain and the adaptation rate (the joints' loads and flow gains differ); common: the surface,
# the normalisation, the leakage and the differentiator's L (the same L range as every other law).
SEARCH_SPACE = {
    "common.lambda": (2.0, 2000.0, "log"),          # 1/s
    "common.s_scale": (1.0, 1.0e4, "log"),          # m/s^2
    "common.leakage": (1.0e-3, 10.0, "log"),        # 1/s
    "boom.k_fuzzy": (1.0e-4, 1.0, "log"),           # command
    "arm.k_fuzzy": (1.0e-4, 1.0, "log"),
    "bucket.k_fuzzy": (1.0e-4, 1.0, "log"),
    "boom.gamma": (1.0e-3, 1.0e3, "log"),           # command / (m/s^2 s)
    "arm.gamma": (1.0e-3, 1.0e3, "log"),
    "bucket.gamma": (1.0e-3, 1.0e3, "log"),
    "common.hosm_lipschitz": (0.05, 50.0, "log"),   # m/s^3, the same range as FO-ASTSMC's
}
SEARCH_FIXED = {
    "common.membership_width": 1.0 / 3.0,
    "common.theta_max": 1.0,
    **hosm.SEARCH_FIXED,
}


def fuzzy_basis(x: float, width: float = 1.0 / 3.0) -> list[float]:
    """The seven normalised firing strengths xi_j(x), x the normalised s (clipped to [-1, 1])."""
    x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
    k = -0.5 / (width * width)
    mu = [math.exp(k * (x - cj) ** 2) for cj in CENTRES]
    total = sum(mu)
    return [m / total for m in mu]


@register("afsmc")
class Afsmc(Controller):
    """Adaptive fuzzy sliding mode control, three cylinders (docs/controllers.md)."""

    def __init__(self, gains: dict, period: float):
        super().__init__(gains, period)
        g = per_joint(gains, DEFAULTS)
        self.params = g
        for key in ("lambda", "s_scale", "membership_width", "k_fuzzy", "theta_max"):
            if np.any(g[key] <= 0):
                raise ValueError(f"{key} must be positive")
        for key in ("gamma", "leakage"):
            if np.any(g[key] < 0):
                raise ValueError(f"{key} must be >= 0")
        if np.any(g["theta_max"] < g["k_fuzzy"]):
            raise ValueError("theta_max must be >= k_fuzzy (the initial rule base must lie in the box)")
        self._diff = hosm.HosmDifferentiator.from_gains(g, period)
        f = lambda key: [float(v) for v in g[key]]  # noqa: E731
        T = self.period
        lam = f("lambda")
        self._l1 = [2.0 * v for v in lam]
        self._l0 = [v * v for v in lam]
        self._inv_scale = [1.0 / v for v in f("s_scale")]
        self._kexp = [-0.5 / (w * w) for w in f("membership_width")]
        h = CENTRES[1] - CENTRES[0]
        self._kh2 = [k * h * h for k in self._kexp]
        self._k2h = [2.0 * k * h for k in self._kexp]
        self._q = [math.exp(2.0 * k * h * h) for k in self._kexp]
        self._gamma_T = [T * v for v in f("gamma")]
        self._leak_T = [T * v for v in f("leakage")]
        self._keep = [1.0 - v for v in self._leak_T]
        self._tmax = f("theta_max")
        # per-joint constants of the update loop, one tuple per joint (fewer attribute look-ups)
        self._consts = list(zip(self._l1, self._l0, self._inv_scale, self._kexp, self._kh2, self._k2h,
                                self._q, self._gamma_T, self._keep, self._leak_T, self._tmax))
        self.theta0 = np.array([[k * cj for cj in CENTRES] for k in f("k_fuzzy")])   # (3, 7)
        self._th = [list(row) for row in self.theta0]        # working copy, plain floats
        self._th0 = [list(row) for row in self.theta0]
        self._s = [0.0, 0.0, 0.0]
        self._gain = [0.0, 0.0, 0.0]
        self._out = np.zeros(3)
        self._reset_state()

    @property
    def theta(self) -> np.ndarray:
        """The rule consequents now, a (3, 7) copy: rows boom/arm/bucket, columns NB .. PB (command)."""
        return np.array(self._th)

    def _reset_state(self) -> None:
        self._th = [list(row) for row in self.theta0]
        self.diagnostics.clear(gain=self.theta0[:, -1])

    def reset(self, error0) -> None:
        e0 = joint_array(error0)
        self._diff.reset(e0)
        self._out[:] = 0.0
        self._reset_state()

    def update(self, error) -> np.ndarray:
        e = self._differentiate(error)
        diff = self._diff
        z1, z2 = diff.z1, diff.z2
        out, s_out, gain = self._out, self._s, self._gain
        exp = math.exp
        ths, th0s = self._th, self._th0
        for i, (l1, l0, inv_scale, k, kh2, k2h, q, gamma_T, a, b, lim) in enumerate(self._consts):
            s = z2[i] + l1 * z1[i] + l0 * e[i]
            x = s * inv_scale
            x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            # Gaussian memberships on the equally spaced centres c_j = -1 + j h (h = 1/3), by the exact
            # recurrence mu_(j+1) = mu_j r q^j, r = exp(k h (h - 2 (x + 1))), q = exp(2 k h^2):
            # two exp() per joint instead of seven
            x1 = x + 1.0
            m0 = exp(k * x1 * x1)
            r = exp(kh2 - k2h * x1)
            m1 = m0 * r
            r *= q
            m2 = m1 * r
            r *= q
            m3 = m2 * r
            r *= q
            m4 = m3 * r
            r *= q
            m5 = m4 * r
            r *= q
            m6 = m5 * r
            inv = 1.0 / (m0 + m1 + m2 + m3 + m4 + m5 + m6)
            th = ths[i]
            th0 = th0s[i]
            t0, t1, t2, t3, t4, t5, t6 = th
            out[i] = (t0 * m0 + t1 * m1 + t2 * m2 + t3 * m3 + t4 * m4 + t5 * m5 + t6 * m6) * inv
            # theta <- clip(theta + T (gamma s xi - leakage (theta - theta0)), -theta_max, theta_max)
            g = gamma_T * s * inv
            nlim = -lim
            t0 = a * t0 + b * th0[0] + g * m0
            t1 = a * t1 + b * th0[1] + g * m1
            t2 = a * t2 + b * th0[2] + g * m2
            t3 = a * t3 + b * th0[3] + g * m3
            t4 = a * t4 + b * th0[4] + g * m4
            t5 = a * t5 + b * th0[5] + g * m5
            t6 = a * t6 + b * th0[6] + g * m6
            th[0] = lim if t0 > lim else (nlim if t0 < nlim else t0)
            th[1] = lim if t1 > lim else (nlim if t1 < nlim else t1)
            th[2] = lim if t2 > lim else (nlim if t2 < nlim else t2)
            th[3] = lim if t3 > lim else (nlim if t3 < nlim else t3)
            th[4] = lim if t4 > lim else (nlim if t4 < nlim else t4)
            th[5] = lim if t5 > lim else (nlim if t5 < nlim else t5)
            th[6] = lim if t6 > lim else (nlim if t6 < nlim else t6)
            s_out[i] = s
            gain[i] = 0.5 * (th[6] - th[0])
        self.diagnostics.show(z1, z2, s_out, gain)
        return out
