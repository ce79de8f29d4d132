"""FO-ASTSMC: fractional-order adaptive super-twisting sliding mode control (Zhou et al. 2025, Sec. 3.2),
one numba-compiled update for the three joints, equal bit for bit to the Python loop. Equations (15-19),
the sign convention, the boundary-layer option and the gains: docs/controllers.md, "FO-ASTSMC"."""

from __future__ import annotations

import math

import numpy as np

from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway.controllers.base import Controller, ControllerDiagnostics, per_joint, register
from gateway.controllers.fractional import FractionalDerivative
from gateway.controllers import hosm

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
        d = self._diff
        h = f("h")
        p = np.empty((N_PARAMS, 3))
        p[P_LAMBDA0], p[P_LAMBDA1], p[P_K_MIN], p[P_K_MAX] = f("lambda0"), f("lambda1"), f("k_min"), f("k_max")
        p[P_GAMMA_T], p[P_SIGMA_T], p[P_H] = [T * v for v in g["gamma"]], [T * v for v in g["sigma"]], h
        p[P_GAMMA_H_T] = [T * a * b for a, b in zip(g["gamma"], g["h"])]
        p[P_KINT_T], p[P_ILIM] = [T * v for v in g["k_int"]], f("integral_limit")
        p[P_LINEAR] = [1.0 if v else 0.0 for v in g["linear_boundary_layer"]]
        p[P_INV_SQRT_H], p[P_INV_H] = [1.0 / math.sqrt(v) for v in h], [1.0 / v for v in h]
        p[P_K2], p[P_K1], p[P_K0T] = d._k2, d._k1, d._k0T
        self._p = p
        self._T = np.array([T, 0.5 * T * T])
        # state: the differentiator's z0, z1, z2 (rows), the adaptive gain k, the integral u_int
        self._z = np.zeros((3, 3))
        self._k = p[P_K_MIN].copy()
        self._integral = np.zeros(3)
        self._out = np.zeros(3)
        # the diagnostics' four arrays are the rows of one, which the compiled step writes
        self._diag = np.full((4, 3), np.nan)
        self.diagnostics = ControllerDiagnostics(*self._diag)
        self.diagnostics.clear(gain=self._k)
        self._warm_up()

    def _warm_up(self) -> None:
        """numba loads the compiled step from its cache (or compiles it) at its first call: make that
        call here, on copies, so that it is not the first tick's (a deadline missed in real time)."""
        _step(np.zeros(3), np.zeros(3), self._z.copy(), self._p, self._T, self._k.copy(),
              self._integral.copy(), np.zeros(3), self._diag.copy())

    # the state as the law's users (and tests) see it: plain lists
    k = property(lambda self: self._k.tolist(), lambda self, v: self._k.__setitem__(slice(None), v))
    integral = property(lambda self: self._integral.tolist(),
                        lambda self, v: self._integral.__setitem__(slice(None), v))

    def reset(self, error0) -> None:
        e0 = self._restart(error0)          # the differentiator, the integral and the output (base.py)
        self._z[0], self._z[1], self._z[2] = self._diff.z0, self._diff.z1, self._diff.z2
        self._frac.reset(e0, prefill=True)
        self._k[:] = self._p[P_K_MIN]
        self.diagnostics.clear(gain=self._k)

    def update(self, error) -> np.ndarray:
        e = error
        if e.__class__ is not np.ndarray or e.dtype is not _FLOAT64 or not e.flags.c_contiguous:
            e = np.ascontiguousarray(error, dtype=float)       # what the step was compiled for
        frac = self._frac.update(e)
        _step(e, frac, self._z, self._p, self._T, self._k, self._integral, self._out, self._diag)
        return self._out


_FLOAT64 = np.dtype(np.float64)

# rows of the per-joint constants
(P_LAMBDA0, P_LAMBDA1, P_K_MIN, P_K_MAX, P_GAMMA_T, P_SIGMA_T, P_H, P_GAMMA_H_T, P_KINT_T, P_ILIM, P_LINEAR,
 P_INV_SQRT_H, P_INV_H, P_K2, P_K1, P_K0T) = range(16)
N_PARAMS = 16


@njit(cache=True, nogil=True)
def _step(e, frac, z, p, tt, k, integral, out, diag):
    """One period for the three joints, in place: the HOSM differentiator advanced on e (as
    HosmDifferentiator.update), then the law (Eqs. 15-19, docs/controllers.md) with D^alpha e = frac;
    diag's rows the diagnostics (e', e'', s, k)."""
    T, hT2 = tt[0], tt[1]
    for i in range(3):
        # the differentiator (gateway/controllers/hosm.py)
        a, b, c = z[0, i], z[1, i], z[2, i]
        d0 = a - e[i]
        v0 = b - p[P_K2, i] * math.copysign(abs(d0) ** (2.0 / 3.0), d0)
        d1 = b - v0
        v1 = c - p[P_K1, i] * math.copysign(math.sqrt(abs(d1)), d1)
        d2 = c - v1
        z[0, i] = a + T * v0 + hT2 * c
        z1 = b + T * v1
        z[1, i] = z1
        if d2 > 0.0:
            z[2, i] = c - p[P_K0T, i]
        elif d2 < 0.0:
            z[2, i] = c + p[P_K0T, i]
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
