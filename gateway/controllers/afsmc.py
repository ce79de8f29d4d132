"""AFSMC baseline: adaptive fuzzy sliding mode control, standard form: a sliding mode law whose switching
term is a fuzzy system of seven rules, its consequents adapted online. Equations, the reasoning behind
them, the sign convention and the gains: docs/controllers.md, "AFSMC".

kernel_state = (z, hosm gains, steps) of the differentiator (hosm.py), then p (N_PARAMS, 3) the per-joint
constants (P_* rows), theta (3, 7) the rule consequents now, theta0 (3, 7) their start, out (3,), diag
(4, 3) the diagnostics' rows (e', e'', s, the switching gain (theta_PB - theta_NB) / 2)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway.controllers.base import Controller, ControllerDiagnostics, error_array, joint_array, per_joint, register
from gateway.controllers import hosm
from gateway.controllers.hosm import hosm_restart, hosm_step

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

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
        # per-joint constants of the compiled update, one row each (P_* below)
        p = np.empty((N_PARAMS, 3))
        for row, values in ((P_L1, self._l1), (P_L0, self._l0), (P_INV_SCALE, self._inv_scale), (P_KEXP, self._kexp),
                            (P_KH2, self._kh2), (P_K2H, self._k2h), (P_Q, self._q), (P_GAMMA_T, self._gamma_T),
                            (P_KEEP, self._keep), (P_LEAK_T, self._leak_T), (P_TMAX, self._tmax)):
            p[row] = values
        self._p = p
        self.theta0 = np.array([[k * cj for cj in CENTRES] for k in f("k_fuzzy")])   # (3, 7)
        self._theta = self.theta0.copy()
        self._out = np.zeros(3)
        self._diag = np.full((4, 3), np.nan)
        self.diagnostics = ControllerDiagnostics(*self._diag)
        self.kernel_state = (*self._diff.kernel_state, p, self._theta, self.theta0, self._out, self._diag)
        afsmc_reset(self.kernel_state, np.zeros(3))
        self._warm_kernels()

    @property
    def theta(self) -> np.ndarray:
        """The rule consequents now, a (3, 7) copy: rows boom/arm/bucket, columns NB .. PB (command)."""
        return self._theta.copy()

    # the rule consequents as plain lists (rows), written into the state by assignment
    _th = property(lambda self: self._theta.tolist(), lambda self, v: self._theta.__setitem__(slice(None), v))

    def reset(self, error0) -> None:
        afsmc_reset(self.kernel_state, error_array(joint_array(error0)))

    def update(self, error) -> np.ndarray:
        afsmc_update(self.kernel_state, error_array(error), self._out)
        return self._out


# rows of the per-joint constants
P_L1, P_L0, P_INV_SCALE, P_KEXP, P_KH2, P_K2H, P_Q, P_GAMMA_T, P_KEEP, P_LEAK_T, P_TMAX = range(11)
N_PARAMS = 11


@njit(cache=True, nogil=True)
def afsmc_update(state, e, out):
    """One period: the differentiator advanced on e, s = e'' + 2 lambda e' + lambda^2 e, u = theta . xi(s /
    s_scale) (the seven normalised Gaussian memberships), then the adaptation
    theta <- clip(theta + T (gamma s xi - leakage (theta - theta0)), -theta_max, theta_max)."""
    z, hosm_gains, steps, p, theta, theta0, _, diag = state
    hosm_step(z, hosm_gains, steps, e)
    for i in range(3):
        z1 = z[1, i]
        z2 = z[2, i]
        s = z2 + p[P_L1, i] * z1 + p[P_L0, i] * e[i]
        x = s * p[P_INV_SCALE, i]
        x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        # Gaussian memberships on the equally spaced centres c_j = -1 + j h (h = 1/3), by the exact
        # recurrence mu_(j+1) = mu_j r q^j, r = exp(k h (h - 2 (x + 1))), q = exp(2 k h^2):
        # two exp() per joint instead of seven
        k = p[P_KEXP, i]
        q = p[P_Q, i]
        x1 = x + 1.0
        m0 = math.exp(k * x1 * x1)
        r = math.exp(p[P_KH2, i] - p[P_K2H, i] * x1)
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
        t0, t1, t2, t3, t4, t5, t6 = theta[i, 0], theta[i, 1], theta[i, 2], theta[i, 3], theta[i, 4], theta[i, 5], theta[i, 6]
        out[i] = (t0 * m0 + t1 * m1 + t2 * m2 + t3 * m3 + t4 * m4 + t5 * m5 + t6 * m6) * inv
        # theta <- clip(theta + T (gamma s xi - leakage (theta - theta0)), -theta_max, theta_max)
        g = p[P_GAMMA_T, i] * s * inv
        a = p[P_KEEP, i]
        b = p[P_LEAK_T, i]
        lim = p[P_TMAX, i]
        t0 = a * t0 + b * theta0[i, 0] + g * m0
        t1 = a * t1 + b * theta0[i, 1] + g * m1
        t2 = a * t2 + b * theta0[i, 2] + g * m2
        t3 = a * t3 + b * theta0[i, 3] + g * m3
        t4 = a * t4 + b * theta0[i, 4] + g * m4
        t5 = a * t5 + b * theta0[i, 5] + g * m5
        t6 = a * t6 + b * theta0[i, 6] + g * m6
        theta[i, 0] = _clip(t0, lim)
        theta[i, 1] = _clip(t1, lim)
        theta[i, 2] = _clip(t2, lim)
        theta[i, 3] = _clip(t3, lim)
        theta[i, 4] = _clip(t4, lim)
        theta[i, 5] = _clip(t5, lim)
        theta[i, 6] = _clip(t6, lim)
        diag[0, i], diag[1, i], diag[2, i] = z1, z2, s
        diag[3, i] = 0.5 * (theta[i, 6] - theta[i, 0])


@njit(cache=True, nogil=True, inline="always")
def _clip(t, lim):
    return lim if t > lim else (-lim if t < -lim else t)


@njit(cache=True, nogil=True)
def afsmc_reset(state, e0):
    """Start from the error e0: the differentiator at e0, theta = theta0, the output zero; diagnostics:
    no rate, no acceleration, s = 0, the switching gain of theta0."""
    z, _, _, _, theta, theta0, out, diag = state
    hosm_restart(z, e0)
    for i in range(3):
        for j in range(theta.shape[1]):
            theta[i, j] = theta0[i, j]
        out[i] = 0.0
        diag[0, i], diag[1, i], diag[2, i], diag[3, i] = 0.0, 0.0, 0.0, theta0[i, -1]


# the contract of base.py: the compiled rules, which the drive may call on kernel_state itself
Afsmc.kernel_update = staticmethod(afsmc_update)
Afsmc.kernel_reset = staticmethod(afsmc_reset)
