"""TSMC baseline: nonsingular terminal sliding mode control (Feng, Yu, Man, Automatica 2002), standard
form, on sigma = e' + c e with a boundary layer and an integral term. Equations, why this surface, the
reaching law and the gains: docs/controllers.md, "TSMC".

kernel_state = (z, hosm gains, steps) of the differentiator (hosm.py), then p (N_PARAMS, 3) the per-joint
constants (P_* rows), integral (3,), out (3,), diag (4, 3) the diagnostics' rows (e', e'', s, gain: NaN,
TSMC has a fixed gain)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway.controllers.base import Controller, ControllerDiagnostics, error_array, joint_array, per_joint, register
from gateway.controllers import hosm
from gateway.controllers.hosm import hosm_restart, hosm_step

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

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
        # per-joint constants of the compiled update, one row each (P_* below)
        p = np.empty((N_PARAMS, 3))
        for row, values in ((P_C, self._c), (P_INV_BETA, self._inv_beta), (P_R, self._r), (P_R_EQ, self._r_eq),
                            (P_A_EQ, self._a_eq), (P_B_EQ, self._b_eq), (P_K, self._k),
                            (P_INV_PHI, self._inv_phi), (P_KINT_T, self._kint_T), (P_ILIM, self._ilim)):
            p[row] = values
        self._p = p
        self._integral = np.zeros(3)
        self._out = np.zeros(3)
        self._diag = np.full((4, 3), np.nan)
        self.diagnostics = ControllerDiagnostics(*self._diag)
        self.kernel_state = (*self._diff.kernel_state, p, self._integral, self._out, self._diag)
        tsmc_reset(self.kernel_state, np.zeros(3))
        self._warm_kernels()

    integral = property(lambda self: self._integral.tolist(),
                        lambda self, v: self._integral.__setitem__(slice(None), v))

    def reset(self, error0) -> None:
        tsmc_reset(self.kernel_state, error_array(joint_array(error0)))

    def update(self, error) -> np.ndarray:
        tsmc_update(self.kernel_state, error_array(error), self._out)
        return self._out


# rows of the per-joint constants
P_C, P_INV_BETA, P_R, P_R_EQ, P_A_EQ, P_B_EQ, P_K, P_INV_PHI, P_KINT_T, P_ILIM = range(10)
N_PARAMS = 10


@njit(cache=True, nogil=True)
def tsmc_update(state, e, out):
    """One period: the differentiator advanced on e (e' = z1, e'' = z2), then sigma = e' + c e,
    s = sigma + |sigma'|^(p/q) sgn(sigma') / beta, u = u_eq + k sat(s / phi) + u_int with
    u_eq = A |sigma'|^(2-p/q) sgn(sigma') + B e'' (docs/controllers.md), u_int advanced after."""
    z, hosm_gains, steps, p, integral, _, diag = state
    hosm_step(z, hosm_gains, steps, e)
    for i in range(3):
        d1 = z[1, i]
        d2 = z[2, i]
        c = p[P_C, i]
        sigma = d1 + c * e[i]
        sd = d2 + c * d1
        a = abs(sd)
        s = sigma + p[P_INV_BETA, i] * math.copysign(a ** p[P_R, i], sd)
        u_eq = p[P_A_EQ, i] * math.copysign(a ** p[P_R_EQ, i], sd) + p[P_B_EQ, i] * d2
        x = s * p[P_INV_PHI, i]
        sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        ui = integral[i]
        out[i] = u_eq + p[P_K, i] * sat + ui
        ui += p[P_KINT_T, i] * sat
        lim = p[P_ILIM, i]
        integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
        diag[0, i], diag[1, i], diag[2, i] = d1, d2, s


@njit(cache=True, nogil=True)
def tsmc_reset(state, e0):
    """Start from the error e0: the differentiator at e0, the integral and the output zero; diagnostics:
    no rate, no acceleration, s = 0 (gain NaN)."""
    z, _, _, _, integral, out, diag = state
    hosm_restart(z, e0)
    for i in range(3):
        integral[i] = 0.0
        out[i] = 0.0
        diag[0, i], diag[1, i], diag[2, i], diag[3, i] = 0.0, 0.0, 0.0, np.nan


# the contract of base.py: the compiled rules, which the drive may call on kernel_state itself
Tsmc.kernel_update = staticmethod(tsmc_update)
Tsmc.kernel_reset = staticmethod(tsmc_reset)
