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

Scalar math on Python floats (3 signals): much cheaper than numpy on arrays of 3.
"""

from __future__ import annotations

import math

import numpy as np

LEVANT_RECURSIVE_GAINS = (1.1, 1.5, 2.0)   # (alpha0, alpha1, alpha2)

# the differentiator's gains in every law's gain file, with their defaults (L has none: each law's own)
GAIN_DEFAULTS = {"hosm_alpha0": 1.1, "hosm_alpha1": 1.5, "hosm_alpha2": 2.0, "hosm_lipschitz": None}
# what the tuner keeps fixed of them: Levant's alphas (it tunes L, over the same range for every law)
SEARCH_FIXED = {"common.hosm_alpha0": 1.1, "common.hosm_alpha1": 1.5, "common.hosm_alpha2": 2.0}


class HosmDifferentiator:
    """n parallel 2nd-order differentiators sampled every `period` seconds.

    Gains may be scalars or one per signal. `update(f)` takes a sequence of n floats and returns
    nothing; the estimates are in the lists `z0`, `z1` (f'), `z2` (f''), plain Python floats.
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
        self._k2 = [a * l ** (1.0 / 3.0) for a, l in zip(a2, lip)]
        self._k1 = [a * math.sqrt(l) for a, l in zip(a1, lip)]
        self._k0T = [a * l * period for a, l in zip(a0, lip)]     # alpha0 L T: the z2 step
        self.z0 = [0.0] * n
        self.z1 = [0.0] * n
        self.z2 = [0.0] * n

    @classmethod
    def from_gains(cls, g: dict, period: float) -> "HosmDifferentiator":
        """The differentiator of a law's resolved gains (GAIN_DEFAULTS' keys)."""
        return cls(g["hosm_alpha0"], g["hosm_alpha1"], g["hosm_alpha2"], g["hosm_lipschitz"], period)

    def reset(self, f0, rate0=0.0, accel0=0.0) -> None:
        """Initialise z0 = f(0) (and the derivatives, 0 unless known)."""
        n = self.n
        self.z0 = [float(v) for v in np.broadcast_to(np.asarray(f0, dtype=float), (n,))]
        self.z1 = [float(v) for v in np.broadcast_to(np.asarray(rate0, dtype=float), (n,))]
        self.z2 = [float(v) for v in np.broadcast_to(np.asarray(accel0, dtype=float), (n,))]

    def update(self, f) -> None:
        """One sample of the n signals (a list or array of n floats)."""
        T = self.period
        hT2 = 0.5 * T * T
        z0, z1, z2 = self.z0, self.z1, self.z2
        k2, k1, k0T = self._k2, self._k1, self._k0T
        copysign = math.copysign
        sqrt = math.sqrt
        for i in range(self.n):
            a = z0[i]
            b = z1[i]
            c = z2[i]
            d0 = a - f[i]
            v0 = b - k2[i] * copysign(abs(d0) ** (2.0 / 3.0), d0)
            d1 = b - v0
            v1 = c - k1[i] * copysign(sqrt(abs(d1)), d1)
            d2 = c - v1
            z0[i] = a + T * v0 + hT2 * c
            z1[i] = b + T * v1
            if d2 > 0.0:
                z2[i] = c - k0T[i]
            elif d2 < 0.0:
                z2[i] = c + k0T[i]
