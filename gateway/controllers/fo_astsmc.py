"""FO-ASTSMC: fractional-order adaptive super-twisting sliding mode control (Zhou et al. 2025, Sec. 3.2),
one numba-compiled update for the three joints (the differentiator, the fractional derivative and the
law: `fo_astsmc_update`), equal bit for bit to the Python loop. Equations (15-19), the sign convention,
the boundary-layer option and the gains: docs/controllers.md, "FO-ASTSMC".

kernel_state = (z, hosm gains, steps) of the differentiator (hosm.py), (buf, weights, index, value) of
the fractional derivative (fractional.py), then p (N_PARAMS, 3) the per-joint constants (P_* rows), k
(3,) the adaptive gain, integral (3,) u_int, out (3,) the command, diag (4, 3) the diagnostics' rows
(e', e'', s, k)."""

from __future__ import annotations

import math

import numpy as np

from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway.controllers.base import Controller, ControllerDiagnostics, error_array, joint_array, per_joint, register
from gateway.controllers.fractional import FractionalDerivative, fractional_push, fractional_restart
from gateway.controllers import hosm
from gateway.controllers.hosm import hosm_restart, hosm_step

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

DEFAULTS = {
    "alpha": 0.9,
    "memory": 1000,
    "lambda0": None,
    "lambda1": None,
    "k_min": None,
    "k_max": None,
    "gamma": None,
    "sigma": None,
    "h": None,
    "k_int": None,
    "integral_limit": 1.0,
    **hosm.GAIN_DEFAULTS,
    "linear_boundary_layer": 0,
}


# The tuner's search space (exhil/studies/tune.py documents the convention): 10 parameters, the paper's law
# (alpha fixed at the paper's 0.9; sigma and k_min fixed, so that gamma sets the scale of the adapted
# k ~ k_min + gamma |s| / sigma and k_max caps it). Bounds in SI units, wide around the scales that
# the S1 sweeps found (docs/tuning.md): the super-twisting gains are 2-4 decades below the paper's
# printed numbers, as the plant's control gain is large (paper-notes Sec. 8).
SEARCH_SPACE = {
    "common.lambda0": (1.0, 1000.0, "log"),         # 1/s^(2-alpha)
    "common.lambda1": (1.0, 1000.0, "log"),         # 1/s
    "common.memory": (50, 3000, "logint"),          # samples: the effective position stiffness; below
                                                    #   ~50 D^alpha degenerates into a plain P term
    "common.hosm_lipschitz": (0.05, 50.0, "log"),   # m/s^3
    "common.k_max": (1e-4, 0.03, "log"),            # command / sqrt(m/s^2) (k_min = 1e-4 fixed)
    "common.gamma": (1e-4, 1.0, "log"),             # command s / (m/s^2)^(3/2)
    "common.h": (0.01, 2.0, "log"),                 # m/s^2
    "boom.k_int": (1e-3, 3.0, "log"),               # command / s
    "arm.k_int": (1e-3, 3.0, "log"),
    "bucket.k_int": (1e-3, 3.0, "log"),
}
# The start: the paper's surface (lambda0 22, lambda1 15), N = 1000 (paper-notes Sec. 7), and the scales
# of the first hand sweeps on S1 (docs/tuning.md).
SEARCH_START = {
    "common.lambda0": 22.0, "common.lambda1": 15.0, "common.memory": 1000, "common.hosm_lipschitz": 2.0,
    "common.k_max": 0.003, "common.gamma": 0.01, "common.h": 0.1,
    "boom.k_int": 0.1, "arm.k_int": 0.1, "bucket.k_int": 0.1,
}
SEARCH_FIXED = {
    "common.alpha": 0.9,
    "common.k_min": 1e-4,
    "common.sigma": 1.0,
    "common.integral_limit": 1.0,
    **hosm.SEARCH_FIXED,
    "common.linear_boundary_layer": 0,
}


@register("fo-astsmc")
class FoAstsmc(Controller):
    """Fractional-order adaptive super-twisting SMC, three cylinders (docs/controllers.md)."""

    def __init__(self, gains: dict, period: float):
        super().__init__(gains, period)
        g = per_joint(gains, DEFAULTS)
        self.params = g
        mem = g["memory"]
        if np.any(mem != mem[0]) or mem[0] < 1 or mem[0] != int(mem[0]):
            raise ValueError(f"memory must be one positive integer for all joints, got {mem}")
        if np.any(g["k_min"] <= 0) or np.any(g["k_max"] < g["k_min"]):
            raise ValueError("need 0 < k_min <= k_max")
        for key in ("lambda0", "lambda1", "gamma", "h", "k_int"):
            if np.any(g[key] <= 0):
                raise ValueError(f"{key} must be positive")
        if np.any(g["sigma"] < 0):
            raise ValueError("sigma must be >= 0")
        if np.any(g["integral_limit"] <= 0) or np.any(g["integral_limit"] > 1.0):
            raise ValueError("integral_limit must be in (0, 1]")
        self._diff = hosm.HosmDifferentiator.from_gains(g, period)
        self._frac = FractionalDerivative(g["alpha"], int(mem[0]), period)
        # per-joint constants, one row each (P_* below), for the compiled step
        T = self.period
        f = lambda key: np.asarray(g[key], dtype=float)  # noqa: E731
        h = f("h")
        p = np.empty((N_PARAMS, 3))
        p[P_LAMBDA0], p[P_LAMBDA1], p[P_K_MIN], p[P_K_MAX] = f("lambda0"), f("lambda1"), f("k_min"), f("k_max")
        p[P_GAMMA_T], p[P_SIGMA_T], p[P_H] = [T * v for v in g["gamma"]], [T * v for v in g["sigma"]], h
        p[P_GAMMA_H_T] = [T * a * b for a, b in zip(g["gamma"], g["h"])]
        p[P_KINT_T], p[P_ILIM] = [T * v for v in g["k_int"]], f("integral_limit")
        p[P_LINEAR] = [1.0 if v else 0.0 for v in g["linear_boundary_layer"]]
        p[P_INV_SQRT_H], p[P_INV_H] = [1.0 / math.sqrt(v) for v in h], [1.0 / v for v in h]
        self._p = p
        # state: the adaptive gain k, the integral u_int, the output; the diagnostics' four arrays are
        # the rows of one, which the compiled step writes
        self._k = p[P_K_MIN].copy()
        self._integral = np.zeros(3)
        self._out = np.zeros(3)
        self._diag = np.full((4, 3), np.nan)
        self.diagnostics = ControllerDiagnostics(*self._diag)
        self.kernel_state = (*self._diff.kernel_state, *self._frac.kernel_state, p, self._k, self._integral,
                             self._out, self._diag)
        fo_astsmc_reset(self.kernel_state, np.zeros(3))     # the state at rest (k = k_min, e = 0)
        self._warm_up()

    def _warm_up(self) -> None:
        """numba loads the compiled step from its cache (or compiles it) at its first call: make that
        call here, on copies, so that it is not the first tick's (a deadline missed in real time)."""
        state = tuple(a.copy() for a in self.kernel_state)
        fo_astsmc_update(state, np.zeros(3), state[-2])

    # the state as the law's users (and tests) see it: plain lists
    k = property(lambda self: self._k.tolist(), lambda self, v: self._k.__setitem__(slice(None), v))
    integral = property(lambda self: self._integral.tolist(),
                        lambda self, v: self._integral.__setitem__(slice(None), v))

    def reset(self, error0) -> None:
        fo_astsmc_reset(self.kernel_state, error_array(joint_array(error0)))

    def update(self, error) -> np.ndarray:
        fo_astsmc_update(self.kernel_state, error_array(error), self._out)
        return self._out



# rows of the per-joint constants
(P_LAMBDA0, P_LAMBDA1, P_K_MIN, P_K_MAX, P_GAMMA_T, P_SIGMA_T, P_H, P_GAMMA_H_T, P_KINT_T, P_ILIM, P_LINEAR,
 P_INV_SQRT_H, P_INV_H) = range(13)
N_PARAMS = 13


@njit(cache=True, nogil=True)
def fo_astsmc_update(state, e, out):
    """One period for the three joints, in place: the HOSM differentiator and the fractional derivative
    advanced on e, then the law (Eqs. 15-19, docs/controllers.md) with e' = z1, e'' = z2; the command
    into out, diag's rows the diagnostics (e', e'', s, k)."""
    z, hosm_gains, steps, buf, weights, index, frac, p, k, integral, _, diag = state
    hosm_step(z, hosm_gains, steps, e)
    fractional_push(buf, weights, index, frac, e)
    for i in range(3):
        z1 = z[1, i]
        z2 = z[2, i]
        # the sliding variable, Eq. 15
        s = z2 + p[P_LAMBDA1, i] * z1 + p[P_LAMBDA0, i] * frac[i]
        a = abs(s)
        h = p[P_H, i]
        # adaptive gain, Eq. 19, explicit Euler then clip
        ki = k[i] + (p[P_GAMMA_T, i] * a if a > h else p[P_GAMMA_H_T, i]) - p[P_SIGMA_T, i] * (k[i] - p[P_K_MIN, i])
        if ki < p[P_K_MIN, i]:
            ki = p[P_K_MIN, i]
        elif ki > p[P_K_MAX, i]:
            ki = p[P_K_MAX, i]
        k[i] = ki
        # super-twisting terms
        if a > h or p[P_LINEAR, i] == 0.0:
            root = math.sqrt(a) if s >= 0.0 else -math.sqrt(a)
            sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        else:
            root = s * p[P_INV_SQRT_H, i]
            sg = s * p[P_INV_H, i]
        ui = integral[i]
        out[i] = ki * root + ui
        ui += p[P_KINT_T, i] * sg
        lim = p[P_ILIM, i]
        integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
        diag[0, i], diag[1, i], diag[2, i], diag[3, i] = z1, z2, s, ki


@njit(cache=True, nogil=True)
def fo_astsmc_reset(state, e0):
    """Start from the error e0 (3,): the differentiator at e0, the fractional history pre-filled with e0,
    k = k_min, u_int and the output zero; diagnostics: no rate, no acceleration, s = 0, k."""
    z, _, _, buf, _, index, frac, p, k, integral, out, diag = state
    hosm_restart(z, e0)
    fractional_restart(buf, index, frac, e0, True)
    for i in range(3):
        k[i] = p[P_K_MIN, i]
        integral[i] = 0.0
        out[i] = 0.0
        diag[0, i], diag[1, i], diag[2, i], diag[3, i] = 0.0, 0.0, 0.0, k[i]


# the contract of base.py: the compiled rules, which the drive may call on kernel_state itself
FoAstsmc.kernel_update = staticmethod(fo_astsmc_update)
FoAstsmc.kernel_reset = staticmethod(fo_astsmc_reset)
