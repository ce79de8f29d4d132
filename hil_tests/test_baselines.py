"""The three baseline laws (gateway/controllers/pid.py, tsmc.py, afsmc.py): sign, finiteness, bounds of the
integral / adaptive states, reset, known answers, registry and search spaces, and a closed loop on S1."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.controllers import afsmc as afsmc_mod
from gateway.controllers import pid as pid_mod
from gateway.controllers import tsmc as tsmc_mod
from gateway.controllers.afsmc import CENTRES, fuzzy_basis
from gateway.controllers.base import ControllerDiagnostics, list_controllers, load_gains, make_controller
from gateway.controllers.tsmc import ntsm_surface

T = 1e-3
LAWS = ("pid", "tsmc", "afsmc")
MODULES = {"pid": pid_mod, "tsmc": tsmc_mod, "afsmc": afsmc_mod}

# Gains for the logic tests, independent of the gain files (which the tuner rewrites).
TEST_GAINS = {
    "pid": {"kp": 30.0, "ki": 1000.0, "kd": 0.01, "hosm_lipschitz": 20.0},
    "tsmc": {"c": 30.0, "beta": 300.0, "g_hat": 1e5, "k_switch": 0.03, "phi": 0.3, "k_int": 10.0,
             "hosm_lipschitz": 20.0},
    "afsmc": {"lambda": 60.0, "s_scale": 100.0, "k_fuzzy": 0.01, "gamma": 1.0, "leakage": 0.1,
              "hosm_lipschitz": 20.0},
}


def make(name, **common):
    return make_controller(name, {"common": {**TEST_GAINS[name], **common}}, T)


def state_bound_ok(ctrl) -> bool:
    """The law's bounded state is within its bound: |u_int| <= integral_limit, |theta| <= theta_max."""
    if ctrl.name == "afsmc":
        return bool(np.all(np.abs(ctrl.theta) <= ctrl.params["theta_max"][:, None] + 1e-15))
    return all(abs(x) <= lim + 1e-15 for x, lim in zip(ctrl.integral, ctrl.params["integral_limit"]))


# ---------------------------------------------------------------- registry, gain files, search spaces
def test_registry_lists_the_baselines_and_their_gain_files_build():
    names = list_controllers()
    for name in LAWS:
        assert name in names
        ctrl = make_controller(name, load_gains(name), T)
        assert ctrl.name == name and isinstance(ctrl.diagnostics, ControllerDiagnostics)
        ctrl.reset(np.zeros(3))
        u = ctrl.update(np.array([1e-3, -1e-3, 0.0]))
        assert u.shape == (3,) and np.all(np.isfinite(u))


@pytest.mark.parametrize("name", LAWS)
def test_search_space_follows_the_tuner_convention(name):
    mod = MODULES[name]
    space, fixed = mod.SEARCH_SPACE, mod.SEARCH_FIXED
    assert 6 <= len(space) <= 12
    base = load_gains(name)
    for key, (lo, hi, scale) in space.items():
        section, gain = key.split(".")
        assert section in ("common", "boom", "arm", "bucket") and gain in mod.DEFAULTS
        assert scale in ("lin", "log", "int", "logint") and hi > lo and (scale == "lin" or lo > 0)
        # the first gains lie inside the box (the tuner may start anywhere in it)
        value = base.get(section, {}).get(gain, base["common"].get(gain))
        assert lo <= value <= hi, (key, value)
    from gateway.controllers.fo_astsmc import SEARCH_SPACE as FO_SPACE
    assert space["common.hosm_lipschitz"][:2] == FO_SPACE["common.hosm_lipschitz"][:2]   # the same L range for every law
    for key in fixed:
        assert key.split(".")[1] in mod.DEFAULTS
    # a candidate at the box's corners builds (the tuner's gains are always accepted)
    for corner in (0, 1):
        g = {"common": {}, "boom": {}, "arm": {}, "bucket": {}}
        for key, value in fixed.items():
            s, k = key.split(".")
            g[s][k] = value
        for key, (lo, hi, _) in space.items():
            s, k = key.split(".")
            g[s][k] = hi if corner else lo
        ctrl = make_controller(name, {**base, **{s: {**base.get(s, {}), **g[s]} for s in g}}, T)
        ctrl.reset(np.zeros(3))
        assert np.all(np.isfinite(ctrl.update(np.array([1e-3, 2e-3, -1e-3]))))


# ---------------------------------------------------------------- sign, finiteness, bounds, reset
@pytest.mark.parametrize("name", LAWS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_sign_lagging_cylinder_gets_pushed_forward(name, sign):
    """e = y_ref - y > 0: the cylinder lags, the command must be positive (extend), and vice versa."""
    ctrl = make(name)
    e = sign * np.array([2e-3, 1e-3, 5e-3])
    ctrl.reset(e)
    for _ in range(200):
        u = ctrl.update(e).copy()
        assert np.all(np.sign(u) == sign)
        if name != "pid":
            assert np.all(np.sign(ctrl.diagnostics.sliding) == sign)


@pytest.mark.parametrize("name", LAWS)
@settings(max_examples=25, deadline=None)
@given(e0=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
       errors=st.lists(st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3), min_size=1, max_size=150))
def test_update_is_finite_and_bounded_on_random_errors(name, e0, errors):
    ctrl = make(name)
    ctrl.reset(np.array(e0))
    for e in errors:
        u = ctrl.update(np.array(e))
        assert u.shape == (3,) and np.all(np.isfinite(u))
        d = ctrl.diagnostics
        assert np.all(np.isfinite(d.error_rate)) and np.all(np.isfinite(d.error_accel))
        assert state_bound_ok(ctrl)


@pytest.mark.parametrize("name", LAWS)
def test_bounded_states_saturate_under_a_large_sustained_error(name):
    """A sustained 10 cm error for 5 s winds the integral / adaptation up to its bound, not beyond."""
    extra = {"pid": {"integral_limit": 0.4}, "tsmc": {"integral_limit": 0.4, "k_int": 50.0},
             "afsmc": {"theta_max": 0.4, "gamma": 50.0, "leakage": 0.0}}[name]
    ctrl = make(name, **extra)
    rng = np.random.default_rng(3)
    e = np.array([0.1, -0.1, 0.1])
    ctrl.reset(e)
    for _ in range(5000):
        u = ctrl.update(e + 1e-4 * rng.standard_normal(3))
        assert np.all(np.isfinite(u)) and state_bound_ok(ctrl)
    if name == "afsmc":
        th = ctrl.theta
        assert th[0, -1] == pytest.approx(0.4) and th[1, 0] == pytest.approx(-0.4)   # PB / NB at the box
        assert ctrl.diagnostics.gain[0] > 0.01                     # the switching gain has grown
    else:
        assert ctrl.integral == pytest.approx([0.4, -0.4, 0.4])
        before = list(ctrl.integral)
        ctrl.update(-e)                                             # the error reverses: it leaves the clamp
        ctrl.update(-e)
        assert ctrl.integral[0] < before[0] and ctrl.integral[1] > before[1]


@pytest.mark.parametrize("name", LAWS)
def test_reset_really_resets(name):
    ctrl = make(name)
    rng = np.random.default_rng(7)
    errors = [np.cumsum(rng.standard_normal((400, 3)), axis=0)[k] * 1e-4 for k in range(400)]

    def run():
        ctrl.reset(errors[0])
        out = []
        for e in errors:
            out.append(ctrl.update(e).copy())
        d = ctrl.diagnostics
        return np.array(out), d.error_rate.copy(), d.sliding.copy(), d.gain.copy()

    first = run()
    ctrl.update(np.array([0.05, -0.05, 0.05]))   # disturb the state between the runs
    second = run()
    np.testing.assert_array_equal(first[0], second[0])
    for a, b in zip(first[1:], second[1:]):
        np.testing.assert_array_equal(a, b)
    assert not np.all(first[0] == 0.0)


# ---------------------------------------------------------------- PID known answers
def test_pid_p_only_is_kp_times_e_and_integral_is_explicit_euler():
    ctrl = make("pid", kp=40.0, ki=0.0, kd=0.0)
    ctrl.reset(np.zeros(3))
    rng = np.random.default_rng(0)
    for _ in range(100):
        e = rng.uniform(-0.01, 0.01, 3)
        assert ctrl.update(e) == pytest.approx(40.0 * e, rel=1e-15, abs=1e-18)
    assert np.all(np.isnan(ctrl.diagnostics.sliding)) and np.all(np.isnan(ctrl.diagnostics.gain))
    ctrl = make("pid", kp=0.0, ki=200.0, kd=0.0)
    e = np.array([1e-3, -2e-3, 0.5e-3])
    ctrl.reset(e)
    for n in range(1, 51):
        u = ctrl.update(e)
        assert u == pytest.approx(200.0 * T * e * (n - 1), rel=1e-12, abs=1e-15)   # state before increment


def test_pid_derivative_term_uses_the_hosm_rate():
    """kd only, on a ramp e = v t: u = kd z1 exactly, and z1 -> v to within the sampled differentiator's
    accuracy, of order L T^2 (2e-5 m/s for L = 20 m/s^3; 2 L T^2 allowed)."""
    v = np.array([0.01, -0.02, 0.005])
    ctrl = make("pid", kp=0.0, ki=0.0, kd=0.5)
    ctrl.reset(np.zeros(3))
    for k in range(2000):
        u = ctrl.update(v * k * T)
        assert u == pytest.approx(0.5 * ctrl.diagnostics.error_rate, rel=1e-15, abs=1e-18)
    assert ctrl.diagnostics.error_rate == pytest.approx(v, abs=2 * 20.0 * T * T)


# ---------------------------------------------------------------- TSMC known answers
def test_ntsm_surface_formula():
    assert ntsm_surface(0.01, -0.2, 100.0) == pytest.approx(0.01 - 0.2 ** (5 / 3) / 100.0, rel=1e-14)
    assert ntsm_surface(-0.02, 0.5, 10.0, 7, 5) == pytest.approx(-0.02 + 0.5 ** 1.4 / 10.0, rel=1e-14)
    assert ntsm_surface(0.03, 0.0, 1.0) == 0.03
    # on s = 0: sigma' = -(beta sigma)^(q/p) sgn(sigma)
    beta, sigma = 50.0, 0.004
    assert ntsm_surface(sigma, -(beta * sigma) ** 0.6, beta) == pytest.approx(0.0, abs=1e-15)


def test_tsmc_command_matches_its_equations():
    """One law step recomputed by hand from the diagnostics (z1, z2): s, u_eq, sat, u_int."""
    g = dict(c=20.0, beta=50.0, g_hat=2000.0, k_switch=0.2, phi=0.01, k_int=5.0)
    ctrl = make("tsmc", **g)
    rng = np.random.default_rng(1)
    ctrl.reset(np.zeros(3))
    integral = np.zeros(3)
    for _ in range(300):
        e = 1e-3 * rng.standard_normal(3)
        u = ctrl.update(e).copy()
        z1, z2 = ctrl.diagnostics.error_rate, ctrl.diagnostics.error_accel
        sigma, sd = z1 + g["c"] * e, z2 + g["c"] * z1
        s = np.array([ntsm_surface(a, b, g["beta"]) for a, b in zip(sigma, sd)])
        sat = np.clip(s / g["phi"], -1.0, 1.0)
        u_eq = (g["beta"] * 0.6 * np.abs(sd) ** (1 / 3) * np.sign(sd) + g["c"] * z2) / g["g_hat"]
        assert ctrl.diagnostics.sliding == pytest.approx(s, rel=1e-12, abs=1e-15)
        assert u == pytest.approx(u_eq + g["k_switch"] * sat + integral, rel=1e-9, abs=1e-12)
        integral = np.clip(integral + T * g["k_int"] * sat, -1.0, 1.0)
        assert ctrl.integral == pytest.approx(list(integral), rel=1e-9, abs=1e-12)
    assert np.all(np.isnan(ctrl.diagnostics.gain))


def test_tsmc_rejects_invalid_exponents_and_limits():
    for bad in ({"p": 4, "q": 3}, {"p": 7, "q": 3}, {"p": 3, "q": 3}, {"p": 5.5, "q": 3},
                {"integral_limit": 1.5}, {"phi": 0.0}, {"k_int": -1.0}):
        with pytest.raises(ValueError):
            make("tsmc", **bad)
    make("tsmc", p=7, q=5)


# ---------------------------------------------------------------- AFSMC known answers
def test_fuzzy_memberships_shape():
    xi0 = fuzzy_basis(0.0)
    assert sum(xi0) == pytest.approx(1.0, rel=1e-14)
    # at x = 0: Gaussians of width 1/3 at spacing 1/3: exp(-j^2/2) / sum
    raw = [math.exp(-0.5 * j * j) for j in (-3, -2, -1, 0, 1, 2, 3)]
    assert xi0 == pytest.approx([r / sum(raw) for r in raw], rel=1e-12)
    for x in np.linspace(-1.0, 1.0, 41):
        xi = fuzzy_basis(float(x))
        assert sum(xi) == pytest.approx(1.0, rel=1e-14) and min(xi) > 0.0
        assert fuzzy_basis(float(-x)) == pytest.approx(xi[::-1], rel=1e-12)      # symmetric rule base
    for j, cj in enumerate(CENTRES):                        # each rule peaks at its own centre
        assert int(np.argmax(fuzzy_basis(cj))) == j
    assert fuzzy_basis(3.0) == fuzzy_basis(1.0)             # the universe is clipped to [-1, 1]
    assert fuzzy_basis(-7.0) == fuzzy_basis(-1.0)
    out = [float(np.dot(CENTRES, fuzzy_basis(x))) for x in np.linspace(-1.0, 1.0, 201)]
    assert np.all(np.diff(out) > 0.0)                                            # monotone switching curve


def test_afsmc_output_is_the_defuzzified_rule_base():
    """gamma = 0 (no adaptation): u = theta0 . xi(s / s_scale), theta0 = k_fuzzy * centres, s from z1, z2."""
    lam, scale, k = 10.0, 0.5, 0.2
    ctrl = make("afsmc", **{"lambda": lam, "s_scale": scale, "k_fuzzy": k, "gamma": 0.0})
    ctrl.reset(np.zeros(3))
    rng = np.random.default_rng(2)
    for _ in range(300):
        e = 3e-3 * rng.standard_normal(3)
        u = ctrl.update(e).copy()
        d = ctrl.diagnostics
        s = d.error_accel + 2 * lam * d.error_rate + lam * lam * e
        assert d.sliding == pytest.approx(s, rel=1e-12, abs=1e-12)
        want = [k * float(np.dot(CENTRES, fuzzy_basis(si / scale))) for si in s]
        assert u == pytest.approx(want, rel=1e-12, abs=1e-15)
    np.testing.assert_array_equal(ctrl.theta, ctrl.theta0)
    assert ctrl.diagnostics.gain == pytest.approx([k] * 3)


def test_afsmc_adaptation_step_and_leakage():
    """theta' = gamma s xi(s) - leakage (theta - theta0): one Euler step by hand, then pure leakage."""
    gamma, leak = 2.0, 5.0
    ctrl = make("afsmc", gamma=gamma, leakage=leak)
    ctrl.reset(np.zeros(3))
    e = np.array([2e-4, -1e-4, 5e-5])
    th_before = ctrl.theta
    ctrl.update(e)
    s = ctrl.diagnostics.sliding.copy()
    xi = np.array([fuzzy_basis(si / 100.0) for si in s])
    want = th_before + T * (gamma * s[:, None] * xi - leak * (th_before - ctrl.theta0))
    assert ctrl.theta == pytest.approx(want, rel=1e-12, abs=1e-15)
    # zero error from a zero start keeps s = 0: theta relaxes to theta0 as (1 - leak T)^n
    ctrl.reset(np.zeros(3))
    offset = np.full((3, 7), 0.05)
    ctrl._th = [list(r) for r in ctrl.theta0 + offset]
    for _ in range(200):
        ctrl.update(np.zeros(3))
    assert ctrl.theta - ctrl.theta0 == pytest.approx(offset * (1 - leak * T) ** 200, rel=1e-9)


def test_afsmc_rejects_invalid_gains():
    for bad in ({"theta_max": 0.005}, {"leakage": -1.0}, {"gamma": -1.0}, {"s_scale": 0.0}):
        with pytest.raises(ValueError):
            make("afsmc", **bad)


# ---------------------------------------------------------------- closed loop
@pytest.mark.parametrize("name", LAWS)
def test_closed_loop_s1_runs_to_the_end_with_finite_metrics(name):
    """The real plant, bus-free (exhil.running.sim), the default gain file, S1: about 3 s per law."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate

    r = simulate(RunConfig(scenario="s1", controller=name))
    m = r.metrics
    assert m["samples"] == len(r.t) > 20000
    values = [m["average"]["rmse_mm"], m["average"]["maxe_mm"]] + \
        [m["joints"][j][k] for j in ("boom", "arm", "bucket") for k in ("rmse_mm", "maxe_mm")]
    assert all(math.isfinite(v) for v in values)
    assert np.all(np.isfinite(r.command))
    # stable and sensible (first gains: about 0.03 mm; a re-tuned file should stay well below this)
    assert m["average"]["rmse_mm"] < 5.0
    assert r.saturated.mean() < 0.02
