"""TSMC baseline: nonsingular terminal sliding mode control (Feng, Yu, Man, Automatica 2002), standard form.

Per cylinder (boom, arm, bucket), every period T, with the tracking error e = y_ref - y (m):

    HOSM differentiator (gateway/controllers/hosm.py, the one FO-ASTSMC uses):  e_dot ~ z1, e_ddot ~ z2
    inner variable:          sigma  = e_dot + c e                                            (m/s)
                             sigma' = e_ddot + c e_dot                                       (m/s^2)
    NTSM surface:            s = sigma + (1/beta) |sigma'|^(p/q) sgn(sigma'),  p, q odd, 1 < p/q < 2   (m/s)
    control:                 u = u_eq + u_sw + u_int
      equivalent part        u_eq  = (1/g_hat) [ beta (q/p) |sigma'|^(2 - p/q) sgn(sigma') + c e_ddot ]
      switching (reaching)   u_sw  = k_switch sat(s / phi)
      integral               u_int <- clip(u_int + T k_int sat(s / phi), -integral_limit, +integral_limit)

WHY sigma = e' + c e. The cylinder is a third-order plant from the command to the position (valve,
oil compliance, mass: the paper's Eq. 7, a3 y''' + a2 y'' + a1 y' + a0 y = b0 u - F_d), so the command
first appears in e''' (relative degree 3). A sliding variable must have relative degree 1: s must
contain e''. Feng-Yu-Man's surface is written for a double integrator x1'' = f + b u,
s = x1 + (1/beta) |x1'|^(p/q) sgn(x1'). Taking x1 = sigma = e' + c e gives sigma'' = e''' + c e'' =
-g u + Phi (g = b0/a3 > 0, Phi the drift, the reference's jerk and the load), a double integrator in
sigma driven by u, and s contains e'' through sigma'. On s = 0, sigma' = -(beta sigma)^(q/p) sgn(sigma):
sigma reaches 0 in finite time t = p/(p-q) |sigma(0)|^(1-q/p) / beta^(q/p) without the singularity of the
plain terminal surface (the exponent 2 - p/q of u_eq is positive), then e -> 0 exponentially with rate c.
(sigma = e would leave s without e'', and u would not appear in s'.)

Reaching law. From s' = sigma' + (1/beta)(p/q) |sigma'|^(p/q - 1) sigma'' and sigma'' = -g u + Phi,
u = (1/g_hat) [Phi_known + beta (q/p) |sigma'|^(2-p/q) sgn(sigma')] + K sgn(s) gives
s s' <= -(1/beta)(p/q) |sigma'|^(p/q-1) g (K - |Phi - Phi_known|/g) |s|: K above the disturbance bound
(in command units) makes s reach 0. Phi_known = c e_ddot is the only part of the drift the law knows
(the plant model terms are not available to it; the shared feedforward already supplies the reference
velocity). The sgn is replaced by the standard saturation boundary layer sat(s/phi) = clip(s/phi, -1, 1)
(Slotine): at 1 kHz, with the valve's 80 Hz dynamics and 10 um sensor steps, a true sgn chatters the
spool by +-k_switch. Inside |s| < phi the law is a high-gain linear one, which leaves a bounded error;
the integral term removes the steady part of it (the feedforward's mismatch under gravity load): it is
the usual integral-augmented practice (and matches FO-ASTSMC's u_int), bounded to the command range.
With k_int = 0 the law is Feng-Yu-Man's with a boundary layer.

SIGN. e = y_ref - y > 0: the cylinder lags; a positive command extends it (y''' grows with u), so
sigma'' = e''' + ... = -g u + Phi with g > 0, and every term above carries a + sign (negative feedback).

Discrete order within one update: the differentiator takes e(t_k), its updated states (the estimates at
t_(k+1), as in FO-ASTSMC) are e_dot, e_ddot; the command uses the integral state before this period's
increment (explicit Euler), then u_int advances.

The output is the feedback command only (normalised, not saturated here): the gateway adds the shared
velocity feedforward and saturates the sum to -1 .. 1. Pure math: no I/O, no clock.

Diagnostics: error_rate = z1 (m/s), error_accel = z2 (m/s^2), sliding = s (m/s); gain NaN (fixed gains).

Gains (gains/tsmc.toml; [common], overridden per joint by [boom], [arm], [bucket]):

    c                inner surface slope, sigma = e' + c e (1/s)
    beta             NTSM weight (1/beta multiplies |sigma'|^(p/q)): unit (m/s^2)^(p/q) / (m/s),
                     i.e. m^(2/3) s^(-7/3) for p/q = 5/3
    p, q             odd positive integers, 1 < p/q < 2 (default 5, 3)
    g_hat            nominal control gain of sigma'' = -g u + Phi (m/s^3 per unit command); u_eq scales
                     with 1/g_hat
    k_switch         switching gain K (command); must exceed the disturbance bound |Phi - Phi_known| / g
    phi              boundary layer of |s| (m/s)
    k_int            integral gain (command / s)
    integral_limit   clamp of |u_int| (command, in (0, 1])
    hosm_alpha0, hosm_alpha1, hosm_alpha2   differentiator gains (-), Levant's recursive (1.1, 1.5, 2)
    hosm_lipschitz   differentiator Lipschitz constant L, a bound on |e'''| (m/s^3)
"""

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

# Search space of the shared tuner (exhil/tune.py): "section.gain": (low, high, scale). Per joint: the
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
    """Nonsingular terminal sliding mode control, three cylinders (see the module docstring)."""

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
