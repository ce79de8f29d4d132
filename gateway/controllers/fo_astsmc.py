"""FO-ASTSMC: fractional-order adaptive super-twisting sliding mode control (Zhou et al. 2025, Sec. 3.2).

Per cylinder (boom, arm, bucket), every period T, with the tracking error e = y_ref - y (m):

    HOSM differentiator (gateway/controllers/hosm.py):   e_dot ~ z1,  e_ddot ~ z2
    Grünwald-Letnikov (gateway/controllers/fractional.py): D^alpha e, memory N samples
    sliding variable (Eq. 15):   s = e_ddot + lambda1 e_dot + lambda0 D^alpha e            (m/s^2)
    control (Eqs. 16-18):        u = u_st + u_int
                                 u_st   = + k |s|^(1/2) sgn(s)
                                 u_int' = + k_int sgn(s),        u_int clamped to +-integral_limit
    adaptive gain (Eq. 19):      k' = gamma |s| - sigma (k - k_min)   if |s| >  h
                                 k' = gamma h   - sigma (k - k_min)   if |s| <= h
                                 k <- clip(k + T k', k_min, k_max)

SIGN. The paper prints u_st = -k |s|^(1/2) sgn(s) and u_int' = -k_int sgn(s); its proof writes
s' = -g u + Phi, i.e. it takes the plant gain as negative. Here e = y_ref - y and a positive command
extends the cylinder (y' grows with u), so s' = e''' + ... = -y''' + ... = -g u + Phi with g > 0 only if
the feedback carries a PLUS sign: a positive s means the cylinder lags its reference, and the command must
push it forward. Hence the + signs above (negative feedback on this plant).

Discrete order within one update: the differentiator takes e(t_k) and its updated states (its
estimates for t_(k+1), one period ahead, which offsets part of the one-period actuation delay) are used
as e_dot, e_ddot; D^alpha e includes e(t_k); k is updated with s(t_k) and then used; u_st + u_int is
returned with the integral state *before* this period's increment (explicit Euler), then u_int advances.

Option `linear_boundary_layer` (0/1, default 0): the paper's text says the law is "linearised" inside the
boundary layer, which its equations do not show. With 1, for |s| <= h the terms become
u_st = k s / sqrt(h) and u_int' = k_int s / h (continuous at |s| = h); with 0 the equations above hold
exactly.

The output is the feedback command only (normalised, not saturated here): the gateway adds the shared
feedforward and saturates the sum to -1 .. 1. Pure math: no I/O, no clock.

Gains (gains/fo-astsmc.toml; [common], overridden per joint by [boom], [arm], [bucket]):

    alpha            fractional order of the surface, 0 < alpha < 1 (-)
    memory           Grünwald-Letnikov memory N (samples; the same for all joints)
    lambda0          weight of D^alpha e in s (1/s^(2-alpha))
    lambda1          weight of e_dot in s (1/s)
    k_min, k_max     bounds of the adaptive super-twisting gain k (command / sqrt(m/s^2))
    gamma            adaptation rate of k (command s / (m/s^2)^(3/2), i.e. k' per unit |s|)
    sigma            leakage of k towards k_min (1/s)
    h                boundary layer of |s| (m/s^2); must exceed the noise floor of s
    k_int            integral (twisting) gain (command / s)
    integral_limit   clamp of |u_int| (command, at most 1: no wind-up beyond the command range)
    hosm_alpha0, hosm_alpha1, hosm_alpha2   differentiator gains (-), Levant's recursive (1.1, 1.5, 2)
    hosm_lipschitz   differentiator Lipschitz constant L, a bound on |e'''| (m/s^3)
    linear_boundary_layer   0 or 1, see above
"""

from __future__ import annotations

import math

import numpy as np

from gateway.controllers.base import Controller, per_joint, register
from gateway.controllers.fractional import FractionalDerivative
from gateway.controllers import hosm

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


# The tuner's search space (exhil/tune.py documents the convention): 10 parameters, the paper's law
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
    """Fractional-order adaptive super-twisting SMC, three cylinders (see the module docstring)."""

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
        # per-joint constants as Python floats for the scalar loop
        T = self.period
        f = lambda key: [float(v) for v in g[key]]  # noqa: E731
        self._lambda0 = f("lambda0")
        self._lambda1 = f("lambda1")
        self._k_min = f("k_min")
        self._k_max = f("k_max")
        self._gamma_T = [T * v for v in f("gamma")]
        self._sigma_T = [T * v for v in f("sigma")]
        self._h = f("h")
        self._gamma_h_T = [T * a * b for a, b in zip(f("gamma"), f("h"))]
        self._kint_T = [T * v for v in f("k_int")]
        self._ilim = f("integral_limit")
        self._linear = [bool(v) for v in g["linear_boundary_layer"]]
        self._inv_sqrt_h = [1.0 / math.sqrt(v) for v in self._h]
        self._inv_h = [1.0 / v for v in self._h]
        # state
        self.k = list(self._k_min)
        self.integral = [0.0, 0.0, 0.0]
        self._out = np.zeros(3)
        self._s = [0.0, 0.0, 0.0]
        self.diagnostics.clear(gain=self._k_min)

    def reset(self, error0) -> None:
        e0 = self._restart(error0)
        self._frac.reset(e0, prefill=True)
        self.k = list(self._k_min)
        self.diagnostics.clear(gain=self._k_min)

    def update(self, error) -> np.ndarray:
        e = self._differentiate(error)
        diff = self._diff
        frac = self._frac.update(e).tolist()
        z1, z2 = diff.z1, diff.z2
        k, integral, s_out = self.k, self.integral, self._s
        out = self._out
        sqrt = math.sqrt
        for i in range(3):
            s = z2[i] + self._lambda1[i] * z1[i] + self._lambda0[i] * frac[i]
            a = abs(s)
            h = self._h[i]
            # adaptive gain, Eq. 19, explicit Euler then clip
            ki = k[i] + (self._gamma_T[i] * a if a > h else self._gamma_h_T[i]) \
                - self._sigma_T[i] * (k[i] - self._k_min[i])
            if ki < self._k_min[i]:
                ki = self._k_min[i]
            elif ki > self._k_max[i]:
                ki = self._k_max[i]
            k[i] = ki
            # super-twisting terms
            if a > h or not self._linear[i]:
                root = sqrt(a) if s >= 0.0 else -sqrt(a)
                sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
            else:
                root = s * self._inv_sqrt_h[i]
                sg = s * self._inv_h[i]
            ui = integral[i]
            out[i] = ki * root + ui
            ui += self._kint_T[i] * sg
            lim = self._ilim[i]
            integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
            s_out[i] = s
        self.diagnostics.show(z1, z2, s_out, k)
        return out
