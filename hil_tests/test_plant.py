"""The excavator plant model (plant_server.model / plant_server.hydraulics): known answers.

Each test checks something the rest of the project relies on: the plant holds a load at rest, moves
the right way at the speed the orifice law gives, stops at the stroke ends, shares a limited pump,
has the 80 Hz / 0.8 valve with its dead zone, couples the joints, stays stable under abuse, and its
integrator agrees with an independent stiff solver.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from exhil_lib.machine import JOINTS, load_machine
from plant_server import hydraulics as hy
from plant_server.model import ExcavatorPlant, PlantState

DT = 1e-3


@pytest.fixture(scope="module")
def machine():
    return load_machine()


@pytest.fixture(scope="module")
def plant(machine):
    return ExcavatorPlant(machine)


@pytest.fixture(scope="module")
def areas(machine):
    a1 = np.array([machine.cylinders[j].cap_area for j in JOINTS])
    a2 = np.array([machine.cylinders[j].rod_area for j in JOINTS])
    return a1, a2


def run(plant, steps, u, f=None, dt=DT):
    u = np.asarray(u, dtype=float)
    out = []
    for _ in range(steps):
        out.append(plant.step(dt, u, f))
    return out


# ------------------------------------------------------------------------------ elementary laws
def test_elementary_laws_and_their_slopes():
    p_lam = 1e5
    for dp in (-3e6, -2e5, -1e4, 0.0, 3e3, 1e5, 7e5, 3.5e6):
        phi, dphi = hy.orifice_root(dp, p_lam)
        num = (hy.orifice_root(dp + 1.0, p_lam)[0] - hy.orifice_root(dp - 1.0, p_lam)[0]) / 2.0
        assert dphi == pytest.approx(num, rel=1e-6)
        assert dphi > 0.0
    # turbulent far from zero (the rated drop: within 0.1 %), laminar slope 1/sqrt(p_lam) at zero
    assert hy.orifice_root(3.5e6, p_lam)[0] == pytest.approx(math.sqrt(3.5e6), rel=1e-3)
    assert hy.orifice_root(-3.5e6, p_lam)[0] == pytest.approx(-math.sqrt(3.5e6), rel=1e-3)
    assert hy.orifice_root(0.0, p_lam)[1] == pytest.approx(1.0 / math.sqrt(p_lam))

    for v in (-0.3, -4e-3, -2e-4, 0.0, 1e-4, 3e-3, 0.02, 0.5):
        f, df = hy.friction(v, 350.0, 500.0, 0.005, 3000.0, 1e-3)
        ref = (350.0 + 150.0 * math.exp(-(v / 0.005) ** 2)) * math.tanh(v / 1e-3) + 3000.0 * v
        assert f == pytest.approx(ref, rel=1e-12, abs=1e-9)
        num = (hy.friction(v + 1e-8, 350.0, 500.0, 0.005, 3000.0, 1e-3)[0]
               - hy.friction(v - 1e-8, 350.0, 500.0, 0.005, 3000.0, 1e-3)[0]) / 2e-8
        assert df == pytest.approx(num, rel=1e-5, abs=1e-3)

    # relief: closed well below cracking, the whole pump flow at cracking + override
    q_pump, p_crack, override = 6.25e-4, 1.5e7, 5e5
    k = q_pump / override
    assert hy.relief_flow(p_crack - 10 * override, p_crack, k, 0.05 * override)[0] < 1e-4 * q_pump
    full = hy.relief_flow(p_crack + override, p_crack, k, 0.05 * override)[0]
    assert full == pytest.approx(q_pump, rel=2e-3)

    # dead zone: zero inside, linear outside, full opening kept, saturated
    assert hy.dead_zone(0.0099, 0.01) == 0.0
    assert hy.dead_zone(-0.01, 0.01) == 0.0
    assert hy.dead_zone(0.5, 0.01) == pytest.approx(0.49 / 0.99)
    assert hy.dead_zone(1.0, 0.01) == 1.0
    assert hy.dead_zone(-3.0, 0.01) == -1.0


# ------------------------------------------------------------------------------ rigid body
def _com_kinematics(machine, theta):
    """Centres of mass (3, 2) and absolute link angles (3,), straight from the TOML description."""
    g = machine.linkage_geometry
    a = np.cumsum(theta)
    origins = [np.zeros(2)]
    origins.append(origins[0] + g.boom_length * np.array([math.cos(a[0]), math.sin(a[0])]))
    origins.append(origins[1] + g.arm_length * np.array([math.cos(a[1]), math.sin(a[1])]))
    coms = []
    for i, j in enumerate(JOINTS):
        cx, cz = machine.links[j].com
        c, s = math.cos(a[i]), math.sin(a[i])
        coms.append(origins[i] + np.array([c * cx - s * cz, s * cx + c * cz]))
    return np.array(coms), a


def _mass_matrix_fd(machine, theta, h=1e-6):
    """M = sum m J_v' J_v + I J_w' J_w, the Jacobians by central differences."""
    theta = np.asarray(theta, float)
    jv = np.zeros((3, 2, 3))
    jw = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        cp, ap = _com_kinematics(machine, theta + d)
        cm, am = _com_kinematics(machine, theta - d)
        jv[:, :, k] = (cp - cm) / (2 * h)
        jw[:, k] = (ap - am) / (2 * h)
    m = np.zeros((3, 3))
    for i, j in enumerate(JOINTS):
        link = machine.links[j]
        m += link.mass * jv[i].T @ jv[i] + link.inertia * np.outer(jw[i], jw[i])
    return m


def test_rigid_body_matches_an_independent_lagrangian(machine, plant):
    """M(theta), G(theta) and the Coriolis/centrifugal terms against finite differences of the
    kinetic and potential energy built from the TOML's link frames."""
    rng = np.random.default_rng(1)
    grav = machine.gravity
    for _ in range(4):
        y = rng.uniform(0.0, 1.0, 3) * plant.strokes
        th = plant.joint_angles(y)
        m = plant.mass_matrix(th)
        assert np.allclose(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0.0)
        m_ref = _mass_matrix_fd(machine, th)
        assert np.allclose(m, m_ref, rtol=1e-6, atol=1e-6)

        def potential(t):
            coms, _ = _com_kinematics(machine, t)
            return sum(machine.links[j].mass * grav * coms[i, 1] for i, j in enumerate(JOINTS))

        g_ref = np.array([(potential(th + d) - potential(th - d)) / 2e-6 for d in np.eye(3) * 1e-6])
        assert np.allclose(plant.gravity_torques(th), g_ref, rtol=1e-6, atol=1e-4)

        # Christoffel symbols of the first kind from dM/dtheta
        dm = np.zeros((3, 3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-5
            dm[:, :, k] = (_mass_matrix_fd(machine, th + d) - _mass_matrix_fd(machine, th - d)) / 2e-5
        w = rng.uniform(-1.0, 1.0, 3)
        c_ref = np.array([sum(0.5 * (dm[i, j, k] + dm[i, k, j] - dm[j, k, i]) * w[j] * w[k]
                              for j in range(3) for k in range(3)) for i in range(3)])
        c = plant.bias_torques(th, w) - plant.gravity_torques(th)
        assert np.allclose(c, c_ref, rtol=1e-4, atol=1e-3)

    # coupling is there: at mid stroke the off-diagonal terms are a sizeable part of the diagonal
    m = plant.mass_matrix(plant.joint_angles(0.5 * plant.strokes))
    assert abs(m[0, 1]) > 0.2 * math.sqrt(m[0, 0] * m[1, 1])
    assert abs(m[1, 2]) > 0.2 * math.sqrt(m[1, 1] * m[2, 2])


# ------------------------------------------------------------------------------ rest
def _leakage_drift(machine, force, ps, i):
    """Drift velocity of cylinder i holding `force` with the valve centred, solved here from the
    leakage laws (null leakage of the four edges, piston leakage, external leakage)."""
    c = machine.cylinders[JOINTS[i]]
    v = machine.valves
    a1, a2 = c.cap_area, c.rod_area
    pt, pl = machine.supply.tank_pressure, v.laminar_pressure
    root = lambda dp: hy.orifice_root(dp, pl)[0]  # noqa: E731
    # conductance of one centred edge: two paths P->A->T, P->B->T, each edge half the P->T drop
    k0 = v.null_leakage_flow / (2.0 * root(0.5 * v.null_leakage_pressure_drop))

    def flows(p1):
        p2 = (a1 * p1 - force) / a2
        q1 = k0 * (root(ps - p1) - root(p1 - pt)) - c.internal_leakage * (p1 - p2) - c.external_leakage * p1
        q2 = k0 * (root(ps - p2) - root(p2 - pt)) + c.internal_leakage * (p1 - p2) - c.external_leakage * p2
        return q1, q2

    p1 = brentq(lambda p: flows(p)[0] / a1 + flows(p)[1] / a2, (force + a2 * 1e4) / a1 + 1.0, 1e9)
    return flows(p1)[0] / a1


def test_the_integrators_kinematics_are_the_linkages_to_the_bit():
    """advance takes each joint angle's sine and cosine once a substep and gives them to the lengths, the
    ratios and the mass matrix; those must be exhil_lib.linkage's and rigid_body's own values, bit for bit
    (every lockstep figure rests on it), over the strokes and beyond them."""
    from exhil_lib.linkage import cylinder_lengths, length_ratios

    for name in ("mini_excavator", "realistic"):
        m = load_machine(name)
        g = m.linkage_geometry
        plant = ExcavatorPlant(m)
        lo = plant.joint_angles(np.zeros(3))
        hi = plant.joint_angles(plant.strokes)
        rng = np.random.default_rng(7)
        for t in rng.uniform(np.minimum(lo, hi) - 0.05, np.maximum(lo, hi) + 0.05, size=(400, 3)):
            sc = (math.sin(t[0]), math.cos(t[0]), math.sin(t[1]), math.cos(t[1]), math.sin(t[2]), math.cos(t[2]))
            assert hy.lengths_and_ratios(g, *sc, t[2]) == cylinder_lengths(g, *t) + length_ratios(g, *t)
            w = rng.normal(0.0, 0.5, 3)
            assert hy.rigid_body_trig(plant._par, *sc, *w) == hy.rigid_body(plant._par, *t, *w)


POSES = [(0.1, 0.1, 0.1), (0.5, 0.5, 0.5), (0.9, 0.9, 0.9), (0.02, 0.95, 0.3), (0.97, 0.03, 0.98)]


@pytest.mark.parametrize("fractions", POSES)
def test_rest_holds_the_load_and_drifts_only_by_leakage(machine, plant, areas, fractions):
    a1, a2 = areas
    y0 = np.array(fractions) * plant.strokes
    st0 = plant.reset(y0)
    assert np.allclose(st0.positions, y0, atol=1e-9)
    assert np.all(st0.velocities == 0.0) and np.all(st0.spools == 0.0)
    static = plant.static_cylinder_forces(st0.joint_angles)
    assert np.allclose(a1 * st0.cap_pressures - a2 * st0.rod_pressures, static, rtol=1e-9, atol=1e-3)

    st = run(plant, 2000, np.zeros(3))[-1]
    drift = st.positions - y0
    expected = np.array([_leakage_drift(machine, static[i], st0.supply_pressure, i) for i in range(3)])
    assert np.allclose(plant.drift_velocities, expected, rtol=1e-3, atol=1e-9)
    assert np.all(np.abs(drift) < 0.5e-3)
    assert np.all(np.abs(drift) <= 2.0 * np.abs(expected) * 1.1 + 10e-6)
    # the pressures still hold gravity (friction at the drift speed is the only difference)
    static = plant.static_cylinder_forces(st.joint_angles)
    friction_bound = np.array([machine.cylinders[j].static_friction for j in JOINTS])
    assert np.all(np.abs(a1 * st.cap_pressures - a2 * st.rod_pressures - static) < friction_bound)
    assert np.all(np.abs(st.velocities) < 0.3e-3)


def test_reset_with_external_force_holds_it(plant, areas):
    a1, a2 = areas
    f = np.array([5000.0, -3000.0, 2000.0])  # + opposes extension: the cylinder must push harder
    st0 = plant.reset(0.5 * plant.strokes, external_forces=f)
    hold = plant.static_cylinder_forces(st0.joint_angles) + f
    assert np.allclose(a1 * st0.cap_pressures - a2 * st0.rod_pressures, hold, rtol=1e-9, atol=1e-3)
    st = run(plant, 500, np.zeros(3), f)[-1]
    assert np.all(np.abs(st.positions - st0.positions) < 0.2e-3)


def test_reset_supply_is_at_relief_and_all_pump_flow_goes_over_it(machine, plant):
    s = machine.supply
    st = plant.reset(0.5 * plant.strokes)
    assert s.relief_pressure < st.supply_pressure < s.relief_pressure + s.relief_override
    st = run(plant, 300, np.zeros(3))[-1]
    assert s.relief_pressure < st.supply_pressure < s.relief_pressure + s.relief_override
    assert st.relief_flow == pytest.approx(s.pump_flow, rel=0.01)
    # what does not go over the relief is the valves' null leakage
    assert st.pump_flow + st.relief_flow == pytest.approx(s.pump_flow, rel=1e-4)


# ------------------------------------------------------------------------------ motion
@pytest.mark.parametrize("joint", range(3))
@pytest.mark.parametrize("command", [0.5, -0.5, 0.25, -0.8])
def test_command_moves_the_cylinder_at_the_orifice_law_speed(machine, plant, joint, command):
    """Steady speed against Kv x sqrt(dp) on both metering edges at the computed load pressure."""
    c = machine.cylinders[JOINTS[joint]]
    a1, a2 = c.cap_area, c.rod_area
    y0 = plant.strokes * (0.35 if command > 0 else 0.65)
    plant.reset(y0)
    u = np.zeros(3)
    u[joint] = command
    st = run(plant, 500, u)[-1]
    v = st.velocities[joint]
    assert np.sign(v) == np.sign(command)
    assert np.sign(st.positions[joint] - y0[joint]) == np.sign(command)

    load = plant.static_cylinder_forces(st.joint_angles)[joint] + hy.friction(
        v, c.coulomb_friction, c.static_friction, c.stribeck_velocity, c.viscous_friction,
        c.friction_smoothing_velocity)[0]
    kx = machine.valves.flow_coefficient * abs(st.spools[joint])
    ps, pt = st.supply_pressure, machine.supply.tank_pressure
    if command > 0:  # P->A: A1 v = kx sqrt(ps - p1); B->T: A2 v = kx sqrt(p2 - pt)
        v_law = kx * math.sqrt((a1 * ps - a2 * pt - load) / (a1**3 + a2**3))
    else:            # P->B: A2 |v| = kx sqrt(ps - p2); A->T: A1 |v| = kx sqrt(p1 - pt)
        v_law = -kx * math.sqrt((load - a1 * pt + a2 * ps) / (a1**3 + a2**3))
    assert v == pytest.approx(v_law, rel=0.05)


@pytest.mark.parametrize("joint", range(3))
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_full_command_parks_the_cylinder_at_the_stroke_end(plant, joint, direction):
    stroke = plant.strokes[joint]
    plant.reset(0.5 * plant.strokes)
    u = np.zeros(3)
    u[joint] = direction
    states = run(plant, 5000, u)
    y = np.array([s.positions[joint] for s in states])
    end = stroke if direction > 0 else 0.0
    assert abs(y[-1] - end) < 1e-3
    assert abs(states[-1].velocities[joint]) < 1e-4
    assert y.min() > -2e-3 and y.max() < stroke + 2e-3


def test_supply_saturates_when_the_valves_ask_for_more_than_the_pump(machine, plant):
    s = machine.supply
    plant.reset(0.5 * plant.strokes)
    alone = run(plant, 400, [0.0, 1.0, 0.0])[-1]
    plant.reset(0.5 * plant.strokes)
    st = run(plant, 400, [1.0, 1.0, 1.0])[-1]
    assert st.pump_flow == pytest.approx(s.pump_flow, rel=0.01)
    assert st.relief_flow < 0.01 * s.pump_flow
    assert st.supply_pressure < 0.5 * s.relief_pressure
    # flow limited: the arm is slower when it shares the pump
    assert st.velocities[1] < 0.85 * alone.velocities[1]
    # the cap chambers cannot be above what the sagging supply gives
    assert np.all(st.cap_pressures < st.supply_pressure + 1e5)


# ------------------------------------------------------------------------------ valve
def test_spool_step_response_is_the_80hz_08_second_order(machine):
    plant = ExcavatorPlant(machine)
    plant.reset(0.5 * plant.strokes)
    wn = 2.0 * math.pi * machine.valves.natural_frequency
    zeta = machine.valves.damping_ratio
    dt = 1e-4
    u = 0.5
    target = (u - machine.valves.dead_zone) / (1.0 - machine.valves.dead_zone)
    spools = np.array([s.spools for s in run(plant, 400, [u, -u, 0.0], dt=dt)])
    x = spools[:, 0]
    t = dt * np.arange(1, 401)
    wd = wn * math.sqrt(1.0 - zeta**2)

    def unit_step(t):
        return 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))

    ref = target * unit_step(t)
    assert np.allclose(x, ref, atol=1e-9)
    # the classical figures: overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 1.5 %, 10-90 % rise ~5 ms
    overshoot = x.max() / target - 1.0
    assert overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), abs=2e-4)
    rise = t[np.argmax(x >= 0.9 * target)] - t[np.argmax(x >= 0.1 * target)]
    tf = np.linspace(0, 0.04, 400001)
    rf = unit_step(tf)
    rise_ref = tf[np.argmax(rf >= 0.9)] - tf[np.argmax(rf >= 0.1)]
    assert rise == pytest.approx(rise_ref, abs=1.5 * dt)
    assert 4e-3 < rise_ref < 6e-3
    # the opposite command gives the mirror image; full commands saturate at full travel
    assert np.array_equal(spools[:, 1], -x) and np.all(spools[:, 2] == 0.0)
    full = np.array([s.spools for s in run(plant, 300, [1.0, -1.0, 1.0], dt=dt)])
    assert full.max() == 1.0 and full.min() == -1.0


def test_command_inside_the_dead_zone_does_not_move_the_spool(plant):
    plant.reset(0.5 * plant.strokes)
    states = run(plant, 200, [0.0099, -0.0099, 0.005])
    assert all(np.all(s.spools == 0.0) for s in states)
    states = run(plant, 200, [0.02, 0.0, 0.0])
    assert states[-1].spools[0] == pytest.approx(0.01 / 0.99, rel=1e-6)


# ------------------------------------------------------------------------------ coupling
def test_moving_the_boom_loads_the_arm_and_bucket(plant, areas):
    """Arm and bucket valves shut: their cylinder forces leave the static gravity load by far more
    than at rest, i.e. the boom's acceleration reaches them through M's off-diagonal terms."""
    a1, a2 = areas
    y0 = np.array([0.3, 0.35, 0.3])

    def dynamic_part(commands):
        plant.reset(y0)
        dev, dy = [], []
        for u in commands:
            st = plant.step(DT, u)
            force = a1 * st.cap_pressures - a2 * st.rod_pressures
            dev.append(force - plant.static_cylinder_forces(st.joint_angles))
            dy.append(st.positions - y0)
        return np.abs(dev).max(axis=0), np.abs(dy).max(axis=0)

    boom = [np.array([1.0, 0.0, 0.0])] * 200 + [np.array([-1.0, 0.0, 0.0])] * 200
    moved_f, moved_y = dynamic_part(boom)
    rest_f, rest_y = dynamic_part([np.zeros(3)] * 400)
    assert moved_y[0] > 0.01                  # the boom did move (> 10 mm)
    assert np.all(moved_f[1:] > 20.0 * rest_f[1:])
    assert moved_f[1] > 2000.0 and moved_f[2] > 500.0
    assert np.all(moved_y[1:] > 1.5 * rest_y[1:])


# ------------------------------------------------------------------------------ robustness
def test_stable_under_random_aggressive_commands(machine, plant):
    rng = np.random.default_rng(7)
    strokes = plant.strokes
    plant.reset(rng.uniform(0.1, 0.9, 3) * strokes)
    steps = 20000
    y = np.empty((steps, 3))
    p = np.empty((steps, 6))
    x = np.empty((steps, 3))
    k = 0
    while k < steps:
        # segments of: one cylinder driven at full command across its stroke into the far stop (the
        # others wandering), valve chatter, white-noise commands; random rod loads throughout
        kind = rng.choice(3, p=[0.5, 0.25, 0.25])
        n = int(rng.integers(2500, 4000)) if kind == 0 else int(rng.integers(100, 500))
        f = rng.uniform(-5e3, 5e3, 3)
        u = rng.uniform(-0.3, 0.3, 3)
        i = rng.integers(3)
        u[i] = -1.0 if plant.state.positions[i] > 0.5 * strokes[i] else 1.0
        flip = int(rng.integers(2, 20))
        for j in range(min(n, steps - k)):
            if kind == 1 and j % flip == 0:
                u = rng.choice([-1.0, 1.0], 3)
            elif kind == 2:
                u = rng.uniform(-1.0, 1.0, 3)
            st = plant.step(DT, u, f)
            y[k] = st.positions
            p[k, :3] = st.cap_pressures
            p[k, 3:] = st.rod_pressures
            x[k] = st.spools
            k += 1
    assert np.all(np.isfinite(plant.state_vector()))
    assert np.all(y > -2e-3) and np.all(y < strokes + 2e-3)
    assert np.all(p >= machine.cavitation_pressure) and np.all(np.isfinite(p))
    assert np.all(np.abs(x) <= 1.0)
    # the run did exercise the stroke ends
    assert np.sum(y.min(axis=0) < 1e-3) + np.sum(y.max(axis=0) > strokes - 1e-3) >= 2


def test_integrator_agrees_with_an_independent_stiff_solver(machine):
    """20 substeps of the semi-implicit scheme per period against scipy's Radau on the same
    continuous-time equations: first-order convergence, tens of micrometres after 0.25 s."""
    u = np.array([0.6, -0.7, 0.8])
    f = np.array([0.0, 1000.0, -500.0])
    t_end = 0.25
    errors = []
    for max_substep in (100e-6, 50e-6):
        plant = ExcavatorPlant(machine, max_substep=max_substep)
        plant.reset([0.25, 0.4, 0.3])
        z0 = plant.state_vector()
        st = run(plant, int(round(t_end / DT)), u, f)[-1]
        if max_substep == 100e-6:
            atol = np.r_[1e-10 * np.ones(6), 1e-2 * np.ones(7), 1e-10 * np.ones(hy.NZ - 13)]
            sol = solve_ivp(lambda t, z: plant.derivatives(z, u, f), (0.0, t_end), z0, method="Radau",
                            rtol=1e-8, atol=atol)
            z_ref = sol.y[:, -1]
            y_ref = plant.linkage.cylinder_positions(z_ref[:3])
        errors.append((np.abs(st.positions - y_ref).max(),
                       np.abs(np.r_[st.cap_pressures, st.rod_pressures] - z_ref[6:12]).max()))
    (ey1, ep1), (ey2, ep2) = errors
    assert ey2 < 50e-6 and ep2 < 0.5e5           # default substep: < 50 um, < 0.5 bar
    assert 1.6 < ey1 / ey2 < 2.5                 # first order
    assert abs(y_ref - plant.linkage.cylinder_positions(z0[:3])).max() > 0.02  # it moved


def test_state_is_a_copy_and_time_advances(plant):
    plant.reset(0.5 * plant.strokes)
    first = plant.step(DT, [0.5, 0.0, 0.0], [0.0, 0.0, 0.0])
    kept = first.positions.copy()
    for _ in range(99):
        last = plant.step(DT, np.array([0.5, 0.0, 0.0]))
    assert isinstance(last, PlantState) and plant.state is last
    assert np.array_equal(first.positions, kept)
    assert last.time == pytest.approx(0.1, abs=1e-12)
    assert last.positions[0] > kept[0]
    assert np.allclose(last.positions, plant.linkage.cylinder_positions(last.joint_angles), atol=1e-12)
