"""Levant's second-order robust exact differentiator (HOSM), recursive form, for n signals.

Continuous form (the paper's Sec. 3.2.1, with the Lipschitz constant written out as in Levant 2003):

    z0' = v0 = -alpha2 L^(1/3) |z0 - f|^(2/3)  sgn(z0 - f)  + z1
    z1' = v1 = -alpha1 L^(1/2) |z1 - v0|^(1/2) sgn(z1 - v0) + z2
    z2'      = -alpha0 L       sgn(z2 - v1)

    z0 -> f,  z1 -> f',  z2 -> f''   in finite time, provided |f'''| <= L.

alpha2, alpha1, alpha0 (-): Levant's recursive gains, (2, 1.5, 1.1) by default; L (signal unit / s^3)
must bound the third derivative of the signal (1.2 - 2 x the largest seen). With L = 1 the alphas are the
raw gains (that is how the paper prints them: alpha0 = 50, alpha1 = 35, alpha2 = 1.7).

Discretisation (Livne & Levant, Automatica 2014): explicit Euler plus the Taylor terms that make the
discrete differentiator exact on polynomials of degree 2 between samples,

    z0 <- z0 + T v0 + T^2/2 z2
    z1 <- z1 + T v1
    z2 <- z2 - T alpha0 L sgn(z2 - v1)

After update(f(t_k)) the states are the estimates at t_(k+1) (one period ahead), as in Livne-Levant.

Accuracy after convergence, sampled without noise: |z_i - f^(i)| = O(L T^(3-i)); with noise of amplitude
eps the errors scale as L^(i/3) eps^((3-i)/3).

The step is one numba-compiled function, `hosm_step`, over three arrays: the states z (3, n) (rows z0,
z1, z2), the effective gains (3, n) (rows H_K2, H_K1, H_K0T below) and the steps (T, T^2/2). Every law
calls it from its own compiled update on the same arrays (`HosmDifferentiator.kernel_state`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

LEVANT_RECURSIVE_GAINS = (1.1, 1.5, 2.0)   # (alpha0, alpha1, alpha2)

# the differentiator's gains in every law's gain file, with their defaults (L has none: each law's own)
GAIN_DEFAULTS = {"hosm_alpha0": 1.1, "hosm_alpha1": 1.5, "hosm_alpha2": 2.0, "hosm_lipschitz": None}
# what the tuner keeps fixed of them: Levant's alphas (it tunes L, over the same range for every law)
SEARCH_FIXED = {"common.hosm_alpha0": 1.1, "common.hosm_alpha1": 1.5, "common.hosm_alpha2": 2.0}

# rows of the effective gains: alpha2 L^(1/3), alpha1 L^(1/2), alpha0 L T (the z2 step)
H_K2, H_K1, H_K0T = 0, 1, 2


class HosmDifferentiator:
    """n parallel 2nd-order differentiators sampled every `period` seconds.

    Gains may be scalars or one per signal. `update(f)` takes a sequence of n floats and returns
    nothing; the estimates are `z0`, `z1` (f'), `z2` (f''), plain Python floats (lists, copies of the
    rows of `z`, the (3, n) state array the compiled step writes).
    """

    def __init__(self, alpha0=1.1, alpha1=1.5, alpha2=2.0, lipschitz=1.0, period: float = 1e-3,
                 n: int = 3):
        if period <= 0.0:
            raise ValueError("period must be positive")
        b = lambda x: [float(v) for v in np.broadcast_to(np.asarray(x, dtype=float), (n,))]  # noqa: E731
        a0, a1, a2, lip = b(alpha0), b(alpha1), b(alpha2), b(lipschitz)
        if min(a0 + a1 + a2 + lip) <= 0.0:
            raise ValueError("differentiator gains and the Lipschitz constant must be positive")
        self.n = n
        self.period = float(period)
        # effective gains, with L folded in
        gains = np.empty((3, n))
        gains[H_K2] = [a * l ** (1.0 / 3.0) for a, l in zip(a2, lip)]
        gains[H_K1] = [a * math.sqrt(l) for a, l in zip(a1, lip)]
        gains[H_K0T] = [a * l * period for a, l in zip(a0, lip)]
        self.gains = gains
        self.steps = np.array([self.period, 0.5 * self.period * self.period])     # T, T^2/2
        self.z = np.zeros((3, n))                                                   # z0, z1, z2
        self.kernel_state = (self.z, self.gains, self.steps)

    z0 = property(lambda self: self.z[0].tolist())
    z1 = property(lambda self: self.z[1].tolist())
    z2 = property(lambda self: self.z[2].tolist())

    @classmethod
    def from_gains(cls, g: dict, period: float) -> "HosmDifferentiator":
        """The differentiator of a law's resolved gains (GAIN_DEFAULTS' keys)."""
        return cls(g["hosm_alpha0"], g["hosm_alpha1"], g["hosm_alpha2"], g["hosm_lipschitz"], period)

    def reset(self, f0, rate0=0.0, accel0=0.0) -> None:
        """Initialise z0 = f(0) (and the derivatives, 0 unless known)."""
        n = self.n
        for row, value in zip(self.z, (f0, rate0, accel0)):
            row[:] = np.broadcast_to(np.asarray(value, dtype=float), (n,))

    def update(self, f) -> None:
        """One sample of the n signals (a list or array of n floats)."""
        hosm_step(self.z, self.gains, self.steps, np.ascontiguousarray(f, dtype=np.float64))


@njit(cache=True, nogil=True)
def hosm_step(z, gains, steps, f):
    """One sample f (n,) of the n signals: z (3, n) advanced in place (the equations above)."""
    T, hT2 = steps[0], steps[1]
    for i in range(z.shape[1]):
        a = z[0, i]
        b = z[1, i]
        c = z[2, i]
        d0 = a - f[i]
        v0 = b - gains[H_K2, i] * math.copysign(abs(d0) ** (2.0 / 3.0), d0)
        d1 = b - v0
        v1 = c - gains[H_K1, i] * math.copysign(math.sqrt(abs(d1)), d1)
        d2 = c - v1
        z[0, i] = a + T * v0 + hT2 * c
        z[1, i] = b + T * v1
        if d2 > 0.0:
            z[2, i] = c - gains[H_K0T, i]
        elif d2 < 0.0:
            z[2, i] = c + gains[H_K0T, i]


@njit(cache=True, nogil=True)
def hosm_restart(z, f0):
    """reset(f0) of every law: z0 = f(0), no rate and no acceleration yet."""
    for i in range(z.shape[1]):
        z[0, i] = f0[i]
        z[1, i] = 0.0
        z[2, i] = 0.0
