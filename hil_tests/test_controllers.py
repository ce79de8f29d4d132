"""Known-answer tests of the control laws' building blocks and of FO-ASTSMC's logic (no plant, no bus)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exhil_lib.errors import NotFound
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.controllers.base import (ControllerDiagnostics, list_controllers, load_gains, make_controller,
                                      per_joint)
from gateway.controllers.fractional import FractionalDerivative, gl_weights, truncation_residual
from gateway.controllers.hosm import HosmDifferentiator

T = 1e-3

# Gains for the logic tests, independent of gains/fo-astsmc.toml (which the lead tunes).
TEST_GAINS = {
    "common": {"alpha": 0.9, "memory": 1000, "lambda0": 22.0, "lambda1": 15.0, "k_min": 0.02,
               "k_max": 0.3, "gamma": 1.0, "sigma": 1.0, "h": 0.1, "k_int": 2.0,
               "hosm_lipschitz": 50.0},
}


def gains(**common):
    return {"common": {**TEST_GAINS["common"], **common}}


# ---------------------------------------------------------------- Grünwald-Letnikov
def test_gl_weights_match_the_recursion_and_binomials():
    w = gl_weights(0.9, 5)
    assert w[:4] == pytest.approx([1.0, -0.9, -0.045, -0.0165], abs=1e-12)
    for j in range(6):  # (-1)^j C(alpha, j)
        c = math.gamma(1.9) / (math.gamma(j + 1) * math.gamma(1.9 - j))
        assert w[j] == pytest.approx((-1) ** j * c, rel=1e-12)


@pytest.mark.parametrize("alpha", [0.3, 0.5, 0.9])
def test_gl_of_constant_and_ramp_match_riemann_liouville(alpha):
    """Zero history before t = 0 (no pre-fill), memory longer than the run: the full GL sum.

    Exact: D^a c = c t^-a / Gamma(1-a), D^a t = t^(1-a) / Gamma(2-a). GL is first order: the relative
    error's leading term is -a(1-a)/2 * T/t (from Gamma(n+1-a)/Gamma(n+1) ~ n^-a (1 - a(1-a)/(2n))),
    at most 0.125 T/t; the tolerance is 0.15 T/t.
    """
    c = 2.0
    fd = FractionalDerivative(alpha, 2000, T)
    fd.reset(0.0, prefill=False)
    checked = 0
    for k in range(1001):
        t = k * T
        v = fd.update([c, t, -c]).copy()
        if k in (10, 50, 100, 250, 500, 1000):
            tol = 0.15 * T / t
            exact_c = c * t ** (-alpha) / math.gamma(1 - alpha)
            exact_t = t ** (1 - alpha) / math.gamma(2 - alpha)
            assert v[0] == pytest.approx(exact_c, rel=tol)
            assert v[1] == pytest.approx(exact_t, rel=tol)
            assert v[2] == pytest.approx(-exact_c, rel=tol)
            checked += 1
    assert checked == 6


def test_gl_prefilled_constant_leaves_only_the_short_memory_error():
    """Pre-filled history: D^0.9 of 1 is the truncation error, 0.105 at N = 1000, T = 1 ms (notes Sec. 7)."""
    for n_mem, expected in ((100, 0.835), (1000, 0.105), (2000, 0.056)):
        fd = FractionalDerivative(0.9, n_mem, T)
        fd.reset(1.0)
        for _ in range(3 * (n_mem + 1) + 7):  # wrap the ring buffer several times
            v = fd.update([1.0, 1.0, 1.0])
        assert v == pytest.approx([truncation_residual(0.9, n_mem, T)] * 3, rel=1e-9)
        assert v[0] == pytest.approx(expected, abs=1e-3)
    # without pre-fill the first sample alone is worth e0 T^-alpha (about 500 e0): the start-up pitfall
    fd = FractionalDerivative(0.9, 1000, T)
    fd.reset(0.0, prefill=False)
    assert fd.update([1.0, 1.0, 1.0])[0] == pytest.approx(T ** -0.9)


def test_gl_ring_buffer_equals_a_direct_convolution():
    rng = np.random.default_rng(0)
    n_mem = 7
    alphas = np.array([0.3, 0.6, 0.9])
    x = rng.standard_normal((60, 3))
    for alpha in (0.6, alphas):
        fd = FractionalDerivative(alpha, n_mem, T)
        fd.reset(x[0])
        a = np.broadcast_to(alpha, (3,))
        hist = np.vstack([np.repeat(x[:1], n_mem, axis=0), x])  # pre-filled
        for k in range(len(x)):
            v = fd.update(x[k]).copy()
            for i in range(3):
                w = gl_weights(a[i], n_mem) * T ** -a[i]
                window = hist[k + n_mem - np.arange(n_mem + 1), i]   # newest first
                assert v[i] == pytest.approx(float(window @ w), rel=1e-12, abs=1e-9)


# ---------------------------------------------------------------- HOSM differentiator
def test_hosm_differentiates_a_sine():
    """f = 0.05 sin(2 pi 0.5 t): |f'''| <= 0.05 pi^3 = 1.55 m/s^3, L = 3 (about 2 x that).

    Levant's accuracy of the sampled differentiator: |z1 - f'| <= mu1 L T^2, |z2 - f''| <= mu2 L T; the
    z2 floor is the chattering of the sign term, whose step is alpha0 L T = 1.1 L T per sample. Measured
    here: 5 L T^2 and 3.4 L T. Tolerances 10 L T^2 (3e-5 m/s, 0.02 % of |f'|) and 5 L T (0.015 m/s^2,
    3 % of |f''|), checked after 2 s (convergence takes well under 1 s). The states after update(f(t_k))
    estimate t_(k+1).
    """
    amp, w, lip = 0.05, 2 * math.pi * 0.5, 3.0
    d = HosmDifferentiator(1.1, 1.5, 2.0, lip, T, n=1)
    d.reset([0.0])
    err1 = err2 = 0.0
    for k in range(6000):
        d.update([amp * math.sin(w * k * T)])
        tn = (k + 1) * T
        if tn > 2.0:
            err1 = max(err1, abs(d.z1[0] - amp * w * math.cos(w * tn)))
            err2 = max(err2, abs(d.z2[0] + amp * w * w * math.sin(w * tn)))
    assert err1 <= 10 * lip * T * T
    assert err2 <= 5 * lip * T


def test_hosm_three_channels_are_independent_and_exact_on_a_parabola():
    d = HosmDifferentiator(1.1, 1.5, 2.0, [1.0, 2.0, 4.0], T)
    d.reset([0.0, 0.0, 0.0])
    acc = np.array([0.5, -1.0, 0.0])
    for k in range(3000):
        t = k * T
        d.update(list(0.5 * acc * t * t + np.array([0.0, 0.1, 0.2]) * t))
    t = 3000 * T
    assert d.z1 == pytest.approx(list(acc * t + np.array([0.0, 0.1, 0.2])), abs=1e-5)
    assert d.z2 == pytest.approx(list(acc), abs=0.02)


# ---------------------------------------------------------------- registry and gains
def test_registry_and_default_gain_file():
    assert "fo-astsmc" in list_controllers()
    g = load_gains("fo-astsmc")
    assert set(g) >= {"common", "boom", "arm", "bucket"}
    ctrl = make_controller("fo-astsmc", g, period=T)
    assert ctrl.name == "fo-astsmc" and ctrl.period == T
    assert isinstance(ctrl.diagnostics, ControllerDiagnostics)
    ctrl.reset(np.zeros(3))
    assert np.all(np.isfinite(ctrl.update(np.array([1e-3, -1e-3, 0.0]))))
    with pytest.raises(NotFound, match="unknown controller 'no-such-law'; known: afsmc"):
        make_controller("no-such-law", g, T)


def test_per_joint_overrides_common_and_rejects_typos():
    g = per_joint({"common": {"a": 1.0}, "arm": {"a": 2.0}}, {"a": None, "b": 5.0})
    assert list(g["a"]) == [1.0, 2.0, 1.0] and list(g["b"]) == [5.0] * 3
    with pytest.raises(KeyError):
        per_joint({"common": {"a": 1.0, "typo": 1.0}}, {"a": None})
    with pytest.raises(KeyError):
        per_joint({"common": {}}, {"a": None})
    ctrl = make_controller("fo-astsmc", {**gains(), "bucket": {"k_max": 0.25}}, T)
    assert list(ctrl.params["k_max"]) == [0.3, 0.3, 0.25]


# ---------------------------------------------------------------- FO-ASTSMC logic
@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
       st.lists(st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3), min_size=1, max_size=200))
def test_update_is_finite_and_gain_stays_in_bounds(e0, errors):
    ctrl = make_controller("fo-astsmc", gains(), T)
    ctrl.reset(np.array(e0))
    for e in errors:
        u = ctrl.update(np.array(e))
        assert u.shape == (3,) and np.all(np.isfinite(u))
        k = ctrl.diagnostics.gain
        assert np.all(k >= 0.02 - 1e-15) and np.all(k <= 0.3 + 1e-15)
        assert all(abs(x) <= 1.0 for x in ctrl.integral)
        for a in (ctrl.diagnostics.error_rate, ctrl.diagnostics.error_accel, ctrl.diagnostics.sliding):
            assert a.shape == (3,) and np.all(np.isfinite(a))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_sign_lagging_cylinder_gets_pushed_forward(sign):
    """e = y_ref - y > 0: the cylinder lags, the command must be positive (extend), and vice versa."""
    ctrl = make_controller("fo-astsmc", gains(), T)
    e = sign * np.array([2e-3, 1e-3, 5e-3])
    ctrl.reset(e)
    for _ in range(50):
        u = ctrl.update(e).copy()
        assert np.all(np.sign(u) == sign)
        assert np.all(np.sign(ctrl.diagnostics.sliding) == sign)


def test_adaptive_gain_rises_to_k_max_and_bleeds_back():
    ctrl = make_controller("fo-astsmc", gains(), T)
    big = np.array([0.5, 0.5, 0.5])   # pre-filled: s = lambda0 * 0.105 * 0.5 = 1.16 m/s^2 >> h
    ctrl.reset(big)                    # k' = gamma |s| - sigma (k - k_min) > 0 until k is clipped
    for _ in range(2000):
        ctrl.update(big)
    assert ctrl.diagnostics.gain == pytest.approx([0.3] * 3)
    ctrl.reset(np.zeros(3))
    assert ctrl.diagnostics.gain == pytest.approx([0.02] * 3)
    assert ctrl.integral == [0.0, 0.0, 0.0]
    for _ in range(10000):                    # s = 0: k -> k_min + gamma h / sigma = 0.12
        ctrl.update(np.zeros(3))
    assert ctrl.diagnostics.gain == pytest.approx([0.02 + 1.0 * 0.1 / 1.0] * 3, rel=1e-3)


def test_integrator_is_clamped_and_does_not_wind_up():
    ctrl = make_controller("fo-astsmc", gains(k_int=5.0, integral_limit=0.4), T)
    ctrl.reset(np.zeros(3))
    e = np.array([0.01, -0.01, 0.01])
    for _ in range(3000):                     # 5 /s x 3 s = 15 >> 0.4
        ctrl.update(e)
    assert ctrl.integral == pytest.approx([0.4, -0.4, 0.4])
    before = list(ctrl.integral)
    ctrl.reset(-e)                            # the error reverses: the integral leaves the clamp at once
    ctrl.integral = before
    ctrl.update(-e)
    ctrl.update(-e)
    assert ctrl.integral[0] < 0.4 and ctrl.integral[1] > -0.4
    with pytest.raises(ValueError):
        make_controller("fo-astsmc", gains(integral_limit=1.5), T)


def test_linear_boundary_layer_option_is_continuous():
    ctrl = make_controller("fo-astsmc", gains(linear_boundary_layer=1), T)
    ctrl.reset(np.zeros(3))
    u = [float(ctrl.update(np.full(3, x))[0]) for x in np.linspace(0.0, 2e-3, 200)]
    assert np.all(np.isfinite(u)) and np.max(np.abs(np.diff(u))) < 0.01


def test_closed_loop_on_a_toy_double_integrator_rejects_a_constant_disturbance():
    """Logic only, not a plant model: y'' = a - d, a' = (b u(t - T) - a) / tau, b = 2, tau = 20 ms.

    A constant disturbance d = 0.2 m/s^2 would drift the open loop by d t^2 / 2 = 10 m in 10 s; the
    closed loop must keep |e| below 2 mm, and the mean command must settle at d / b = 0.1 (carried by
    the integral term, so the sign of the twisting term is right too).
    """
    ctrl = make_controller("fo-astsmc", gains(), T)
    b, tau, dist, sub = 2.0, 0.02, 0.2, 10
    dt = T / sub
    y, v, a, u_prev = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    ctrl.reset(np.zeros(3))
    es, us = [], []
    for _ in range(10000):
        e = -y
        u = np.clip(ctrl.update(e), -1.0, 1.0)
        for _ in range(sub):
            a = a + dt * (b * u_prev - a) / tau
            v = v + dt * (a - dist)
            y = y + dt * v
        u_prev = u.copy()
        es.append(e.copy())
        us.append(u.copy())
    es, us = np.array(es), np.array(us)
    assert np.max(np.abs(es)) < 2e-3
    assert np.mean(us[-2000:], axis=0) == pytest.approx([dist / b] * 3, rel=0.1)
    assert np.mean(ctrl.integral) == pytest.approx(dist / b, rel=0.2)


# ---------------------------------------------------------------- FO-ASTSMC compiled = the law in Python
def _fo_astsmc_in_python(g: dict, errors: np.ndarray, e0: np.ndarray) -> np.ndarray:
    """The law as plain Python floats (the loop the compiled step replaced), for equality to the bit."""
    from gateway.controllers.fo_astsmc import DEFAULTS
    p = per_joint(g, DEFAULTS)
    diff = HosmDifferentiator(p["hosm_alpha0"], p["hosm_alpha1"], p["hosm_alpha2"], p["hosm_lipschitz"], T)
    frac = FractionalDerivative(p["alpha"], int(p["memory"][0]), T)
    diff.reset(e0)
    frac.reset(e0, prefill=True)
    f = lambda key: [float(v) for v in p[key]]  # noqa: E731
    k, integral, out, diag = f("k_min"), [0.0] * 3, [], []
    for e in errors:
        e = e.tolist()
        diff.update(e)
        d = frac.update(e).tolist()
        u, slide = [0.0] * 3, [0.0] * 3
        for i in range(3):
            s = slide[i] = diff.z2[i] + f("lambda1")[i] * diff.z1[i] + f("lambda0")[i] * d[i]
            a, h = abs(s), f("h")[i]
            ki = k[i] + (T * f("gamma")[i] * a if a > h else T * f("gamma")[i] * h) \
                - T * f("sigma")[i] * (k[i] - f("k_min")[i])
            k[i] = min(max(ki, f("k_min")[i]), f("k_max")[i])
            if a > h or not p["linear_boundary_layer"][i]:
                root, sg = (math.sqrt(a) if s >= 0.0 else -math.sqrt(a)), (s > 0.0) - (s < 0.0)
            else:
                root, sg = s * (1.0 / math.sqrt(h)), s * (1.0 / h)
            u[i] = k[i] * root + integral[i]
            ui, lim = integral[i] + T * f("k_int")[i] * sg, f("integral_limit")[i]
            integral[i] = lim if ui > lim else (-lim if ui < -lim else ui)
        out.append(u)
        diag.append([list(diff.z1), list(diff.z2), slide, list(k)])
    return np.array(out), np.array(diag)


@pytest.mark.parametrize("extra", [{}, {"linear_boundary_layer": 1, "h": 0.5}, {"k_int": 40.0, "integral_limit": 0.3}],
                         ids=["paper", "linear boundary layer", "integral clamped"])
def test_the_compiled_fo_astsmc_step_equals_the_law_in_python_to_the_bit(extra):
    """The compiled step must give the very floats the Python loop gives: every lockstep figure rests
    on it. Errors from a smooth motion with a burst of noise, so that every branch is taken."""
    rng = np.random.default_rng(7)
    t = np.arange(3000) * T
    errors = np.stack([2e-3 * np.sin(2 * np.pi * (0.7 + j) * t) for j in range(3)], axis=1)
    errors[1000:1200] += rng.normal(0.0, 5e-3, (200, 3))
    g = gains(**extra)
    ctrl = make_controller("fo-astsmc", g, T)
    ctrl.reset(errors[0])
    d = ctrl.diagnostics
    compiled, shown = [], []
    for e in errors:
        compiled.append(ctrl.update(e).copy())
        shown.append([d.error_rate.copy(), d.error_accel.copy(), d.sliding.copy(), d.gain.copy()])
    reference, diagnostics = _fo_astsmc_in_python(g, errors, errors[0])
    assert np.array_equal(np.array(compiled), reference)
    assert np.array_equal(np.array(shown), diagnostics)


# ---------------------------------------------------------------- the kernels' contract (base.py)
def test_each_shipped_law_s_kernels_called_from_compiled_code_are_its_update_and_reset():
    """The compiled simulation calls type(law).kernel_update / kernel_reset on law.kernel_state from an
    njit loop (the kernel passed as an argument): the very floats update() / reset() give, and the
    diagnostics (views of the state) follow. A law without kernels says so with kernel_update = None.
    About 3 s (the test's loop compiled once per law)."""
    from numba import njit

    @njit
    def run(update, reset, state, errors, out, record):
        reset(state, errors[0])
        for k in range(errors.shape[0]):
            update(state, errors[k], out)
            record[k] = out

    rng = np.random.default_rng(11)
    errors = np.cumsum(rng.normal(0.0, 2e-4, (1500, 3)), axis=0)
    errors[700:800] += 0.05                                           # clamps and saturations too
    for name in ("fo-astsmc", "pid", "tsmc", "afsmc"):
        by_python = make_controller(name, load_gains(name), T)
        by_kernel = make_controller(name, load_gains(name), T)
        cls = type(by_kernel)
        assert cls.kernel_update is not None and cls.kernel_reset is not None
        state = by_kernel.kernel_state
        assert isinstance(state, tuple) and all(
            isinstance(a, np.ndarray) and a.flags.c_contiguous and a.dtype in (np.float64, np.int64, np.bool_)
            for a in state)
        by_python.reset(errors[0])
        expected = np.array([by_python.update(e).copy() for e in errors])
        record = np.empty_like(errors)
        run(cls.kernel_update, cls.kernel_reset, state, errors, np.zeros(3), record)
        assert np.array_equal(record, expected), name
        for field in ("error_rate", "error_accel", "sliding", "gain"):
            a, b = getattr(by_python.diagnostics, field), getattr(by_kernel.diagnostics, field)
            assert np.array_equal(a, b, equal_nan=True), (name, field)
    from gateway.controllers.base import Controller
    assert Controller.kernel_update is None and Controller.kernel_reset is None
