"""TSMC baseline: nonsingular terminal sliding mode control (Feng, Yu, Man, Automatica 2002), standard
form, on sigma = e' + c e with a boundary layer and an integral term. Equations, why this surface, the
reaching law and the gains: docs/controllers.md, "TSMC"."""

from __future__ import annotations

import math

import numpy as np

from gateway.controllers.base import Controller, per_joint, register
from gateway.controllers import hosm

DEFAULTS = {
    "c": None,
    "beta": None,
    "p": 5,
    "q": 3,
    "g_hat": None,
    "k_switch": None,
    "phi": None,
    "k_int": 0.0,
    "integral_limit": 1.0,
    **hosm.GAIN_DEFAULTS,
}

# Search space of the shared tuner (exhil/studies/tune.py): "section.gain": (low, high, scale). Per joint: the
# switching and integral gains (the joints' loads and flow gains differ); common: the surface, the
# boundary layer, the nominal gain and the differentiator's L (the same L range as every other law).
SEARCH_SPACE = {
    "common.c": (1.0, 1000.0, "log"),               # 1/s
    "common.beta": (10.0, 1.0e5, "log"),            # (m/s^2)^(p/q) / (m/s)
    "common.g_hat": (1.0e3, 1.0e7, "log"),          # m/s^3 per unit command
    "common.phi": (0.01, 10.0, "log"),              # m/s
    "boom.k_switch": (1.0e-3, 1.0, "log"),          # command
    "arm.k_switch": (1.0e-3, 1.0, "log"),
    "bucket.k_switch": (1.0e-3, 1.0, "log"),
    "boom.k_int": (0.1, 1000.0, "log"),             # command / s
    "arm.k_int": (0.1, 1000.0, "log"),
    "bucket.k_int": (0.1, 1000.0, "log"),
    "common.hosm_lipschitz": (0.05, 50.0, "log"),   # m/s^3, the same range as FO-ASTSMC's
}
SEARCH_FIXED = {
    "common.p": 5,
    "common.q": 3,
    "common.integral_limit": 1.0,
    **hosm.SEARCH_FIXED,
}


def ntsm_surface(sigma: float, sigma_dot: float, beta: float, p: float = 5.0, q: float = 3.0) -> float:
    """s = sigma + (1/beta) |sigma'|^(p/q) sgn(sigma') (the surface alone, for tests and plots)."""
    return sigma + math.copysign(abs(sigma_dot) ** (p / q), sigma_dot) / beta


@register("tsmc")
class Tsmc(Controller):
    """Nonsingular terminal sliding mode control, three cylinders (docs/controllers.md)."""

    def __init__(self, gains: dict, period: float):
        super().__init__(gains, period)
        g = per_joint(gains, DEFAULTS)
        self.params = g
        for key in ("c", "beta", "g_hat", "k_switch", "phi"):
            if np.any(g[key] <= 0):
                raise ValueError(f"{key} must be positive")
        if np.any(g["k_int"] < 0):
            raise ValueError("k_int must be >= 0")
        if np.any(g["integral_limit"] <= 0) or np.any(g["integral_limit"] > 1.0):
            raise ValueError("integral_limit must be in (0, 1]")
        for pv, qv in zip(g["p"], g["q"]):
            if pv != int(pv) or qv != int(qv) or int(pv) % 2 == 0 or int(qv) % 2 == 0 or qv < 1:
                raise ValueError(f"p and q must be odd positive integers, got p={pv}, q={qv}")
            if not 1.0 < pv / qv < 2.0:
                raise ValueError(f"need 1 < p/q < 2, got p/q = {pv / qv}")
        self._diff = hosm.HosmDifferentiator.from_gains(g, period)
        f = lambda key: [float(v) for v in g[key]]  # noqa: E731
        T = self.period
        r = [pv / qv for pv, qv in zip(f("p"), f("q"))]
        self._r = r                                                   # p/q
        self._r_eq = [2.0 - x for x in r]                             # 2 - p/q
        self._c = f("c")
        self._inv_beta = [1.0 / v for v in f("beta")]
        # u_eq = A |sigma'|^(2-p/q) sgn(sigma') + B e_ddot
        self._a_eq = [b * (1.0 / x) / gh for b, x, gh in zip(f("beta"), r, f("g_hat"))]
        self._b_eq = [cv / gh for cv, gh in zip(self._c, f("g_hat"))]
        self._k = f("k_switch")
        self._inv_phi = [1.0 / v for v in f("phi")]
        self._kint_T = [T * v for v in f("k_int")]
        self._ilim = f("integral_limit")
        # per-joint constants of the update loop, one tuple per joint (fewer attribute look-ups)
        self._consts = list(zip(self._c, self._inv_beta, self._r, self._r_eq, self._a_eq, self._b_eq,
                                self._k, self._inv_phi, self._kint_T, self._ilim))
        self.integral = [0.0, 0.0, 0.0]
        self._s = [0.0, 0.0, 0.0]
        self._out = np.zeros(3)
        self.diagnostics.clear()

    def reset(self, error0) -> None:
        self._restart(error0)
        self.diagnostics.clear()

    def update(self, error) -> np.ndarray:
        e = self._differentiate(error)
        diff = self._diff
        z1, z2 = diff.z1, diff.z2
        integral, s_out, out = self.integral, self._s, self._out
        copysign = math.copysign
        for i, (c, inv_beta, r, r_eq, a_eq, b_eq, k, inv_phi, kint_T, lim) in enumerate(self._consts):
            d1 = z1[i]
            d2 = z2[i]
            sigma = d1 + c * e[i]
            sd = d2 + c * d1
            a = abs(sd)
            s = sigma + inv_beta * copysign(a ** r, sd)
            u_eq = a_eq * copysign(a ** r_eq, sd) + b_eq * d2
            x = s * inv_phi
            sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            ui = integral[i]
            out[i] = u_eq + k * sat + ui
            ui += kint_T * sat
            integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
            s_out[i] = s
        self.diagnostics.show(z1, z2, s_out)
        return out
