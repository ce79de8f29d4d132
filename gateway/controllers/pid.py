"""PID baseline: a discrete PID on the tracking error, its derivative from the HOSM differentiator, its
integral clamped to the command range. Equations and gains: docs/controllers.md, "PID".

kernel_state = (z, hosm gains, steps) of the differentiator (hosm.py), then p (N_PARAMS, 3) the per-joint
constants (P_* rows), integral (3,), out (3,), diag (4, 3) the diagnostics' rows (e', e'', s, gain: the
last two NaN, PID has neither)."""

from __future__ import annotations

import numpy as np
from numba import njit

from exhil_lib.jit_cache import forget_unloadable_caches
from gateway.controllers.base import Controller, ControllerDiagnostics, error_array, joint_array, per_joint, register
from gateway.controllers import hosm
from gateway.controllers.hosm import hosm_restart, hosm_step

forget_unloadable_caches(__file__)     # a cache written before a class it names moved

DEFAULTS = {
    "kp": None,
    "ki": 0.0,
    "kd": 0.0,
    "integral_limit": 1.0,
    **hosm.GAIN_DEFAULTS,
}

# Search space of the shared tuner (exhil/studies/tune.py): "section.gain": (low, high, scale). Same convention and
# the same kind of ranges as the other laws: per-joint where the joints differ (kp, ki), common otherwise,
# the differentiator's L over the same range for every law.
SEARCH_SPACE = {
    "boom.kp": (1.0, 1000.0, "log"),                # command / m
    "arm.kp": (1.0, 1000.0, "log"),
    "bucket.kp": (1.0, 1000.0, "log"),
    "boom.ki": (30.0, 3.0e4, "log"),                # command / (m s)
    "arm.ki": (30.0, 3.0e4, "log"),
    "bucket.ki": (30.0, 3.0e4, "log"),
    "common.kd": (1.0e-4, 1.0, "log"),              # command s / m
    "common.hosm_lipschitz": (0.05, 50.0, "log"),   # m/s^3, the same range as FO-ASTSMC's
}
SEARCH_FIXED = {
    "common.integral_limit": 1.0,
    **hosm.SEARCH_FIXED,
}


@register("pid")
class Pid(Controller):
    """Discrete PID with a HOSM derivative and a clamped integral, three cylinders (docs/controllers.md)."""

    def __init__(self, gains: dict, period: float):
        super().__init__(gains, period)
        g = per_joint(gains, DEFAULTS)
        self.params = g
        if np.any(g["kp"] < 0) or np.any(g["ki"] < 0) or np.any(g["kd"] < 0):
            raise ValueError("kp, ki, kd must be >= 0 (positive error needs a positive command)")
        if np.any(g["integral_limit"] <= 0) or np.any(g["integral_limit"] > 1.0):
            raise ValueError("integral_limit must be in (0, 1]")
        self._diff = hosm.HosmDifferentiator.from_gains(g, period)
        p = np.empty((N_PARAMS, 3))
        p[P_KP], p[P_KD], p[P_ILIM] = g["kp"], g["kd"], g["integral_limit"]
        p[P_KI_T] = [self.period * float(v) for v in g["ki"]]
        self._p = p
        self._integral = np.zeros(3)
        self._out = np.zeros(3)
        self._diag = np.full((4, 3), np.nan)
        self.diagnostics = ControllerDiagnostics(*self._diag)
        self.kernel_state = (*self._diff.kernel_state, p, self._integral, self._out, self._diag)
        pid_reset(self.kernel_state, np.zeros(3))
        self._warm_kernels()

    integral = property(lambda self: self._integral.tolist(),
                        lambda self, v: self._integral.__setitem__(slice(None), v))

    def reset(self, error0) -> None:
        pid_reset(self.kernel_state, error_array(joint_array(error0)))

    def update(self, error) -> np.ndarray:
        pid_update(self.kernel_state, error_array(error), self._out)
        return self._out


# rows of the per-joint constants
P_KP, P_KD, P_KI_T, P_ILIM = range(4)
N_PARAMS = 4


@njit(cache=True, nogil=True)
def pid_update(state, e, out):
    """One period: the differentiator advanced on e, u = kp e + kd e' + u_int (the integral before this
    period's increment), u_int <- clip(u_int + T ki e, -integral_limit, integral_limit)."""
    z, hosm_gains, steps, p, integral, _, diag = state
    hosm_step(z, hosm_gains, steps, e)
    for i in range(3):
        ei = e[i]
        ui = integral[i]
        out[i] = p[P_KP, i] * ei + p[P_KD, i] * z[1, i] + ui
        ui += p[P_KI_T, i] * ei
        lim = p[P_ILIM, i]
        integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
        diag[0, i], diag[1, i] = z[1, i], z[2, i]


@njit(cache=True, nogil=True)
def pid_reset(state, e0):
    """Start from the error e0: the differentiator at e0, the integral and the output zero; diagnostics:
    no rate, no acceleration (no sliding variable, no adaptive gain: NaN)."""
    z, _, _, _, integral, out, diag = state
    hosm_restart(z, e0)
    for i in range(3):
        integral[i] = 0.0
        out[i] = 0.0
        diag[0, i], diag[1, i], diag[2, i], diag[3, i] = 0.0, 0.0, np.nan, np.nan


# the contract of base.py: the compiled rules, which the drive may call on kernel_state itself
Pid.kernel_update = staticmethod(pid_update)
Pid.kernel_reset = staticmethod(pid_reset)
