"""The plant linearised numerically, against the paper's third-order model (Zhou et al. 2025, Eq. 7).

Pure math, no I/O, no clock. docs/plant-validation.md explains the comparison and gives the figures;
hil_tests/test_plant_validation.py checks it.

- `moving_point(plant, positions, velocities)`: a state of the nonlinear plant in steady motion at a
  pose (each cylinder at its given speed, valves held open): the operating point of a dig cycle.
- `numerical_mode(plant, z, joint)`: the Jacobian of the plant's own continuous right-hand side
  (`ExcavatorPlant.derivatives`, the equations `advance` integrates) by central differences, for one
  cylinder's states (joint angle and rate, cap and rod pressure) with the other two joints and the
  spools held; its oscillatory eigenvalue pair is the hydraulic mode: natural frequency and damping.
- `eq7_model(plant, z, joint)`: the paper's a3..a0, b0 built from the machine's parameters at the same
  point (areas, volumes, oil stiffness, effective mass, friction, valve coefficients), not from the
  Jacobian. `printed=True` takes V = V1 + V2 as the paper defines it; the default takes the
  equivalent V and K_ce at the pose, which are exactly the paper's when the chambers are equal
  (V1 = V2 = V/2) and account for unequal chambers otherwise (docs/plant-validation.md).
- `bode(...)`: frequency responses of both, spool position -> cylinder position.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from plant_server import hydraulics as hy


class Mode(NamedTuple):
    natural_frequency: float     # rad/s
    damping: float               # -
    eigenvalues: np.ndarray


class Eq7(NamedTuple):
    a3: float
    a2: float
    a1: float
    a0: float
    b0: float                    # flow gain K_sv: m^3/s per unit spool opening (input x_v, not volts)
    natural_frequency: float     # rad/s: sqrt(a1 / a3) (a0 ~ 0)
    damping: float               # a2 / (2 sqrt(a1 a3))
    parts: dict                  # the parameters it was built from


def moving_point(plant, positions, velocities, *, settle: float = 0.4, dt: float = 0.001, iterations: int = 40):
    """A state in steady motion through `positions` (m) at `velocities` (m/s), valves held open: the
    plant is reset upstream of the pose and driven there open loop, at commands found by secant
    iterations on whole runs (from the static orifice law's guess), until each cylinder arrives at
    its speed within 2 %. Returns (state vector, commands); the speeds reached are
    plant.state.velocities."""
    from gateway.feedforward import VelocityFeedforward
    positions = np.asarray(positions, float)
    velocities = np.asarray(velocities, float)
    start = np.clip(positions - velocities * settle, 0.02 * plant.strokes, 0.98 * plant.strokes)

    def speeds(u):
        plant.reset(start)
        for _ in range(int(round(settle / dt))):
            st = plant.step(dt, u)
        return st.velocities.copy()

    u = np.clip(np.array(VelocityFeedforward(plant.machine).command(velocities)), -0.95, 0.95)
    v = speeds(u)
    u_prev = v_prev = None
    for _ in range(iterations):
        if np.all(np.abs(v - velocities) <= 0.02 * np.abs(velocities) + 2e-4):
            break
        new = u.copy()
        for j in range(3):
            if u_prev is not None and abs(v[j] - v_prev[j]) > 1e-6:
                new[j] = u[j] + (velocities[j] - v[j]) * (u[j] - u_prev[j]) / (v[j] - v_prev[j])
            elif abs(v[j]) > 1e-5:
                new[j] = u[j] * velocities[j] / v[j]
            else:
                new[j] = u[j] + 0.1 * np.sign(velocities[j])
        u_prev, v_prev = u, v
        u = np.clip(new, -0.95, 0.95)
        v = speeds(u)
    return plant.state_vector(), u


def equal_volume_position(plant, joint: int) -> float:
    """The cylinder position at which its two chambers hold the same volume (Eq. 3's assumption)."""
    c = plant._cyl
    a1, a2 = c[hy.CY_A1, joint], c[hy.CY_A2, joint]
    return (c[hy.CY_V0R, joint] - c[hy.CY_V0C, joint] + a2 * c[hy.CY_STROKE, joint]) / (a1 + a2)


def _subset(joint: int) -> list[int]:
    return [hy.Z_THETA + joint, hy.Z_OMEGA + joint, hy.Z_P1 + joint, hy.Z_P2 + joint]


def locked_derivatives(plant, z, joint: int, u) -> np.ndarray:
    """d(theta, omega, p1, p2)/dt of one cylinder with the other two joints locked (at rest where
    they are), from the plant's own right-hand side: it gives M^-1 q (q the generalised forces:
    hydraulics, friction, gravity, Coriolis); locked, joint i's acceleration is q_i / M_ii."""
    zz = np.array(z, float)
    for j in range(3):
        if j != joint:
            zz[hy.Z_OMEGA + j] = 0.0
    d = plant.derivatives(zz, u)
    theta = zz[hy.Z_THETA:hy.Z_THETA + 3]
    mass = plant.mass_matrix(theta)
    q = mass @ d[hy.Z_OMEGA:hy.Z_OMEGA + 3]
    out = d[_subset(joint)].copy()
    out[1] = q[joint] / mass[joint, joint]
    return out


def jacobian(plant, z, joint: int, u=None) -> tuple[np.ndarray, np.ndarray]:
    """(A (4, 4), B (4,)): d(theta, omega, p1, p2)/dt of one cylinder (the other joints locked)
    against those states and against its spool position, by central differences of the plant's
    right-hand side."""
    u = np.zeros(3) if u is None else np.asarray(u, float)
    idx = _subset(joint)
    steps = [1e-7, 1e-6, 1e2, 1e2]
    a = np.zeros((4, 4))
    for c, (k, h) in enumerate(zip(idx, steps)):
        zp = np.array(z, float)
        zm = np.array(z, float)
        zp[k] += h
        zm[k] -= h
        a[:, c] = (locked_derivatives(plant, zp, joint, u) - locked_derivatives(plant, zm, joint, u)) / (2.0 * h)
    zp = np.array(z, float)
    zm = np.array(z, float)
    zp[hy.Z_X + joint] += 1e-6
    zm[hy.Z_X + joint] -= 1e-6
    b = (locked_derivatives(plant, zp, joint, u) - locked_derivatives(plant, zm, joint, u)) / 2e-6
    return a, b


def coupled_modes(plant, z) -> list[Mode]:
    """The three hydraulic modes of the whole linkage (no joint locked): the oscillatory eigenvalue
    pairs of the 12 states (angles, rates, cap and rod pressures), spools held."""
    idx = [k for j in range(3) for k in _subset(j)]
    u = np.zeros(3)
    a = np.zeros((12, 12))
    for c, k in enumerate(idx):
        h = 1e-7 if k < hy.Z_OMEGA else (1e-6 if k < hy.Z_P1 else 1e2)
        zp = np.array(z, float)
        zm = np.array(z, float)
        zp[k] += h
        zm[k] -= h
        a[:, c] = (plant.derivatives(zp, u)[idx] - plant.derivatives(zm, u)[idx]) / (2.0 * h)
    ev = np.linalg.eigvals(a)
    osc = sorted((e for e in ev if e.imag > 1e-6), key=abs)
    return [Mode(abs(e), -e.real / abs(e), ev) for e in osc]


def numerical_mode(plant, z, joint: int) -> Mode:
    a, _ = jacobian(plant, z, joint)
    ev = np.linalg.eigvals(a)
    osc = [e for e in ev if e.imag > 1e-6]
    if not osc:
        raise ValueError(f"no oscillatory mode for joint {joint}: eigenvalues {ev}")
    e = max(osc, key=lambda e: abs(e))
    return Mode(abs(e), -e.real / abs(e), ev)


def _state_at(plant, z):
    """Geometry, volumes and pressures of each cylinder at state z."""
    theta = np.asarray(z[hy.Z_THETA:hy.Z_THETA + 3], float)
    y = plant.linkage.cylinder_positions(theta)
    r = plant.linkage.length_ratios(theta)
    return theta, y, r


def eq7_model(plant, z, joint: int, *, printed: bool = False, gamma_as_printed: bool = False) -> Eq7:
    """The paper's Eq. 7 coefficients for one cylinder at state z, from the machine's parameters.

    gamma = A2 / A1: with it the paper's Eq. 3 follows from the two chamber equations; its text says
    A1 / A2 (`gamma_as_printed`), which does not (docs/plant-validation.md)."""
    cyl, par = plant._cyl, plant._par
    i = joint
    theta, y, r = _state_at(plant, z)
    a1 = cyl[hy.CY_A1, i]
    a2 = cyl[hy.CY_A2, i]
    gamma = a1 / a2 if gamma_as_printed else a2 / a1
    beta = par[hy.P_BETA]
    # chamber volumes at the pose (and a hose's compliance as extra volume at the oil's modulus)
    v1 = max(cyl[hy.CY_V0C, i] + a1 * y[i], par[hy.P_VMINF] * cyl[hy.CY_V0C, i]) + beta * cyl[hy.CY_CH1, i]
    v2 = (max(cyl[hy.CY_V0R, i] + a2 * (cyl[hy.CY_STROKE, i] - y[i]), par[hy.P_VMINF] * cyl[hy.CY_V0R, i])
          + beta * cyl[hy.CY_CH2, i])
    # effective mass at the cylinder with the other joints held: M_ii / r_i^2
    m = plant.mass_matrix(theta)[i, i] / r[i] ** 2
    # viscous friction: the friction law's slope at the cylinder's speed
    v = r[i] * z[hy.Z_OMEGA + i]
    bp = max(hy.friction(v, cyl[hy.CY_FC, i], cyl[hy.CY_FS, i], cyl[hy.CY_VS, i], cyl[hy.CY_BV, i],
                         cyl[hy.CY_VT, i])[1], 0.0)
    # load stiffness: the gravity load and the lever ratio's change with the pose, per metre of stroke
    k_l = _load_stiffness(plant, theta, z, i)
    # valve: chamber conductances g1 = -dQ1/dp1, g2 = dQ2/dp2, flow gain dQ/dx, at the point
    x = z[hy.Z_X + i]
    ps, p1, p2 = z[hy.Z_PS], z[hy.Z_P1 + i], z[hy.Z_P2 + i]
    g1, g2, q1x, q2x = _valve_coefficients(plant, i, x, ps, p1, p2)
    c_int = cyl[hy.CY_CINT, i]
    c_ext = cyl[hy.CY_CEXT, i]
    if printed:
        v_eq = v1 + v2
        kc = (g1 + gamma**2 * g2) / (1.0 + gamma**2) ** 2
    else:
        # equal stiffness: 2 (1 + gamma^2) beta A1^2 / V = beta (A1^2 / V1 + A2^2 / V2)
        kappa = (a1 * a1 / v1 + a2 * a2 / v2) / (a1 * a1)       # = 2 (1 + gamma^2) / V
        v_eq = 2.0 * (1.0 + gamma**2) / kappa
        # equal dissipation of the conductances in the hydraulic mode
        kc = (a1 * a1 * g1 / (v1 * v1) + a2 * a2 * g2 / (v2 * v2)) / (a1 * a1 * kappa * kappa)
    # cylinder leakage on p_L: internal leakage across the piston, external from both chambers
    ctp = (c_int * (1.0 + gamma) ** 2 + c_ext * (1.0 + gamma**2)) / (1.0 + gamma**2) ** 2
    kce = kc + ctp
    h = v_eq / (2.0 * (1.0 + gamma**2) * beta)
    a3 = h * m / a1
    a2c = h * bp / a1 + m * kce / a1
    a1c = a1 + h * k_l / a1 + bp * kce / a1
    a0 = k_l * kce / a1
    ksv = (q1x + gamma * q2x) / (1.0 + gamma**2)
    wn = math.sqrt(a1c / a3)
    zeta = a2c / (2.0 * math.sqrt(a1c * a3))
    parts = {"A1": a1, "gamma": gamma, "V1": v1, "V2": v2, "V": v_eq, "beta": beta, "m_t": m, "B_p": bp,
             "K_L": k_l, "K_c": kc, "C_tp": ctp, "K_ce": kce, "K_sv": ksv, "velocity": v}
    return Eq7(a3, a2c, a1c, a0, ksv, wn, zeta, parts)


def _load_stiffness(plant, theta, z, i: int) -> float:
    """-d(generalised force)/dy of the mechanics at the pose, other joints held: gravity's and the
    piston force's lever (F dr/dtheta) change with the joint angle, per metre of this cylinder."""
    cyl = plant._cyl
    p1, p2 = z[hy.Z_P1 + i], z[hy.Z_P2 + i]
    force = cyl[hy.CY_A1, i] * p1 - cyl[hy.CY_A2, i] * p2

    def torque(t):
        th = theta.copy()
        th[i] = t
        r = plant.linkage.length_ratios(th)[i]
        return force * r - plant.gravity_torques(th)[i]

    d = 1e-6
    dtau = (torque(theta[i] + d) - torque(theta[i] - d)) / (2.0 * d)
    r = plant.linkage.length_ratios(theta)[i]
    return -dtau / (r * r)


def _valve_coefficients(plant, i: int, x: float, ps: float, p1: float, p2: float):
    """(g1, g2, dQ1/dx, dQ2/dx): the cap chamber's inflow conductance -dQ1/dp1, the rod chamber's
    outflow conductance dQ2/dp2 (Q2 leaving it), and the flow gains on the spool position."""
    cyl, par = plant._cyl, plant._par
    kv = par[hy.P_KV] * cyl[hy.CY_KVS, i]

    def flows(x, p1, p2):
        if par[hy.P_VALVEX] > 0.0:
            q = hy.valve_flows_ext(x, ps, p1, p2, par[hy.P_PT], kv, par[hy.P_PLAM], par[hy.P_EPS], par,
                                   cyl[hy.CY_RL, i])
        else:
            q = hy.valve_flows(x, ps, p1, p2, par[hy.P_PT], kv, par[hy.P_PLAM], par[hy.P_EPS])
        q_pa, q_at, q_pb, q_bt = q[:4]
        return q_pa - q_at, q_bt - q_pb

    dp = 1e2
    g1 = -(flows(x, p1 + dp, p2)[0] - flows(x, p1 - dp, p2)[0]) / (2.0 * dp)
    g2 = (flows(x, p1, p2 + dp)[1] - flows(x, p1, p2 - dp)[1]) / (2.0 * dp)
    dx = 1e-6
    q1x = (flows(x + dx, p1, p2)[0] - flows(x - dx, p1, p2)[0]) / (2.0 * dx)
    q2x = (flows(x + dx, p1, p2)[1] - flows(x - dx, p1, p2)[1]) / (2.0 * dx)
    return g1, g2, q1x, q2x


def bode(plant, z, joint: int, frequencies_hz, model: Eq7 | None = None):
    """Frequency responses spool position -> cylinder position (m per unit opening): the numerically
    linearised plant's and Eq. 7's. Returns (plant (n,) complex, eq7 (n,) complex)."""
    a, b = jacobian(plant, z, joint)
    theta = np.asarray(z[hy.Z_THETA:hy.Z_THETA + 3], float)
    r = plant.linkage.length_ratios(theta)[joint]
    c = np.array([r, 0.0, 0.0, 0.0])                 # y = r theta (small signal)
    model = model or eq7_model(plant, z, joint)
    out_p, out_m = [], []
    for f in frequencies_hz:
        s = 2j * math.pi * f
        out_p.append(c @ np.linalg.solve(s * np.eye(4) - a, b))
        out_m.append(model.b0 / (model.a3 * s**3 + model.a2 * s**2 + model.a1 * s + model.a0))
    return np.array(out_p), np.array(out_m)


def damped_modes(y, dt: float, order: int = 8):
    """Damped exponentials in a free decay, by the matrix pencil method (Hua & Sarkar 1990): the
    signal's Hankel matrix, its `order` strongest singular vectors, the pencil's eigenvalues z,
    s = ln(z) / dt, and each mode's amplitude by least squares. Returns (s (order,), amplitudes)."""
    y = np.asarray(y, float)
    n = len(y)
    cols = n // 3
    hank = np.lib.stride_tricks.sliding_window_view(y, cols + 1)
    _, _, vt = np.linalg.svd(hank, full_matrices=False)
    v = vt[:order].T
    z = np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:])
    powers = z[None, :] ** np.arange(n)[:, None]
    amp = np.linalg.lstsq(powers, y.astype(complex), rcond=None)[0]
    return np.log(z) / dt, amp


def ringing(times, y, cycles: float = 3.0, min_frequency: float = 2.0) -> tuple[float, float]:
    """Frequency (Hz) and damping ratio of the dominant decaying oscillation in y(t) (a ring-down):
    the strongest spectral peak above min_frequency sets the window, the first `cycles` of its cycles
    (the slow drift removed); of the damped modes there (`damped_modes`), the largest. Friction makes a
    closed valve's ringing amplitude dependent: this is the damping of the first cycles, as a
    ring-down test on a machine measures it."""
    y = np.asarray(y, float)
    t = np.asarray(times, float)
    dt = float(np.mean(np.diff(t)))
    n = len(y)
    yd = y - np.polyval(np.polyfit(t - t[0], y, 2), t - t[0])
    spec = np.fft.rfft(yd * np.hanning(n), 16 * n)        # zero-padded: the peak to a fraction of a bin
    freqs = np.fft.rfftfreq(16 * n, dt)
    look = freqs >= min_frequency
    if not np.any(look):
        raise ValueError("too short a record for the ring-down")
    f0 = float(freqs[np.flatnonzero(look)[np.argmax(np.abs(spec[look]))]])
    if f0 < 1.5 * min_frequency:
        raise ValueError(f"no ringing above {min_frequency:g} Hz (the strongest motion is slower)")
    m = min(n, max(24, int(round(cycles / f0 / dt))))
    w = y[:m] - np.polyval(np.polyfit(t[:m] - t[0], y[:m], 1), t[:m] - t[0])
    s, amp = damped_modes(w, dt)
    osc = [(abs(a), k) for k, a in enumerate(amp) if s[k].imag > 2 * math.pi * min_frequency]
    if not osc:
        raise ValueError("no oscillatory mode in the first cycles")
    sk = s[max(osc)[1]]                                  # the largest in the first cycles
    return float(sk.imag / (2 * math.pi)), float(-sk.real / abs(sk))


def closed_valve_ringing(plant, positions, joint: int, force: float, *, pulse: float = 0.01,
                         dt: float = 0.001, duration: float = 2.0):
    """A ring-down test with the valves closed: the plant at rest at `positions`, a force pulse of
    `force` N for `pulse` s on one rod, then nothing. Returns (frequency Hz, damping, the response:
    times s and that cylinder's positions m)."""
    plant.reset(positions)
    f = np.zeros(3)
    u = np.zeros(3)
    n_pulse = int(round(pulse / dt))
    ts, ys = [], []
    for k in range(int(round(duration / dt))):
        f[joint] = force if k < n_pulse else 0.0
        st = plant.step(dt, u, f)
        if k >= n_pulse:
            ts.append(st.time)
            ys.append(st.positions[joint])
    fr, zeta = ringing(ts, ys)
    return fr, zeta, np.array(ts), np.array(ys)
