"""Compiled kernels of the excavator plant: rigid-body linkage + three valve-controlled cylinders + supply.

Pure math, no I/O, no clock. Everything is `@njit(cache=True, nogil=True)`; `plant_server.model` packs
the machine description into two flat float64 tables (`cyl`, per cylinder, and `par`, scalars, laid out
by the index constants below) and calls `advance` once per control period. docs/plant.md gives the
equations and the integration scheme.

State vector z (NZ = 19 floats), joints ordered boom, arm, bucket:
    z[0:3]   theta     joint angles, rad (exhil_lib.linkage conventions)
    z[3:6]   omega     joint rates, rad/s
    z[6:9]   p1        cap-side chamber pressures, Pa
    z[9:12]  p2        rod-side chamber pressures, Pa
    z[12]    ps        supply pressure (pump -> valves node), Pa
    z[13:16] x         spool positions, normalised -1..1
    z[16:19] xdot      spool velocities, 1/s
  non-idealities (zero and unused while off, docs/plant.md "Non-idealities"):
    z[19:22] current   valve drivers' solenoid current (current-loop lag output), normalised
    z[22:25] play      hysteresis (play operator) output: the spool's set point, normalised
    z[25:28] bristle   LuGre bristle deflection of each cylinder's seals, m
    z[28]    engine    engine speed, rad/s
    z[29]    torque    engine torque (governor, lagged), N m
    z[30]    soil      soil in the bucket, kg
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import intrinsic

from exhil_lib import linkage
from exhil_lib.linkage import _FD_STEP, _circle_intersection, cylinder_lengths, length_ratios
from exhil_lib.jit_cache import forget_stale_caches, forget_unloadable_caches
from exhil_lib.machine import LinkageGeometry

forget_unloadable_caches(__file__)     # a cache written before a class it names moved
forget_stale_caches(__file__, linkage.__file__)     # the kernels inline the linkage's (numba sees its own file only)

# the geometry travels to the kernels as a float64 array (unboxing a 27-float NamedTuple costs ~5 us
# per call) and is rebuilt inside: keep geometry_from_array in step with LinkageGeometry's fields
N_GEOMETRY = 27
assert len(LinkageGeometry._fields) == N_GEOMETRY, "LinkageGeometry changed: update geometry_from_array"


@njit(cache=True, nogil=True)
def geometry_from_array(a):
    """LinkageGeometry(*a) inside compiled code (a: float64 array in the field order)."""
    return LinkageGeometry(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10], a[11],
                           a[12], a[13], a[14], a[15], a[16], a[17], a[18], a[19], a[20], a[21],
                           a[22], a[23], a[24], a[25], a[26])


@intrinsic
def _unmanaged(typingctx, arr):
    """The same array without its memory record: numba then counts no references to it inside a kernel
    (an atomic increment and decrement around every helper call that takes it, a third of the plant
    kernel's time). Only for an array that its caller keeps alive while the kernel runs."""
    def codegen(context, builder, signature, args):
        src = context.make_array(arr)(context, builder, value=args[0])
        dst = context.make_array(arr)(context, builder)
        context.populate_array(dst, data=src.data, shape=src.shape, strides=src.strides,
                               itemsize=src.itemsize, meminfo=None)
        return dst._getvalue()
    return arr(arr), codegen


# ---------------------------------------------------------------------------------------- layout
Z_THETA = 0
Z_OMEGA = 3
Z_P1 = 6
Z_P2 = 9
Z_PS = 12
Z_X = 13
Z_XDOT = 16
Z_CUR = 19
Z_HYS = 22
Z_BR = 25
Z_WE = 28
Z_TE = 29
Z_SOIL = 30
NZ = 31

# rows of the per-cylinder table cyl[row, joint]
CY_A1 = 0          # cap area, m^2
CY_A2 = 1          # annulus (rod-side) area, m^2
CY_STROKE = 2      # m
CY_RETRACTED = 3   # pin-to-pin length at y = 0, m
CY_V0C = 4         # cap-side dead volume, m^3
CY_V0R = 5         # rod-side dead volume, m^3
CY_FC = 6          # Coulomb friction, N
CY_FS = 7          # static (Stribeck peak) friction, N
CY_VS = 8          # Stribeck velocity, m/s
CY_BV = 9          # viscous friction, N s/m
CY_VT = 10         # tanh smoothing velocity of the friction sign, m/s
CY_CINT = 11       # internal leakage cap <-> rod, m^3/(s Pa)
CY_CEXT = 12       # external leakage of each chamber to drain, m^3/(s Pa)
CY_KVS = 13        # this valve's flow gain relative to the nominal (a valve's tolerance), -
CY_CH1 = 14        # hose compliance on the cap line: V_hose (1/beta + 1/beta_wall), m^3/Pa (0: no hose)
CY_CH2 = 15        # ... on the rod line
CY_RL = 16         # laminar resistance of each line (Hagen-Poiseuille), Pa s/m^3 (0: none)
CY_S0 = 17         # LuGre bristle stiffness sigma0, N/m (0: the smooth Stribeck law)
CY_S1 = 18         # LuGre bristle damping sigma1, N s/m
N_CY = 19

# scalar parameters par[...]
P_BETA = 0         # bulk modulus, Pa
P_KV = 1           # orifice coefficient per metering edge at full opening, m^3/(s sqrt(Pa))
P_PLAM = 2         # laminar regularisation pressure of the orifice root, Pa
P_EPS = 3          # null-leakage width of the smooth edge opening (opening at centre = EPS/2)
P_PT = 4           # tank pressure, Pa
P_QPUMP = 5        # pump flow, m^3/s
P_PRELIEF = 6      # relief cracking pressure, Pa
P_KRELIEF = 7      # relief flow gain above cracking, m^3/(s Pa) = pump flow / override
P_RDELTA = 8       # relief onset smoothing width, Pa
P_VSUP = 9         # supply node volume, m^3
P_PMIN = 10        # cavitation floor for all pressures, Pa
P_KES = 11         # end-stop stiffness, N/m
P_CES = 12         # end-stop damping, N s/m
P_ESRAMP = 13      # penetration over which the end-stop damping ramps in, m
P_GRAV = 14        # gravity, m/s^2
P_DZ = 15          # valve dead zone, fraction of the command range
P_M = 16           # 16..18 link masses (boom, arm, bucket), kg
P_I = 19           # 19..21 link inertias about their centres of mass, kg m^2
P_CX = 22          # 22..24 centre of mass along the link line (link frame x), m
P_CZ = 25          # 25..27 centre of mass across the link line (link frame z), m
P_L1 = 28          # boom length (foot -> boom/arm pin), m
P_L2 = 29          # arm length (boom/arm pin -> arm/bucket pin), m
P_PHI = 30         # 30..33 spool transition matrix over one substep (row major)
P_GAM = 34         # 34..35 spool input vector over one substep (zero-order hold)
P_VMINF = 36       # smallest chamber volume as a fraction of its dead volume (end-stop overtravel)
P_WN = 37          # spool natural frequency, rad/s (the transition matrix above is built from it)
P_ZETA = 38        # spool damping ratio
# non-idealities (docs/plant.md); each is off at 0
P_OVERLAP = 39     # spool overlap, fraction of travel
P_NCURVE = 40      # points of the flow-versus-opening curve (0: linear)
P_CURVE_X = 41     # 41..48 opening beyond the overlap, 0..1
P_CURVE_Y = 49     # 49..56 flow fraction, 0..1
N_CURVE = 8
P_HYST = 57        # half width of the hysteresis play band, fraction of travel
P_ACUR = 58        # current loop: 1 - exp(-h / tau) per substep (set with the substep)
P_TAUCUR = 59      # current loop time constant, s
P_PC = 60          # pressure compensator's meter-in drop, Pa
P_PCDELTA = 61     # its smoothing width, Pa
P_CHECK = 62       # 1: load-drop check in the P channel
P_CHECKCRACK = 63  # its cracking pressure, Pa
P_PORTP = 64       # port relief cracking pressure, Pa
P_KPORT = 65       # port relief flow gain above cracking, m^3/(s Pa)
P_PORTDELTA = 66   # its onset smoothing, Pa
P_ACAV = 67        # 1: anti-cavitation make-up checks
P_ACAVCRACK = 68   # Pa below tank
P_KACAV = 69       # m^3/(s Pa)
P_ACAVDELTA = 70   # Pa
P_CPLEAK = 71      # pump leakage coefficient, m^3/(s Pa) (volumetric efficiency)
P_ENGINE = 72      # 1: engine with a droop governor drives the pump
P_DRAD = 73        # pump displacement per radian, m^3/rad
P_RATIO = 74       # pump / engine speed
P_WHI = 75         # high idle, rad/s
P_WRATED = 76      # rated speed, rad/s
P_TRATED = 77      # rated torque, N m
P_TMAX = 78        # full-load torque, N m
P_JE = 79          # engine + pump inertia at the engine, kg m^2
P_TAUE = 80        # governor torque lag, s
P_ETAHM = 81       # pump mechanical efficiency
P_TAUX = 82        # auxiliary torque, N m
P_SOIL = 83        # 1: digging resistance at the bucket tip
P_SURF = 84        # soil surface height, m
P_KZ = 85          # Zelenin's force per (depth in m)^1.35, N
P_PSI = 86         # normal / tangential force
P_SVS = 87         # velocity over which the resistance builds up, m/s
P_RHOW = 88        # soil density x bucket width, kg/m^2 (fill rate per tip depth and speed)
P_SCAP = 89        # bucket capacity, kg of soil
P_DUMP = 90        # bucket line angle above which the soil falls out, rad
P_TDUMP = 91       # s
P_BKT_M = 92       # the bucket link's own mass, kg (the payload adds to it)
P_BKT_I = 93       # ... inertia about its centre of mass, kg m^2
P_BKT_CX = 94      # ... centre of mass, bucket frame, m
P_BKT_CZ = 95
P_PAY_M = 96       # fixed payload, kg
P_PAY_X = 97       # payload (and soil) centre of mass, bucket frame, m
P_PAY_Z = 98
P_L3 = 99          # bucket pin -> tip, m
P_FOOTX = 100      # boom foot, base frame, m
P_FOOTZ = 101
P_VALVEX = 102     # 1: some valve or line feature is on (the extended flow law)
P_HOSES = 103      # 1: some hose is modelled
P_LUGRE = 104      # 1: some cylinder has LuGre friction
P_DRIVE = 105      # 1: current lag or hysteresis between command and spool
P_PAYLOAD = 106    # 1: the bucket link carries a payload or soil (its inertia changes)
P_SCHEME = 107     # integration scheme (docs/plant.md "Integration"): 0 euler, 1 trapezoidal
N_P = 108

SCHEMES = ("euler", "trapezoidal")

# outputs out[...]
O_Y = 0            # 0..2 cylinder positions, m
O_V = 3            # 3..5 cylinder velocities, m/s
O_THETA = 6        # 6..8 joint angles, rad
O_P1 = 9           # 9..11
O_P2 = 12          # 12..14
O_X = 15           # 15..17 spool positions
O_PS = 18
O_QPUMP = 19       # flow drawn by the three valves from the supply node, m^3/s
O_QRELIEF = 20     # flow over the relief valve, m^3/s
O_WPUMP = 21       # pump shaft speed, rad/s
O_PAYLOAD = 22     # payload + soil in the bucket, kg
O_DIGF = 23        # digging resistance at the bucket tip (tangential), N
N_OUT = 24


# ------------------------------------------------------------------------------ elementary laws
@njit(cache=True, nogil=True)
def orifice_root(dp, p_lam):
    """Regularised signed square root of an orifice: phi(dp) = dp / (dp^2 + p_lam^2)^(1/4).

    -> sign(dp) sqrt(|dp|) for |dp| >> p_lam (turbulent), linear with slope 1/sqrt(p_lam) at dp = 0
    (laminar); smooth everywhere. Returns (phi, dphi/ddp), the slope always positive.
    """
    q = math.sqrt(dp * dp + p_lam * p_lam)
    rq = math.sqrt(q)
    return dp / rq, (0.5 * dp * dp + p_lam * p_lam) / (q * q * rq)


@njit(cache=True, nogil=True)
def dead_zone(u, dz):
    """Valve command -> spool set point: saturate to -1..1, zero inside |u| < dz, then linear so that
    |u| = 1 still reaches full opening. A non-finite command centres the valve (fail-safe)."""
    if not (abs(u) <= 1e300):
        return 0.0
    if u > 1.0:
        u = 1.0
    elif u < -1.0:
        u = -1.0
    a = abs(u)
    if a <= dz:
        return 0.0
    return math.copysign((a - dz) / (1.0 - dz), u)


@njit(cache=True, nogil=True)
def edge_openings(x, eps):
    """Smooth positive parts of the spool position: (P->A & B->T opening, P->B & A->T opening).

    0.5 (sqrt(x^2 + eps^2) +- x): equal to eps/2 at centre (the null leakage), -> |x| on the open edges
    and -> eps^2 / (4|x|) on the closed ones.
    """
    s = math.sqrt(x * x + eps * eps)
    if x >= 0.0:
        pos = 0.5 * (s + x)
        neg = 0.25 * eps * eps / pos
    else:
        neg = 0.5 * (s - x)
        pos = 0.25 * eps * eps / neg
    return pos, neg


@njit(cache=True, nogil=True)
def friction(v, fc, fs, vs, bv, vt):
    """Stribeck + Coulomb + viscous friction with a tanh sign: (force opposing v, dforce/dv)."""
    r = v / vs
    e = math.exp(-r * r) if abs(r) < 6.0 else 0.0
    level = fc + (fs - fc) * e
    a = 2.0 * abs(v) / vt  # tanh(v / vt) through one exp
    em = math.exp(-a) if a < 40.0 else 0.0
    t = math.copysign((1.0 - em) / (1.0 + em), v)
    f = level * t + bv * v
    df = level * (1.0 - t * t) / vt - 2.0 * (fs - fc) * e * r / vs * t + bv
    return f, df


@njit(cache=True, nogil=True)
def end_stop(y, v, stroke, k, c, ramp):
    """Force of the stroke end stops on the piston (positive extends), and its damping coefficient.

    A spring k on the overtravel, a damper c that ramps in over the first `ramp` metres of overtravel
    (so the force is continuous at contact), never pulling the piston into the stop.
    """
    if y < 0.0:
        d = -y
        w = d / ramp
        if w > 1.0:
            w = 1.0
        f = k * d - c * w * v
        if f < 0.0:
            return 0.0, 0.0
        return f, c * w
    if y > stroke:
        d = y - stroke
        w = d / ramp
        if w > 1.0:
            w = 1.0
        f = -k * d - c * w * v
        if f > 0.0:
            return 0.0, 0.0
        return f, c * w
    return 0.0, 0.0


@njit(cache=True, nogil=True)
def relief_flow(ps, p_crack, k_relief, delta):
    """Relief valve: (flow, dflow/dps). Linear in pressure above cracking (k_relief = pump flow /
    override), the corner at cracking rounded over about `delta` Pa (smooth-max)."""
    d = ps - p_crack
    s = math.sqrt(d * d + delta * delta)
    if d >= 0.0:
        o = 0.5 * (d + s)
    else:
        o = 0.5 * delta * delta / (s - d)
    return k_relief * o, k_relief * 0.5 * (1.0 + d / s)


@njit(cache=True, nogil=True)
def valve_flows(x, ps, p1, p2, pt, kv, p_lam, eps):
    """The four metering edges of one 4/3 critical-centre valve.

    Returns (q_pa, q_at, q_pb, q_bt, g1, g2, gs): flows P->A, A->T, P->B, B->T (m^3/s, signed: reverse
    flow when the drop is negative, no check valves), and the conductances d(inflow)/dp of the cap
    chamber (g1), rod chamber (g2) and of the supply draw (gs), all positive.
    """
    o_pos, o_neg = edge_openings(x, eps)
    f_pa, d_pa = orifice_root(ps - p1, p_lam)
    f_at, d_at = orifice_root(p1 - pt, p_lam)
    f_pb, d_pb = orifice_root(ps - p2, p_lam)
    f_bt, d_bt = orifice_root(p2 - pt, p_lam)
    ka = kv * o_pos
    kb = kv * o_neg
    return (ka * f_pa, kb * f_at, kb * f_pb, ka * f_bt,
            ka * d_pa + kb * d_at, kb * d_pb + ka * d_bt, ka * d_pa + kb * d_pb)


# ------------------------------------------------------------------------------ non-idealities
@njit(cache=True, nogil=True, inline="always")
def spool_opening(x, par):
    """Metering opening of an overlapped spool with a flow-versus-opening curve (signed, -1..1):
    nothing inside the overlap, then the curve (piecewise linear) over the rest of the travel."""
    a = abs(x)
    ov = par[P_OVERLAP]
    if a <= ov:
        return 0.0
    s = (a - ov) / (1.0 - ov)
    n = int(par[P_NCURVE])
    if n > 1:
        if s >= 1.0:
            s = par[P_CURVE_Y + n - 1]
        else:
            k = 1
            while k < n - 1 and par[P_CURVE_X + k] < s:
                k += 1
            x0 = par[P_CURVE_X + k - 1]
            x1 = par[P_CURVE_X + k]
            y0 = par[P_CURVE_Y + k - 1]
            s = y0 + (par[P_CURVE_Y + k] - y0) * (s - x0) / (x1 - x0)
    return math.copysign(s, x)


@njit(cache=True, nogil=True)
def line_edge(k, dp, r):
    """A turbulent orifice (Q = k sqrt(dp_orifice)) in series with a laminar line (dp_line = r Q):
    Q = 2 k dp / (r k + sqrt((r k)^2 + 4 |dp|)), slope k / sqrt((r k)^2 + 4 |dp|) (1/r at dp = 0).
    Needs r > 0 (the line regularises the root)."""
    c = r * k
    s = math.sqrt(c * c + 4.0 * abs(dp))
    if s <= 0.0:
        return 0.0, 0.0
    return 2.0 * k * dp / (c + s), k / s


@njit(cache=True, nogil=True)
def _edge(k, dp, p_lam, r):
    if r > 0.0:
        return line_edge(k, dp, r)
    f, d = orifice_root(dp, p_lam)
    return k * f, k * d


@njit(cache=True, nogil=True, inline="always")
def _meter_in(k, dp, p_lam, r, par):
    """A meter-in edge (P -> A or P -> B) behind the load-drop check and the pressure compensator."""
    slope = 1.0
    pc = par[P_PC]
    if par[P_CHECK] > 0.0 or pc > 0.0:
        d = dp - (par[P_CHECKCRACK] if par[P_CHECK] > 0.0 else 0.0)
        if d <= 0.0:
            return 0.0, 0.0           # the check (or the compensator) closes against reverse flow
        dp = d
    if pc > 0.0:
        # the compensator throttles whatever exceeds pc (smooth minimum), so the edge sees at most pc
        e = dp - pc
        s = math.sqrt(e * e + par[P_PCDELTA] * par[P_PCDELTA])
        slope = 0.5 * (1.0 - e / s)
        f, d = orifice_root(0.5 * (dp + pc - s), p_lam)
        return k * f, k * d * slope
    return _edge(k, dp, p_lam, r)


@njit(cache=True, nogil=True, inline="always")
def valve_flows_ext(x, ps, p1, p2, pt, kv, p_lam, eps, par, r):
    """valve_flows with the valve's and the lines' non-idealities: overlap and flow curve, load-drop
    check and compensator on the meter-in edges, a laminar line of resistance r in series with each
    edge (its own line: P->A and A->T through the cap line, P->B and B->T through the rod line).
    Same returns as valve_flows."""
    o_pos, o_neg = edge_openings(spool_opening(x, par), eps)
    ka = kv * o_pos
    kb = kv * o_neg
    q_pa, d_pa = _meter_in(ka, ps - p1, p_lam, r, par)
    q_pb, d_pb = _meter_in(kb, ps - p2, p_lam, r, par)
    q_at, d_at = _edge(kb, p1 - pt, p_lam, r)
    q_bt, d_bt = _edge(ka, p2 - pt, p_lam, r)
    return q_pa, q_at, q_pb, q_bt, d_pa + d_at, d_pb + d_bt, d_pa + d_pb


@njit(cache=True, nogil=True, inline="always")
def port_valves(p, pt, par):
    """Port relief (out to tank) and anti-cavitation make-up check (in from tank) on one port:
    (net outflow m^3/s, its slope d/dp >= 0)."""
    q = 0.0
    g = 0.0
    if par[P_PORTP] > 0.0:
        qr, gr = relief_flow(p - pt, par[P_PORTP], par[P_KPORT], par[P_PORTDELTA])
        q += qr
        g += gr
    if par[P_ACAV] > 0.0:
        qm, gm = relief_flow(pt - p, par[P_ACAVCRACK], par[P_KACAV], par[P_ACAVDELTA])
        q -= qm
        g += gm
    return q, g


@njit(cache=True, nogil=True)
def lugre(v, zb, fc, fs, vs, bv, s0, s1):
    """LuGre friction (Canudas de Wit et al. 1995): F = s0 z + s1 dz/dt + bv v,
    dz/dt = v - s0 |v| z / g(v), g = fc + (fs - fc) exp(-(v/vs)^2). Returns (F, slope used
    implicitly, g)."""
    r = v / vs
    gv = fc + (fs - fc) * (math.exp(-r * r) if abs(r) < 6.0 else 0.0)
    zd = v - s0 * abs(v) * zb / gv
    return s0 * zb + s1 * zd + bv * v, s1 + bv, gv


@njit(cache=True, nogil=True, inline="always")
def tip_jacobian(par, t1, t2, t3):
    """Bucket tip (x, z) in the base frame and its Jacobian d(x, z)/d(theta): (x, z, jx1, jx2, jx3,
    jz1, jz2, jz3), and the bucket line's absolute angle."""
    a1 = t1
    a2 = t1 + t2
    a3 = a2 + t3
    l1 = par[P_L1]
    l2 = par[P_L2]
    l3 = par[P_L3]
    s1 = l1 * math.sin(a1)
    s2 = l2 * math.sin(a2)
    s3 = l3 * math.sin(a3)
    c1 = l1 * math.cos(a1)
    c2 = l2 * math.cos(a2)
    c3 = l3 * math.cos(a3)
    return (par[P_FOOTX] + c1 + c2 + c3, par[P_FOOTZ] + s1 + s2 + s3,
            -(s1 + s2 + s3), -(s2 + s3), -s3, c1 + c2 + c3, c2 + c3, c3, a3)


@njit(cache=True, nogil=True, inline="always")
def soil_force(par, t1, t2, t3, w1, w2, w3):
    """Digging resistance at the bucket tip (Zelenin): F = Kz depth^1.35 along -v (built up over the
    smoothing velocity), plus psi F across the motion, pointing up. Returns (torques from the normal
    part (3), damping coefficient c of the tangential part (its torque is -c J^T J omega), the six
    entries of J^T J, tangential force N, depth m, tip speed m/s, bucket line angle rad)."""
    x, z, jx1, jx2, jx3, jz1, jz2, jz3, a3 = tip_jacobian(par, t1, t2, t3)
    depth = par[P_SURF] - z
    if depth <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, a3
    vx = jx1 * w1 + jx2 * w2 + jx3 * w3
    vz = jz1 * w1 + jz2 * w2 + jz3 * w3
    speed = math.sqrt(vx * vx + vz * vz)
    f = par[P_KZ] * depth ** 1.35
    vs = par[P_SVS]
    r = speed / vs
    if r < 1e-6:
        c = f / vs
        th = r
    else:
        th = math.tanh(r)
        c = f * th / speed
    tn1 = 0.0
    tn2 = 0.0
    tn3 = 0.0
    if speed > 0.0:
        # normal part: psi F th along the motion's normal that points up
        nx = -vz / speed
        nz = vx / speed
        if nz < 0.0:
            nx = -nx
            nz = -nz
        fn = par[P_PSI] * f * th
        tn1 = fn * (jx1 * nx + jz1 * nz)
        tn2 = fn * (jx2 * nx + jz2 * nz)
        tn3 = fn * (jx3 * nx + jz3 * nz)
    return (tn1, tn2, tn3, c, jx1 * jx1 + jz1 * jz1, jx1 * jx2 + jz1 * jz2, jx1 * jx3 + jz1 * jz3,
            jx2 * jx2 + jz2 * jz2, jx2 * jx3 + jz2 * jz3, jx3 * jx3 + jz3 * jz3, f * th, depth, speed, a3)


@njit(cache=True, nogil=True, inline="always")
def bucket_with_payload(par, soil_mass):
    """Write the bucket link's mass, centre of mass and inertia with the payload and the soil it
    carries (a point mass at the payload's centre of mass) into par's link entries."""
    mb = par[P_BKT_M]
    mp = par[P_PAY_M] + soil_mass
    m = mb + mp
    cx = (mb * par[P_BKT_CX] + mp * par[P_PAY_X]) / m
    cz = (mb * par[P_BKT_CZ] + mp * par[P_PAY_Z]) / m
    dbx = par[P_BKT_CX] - cx
    dbz = par[P_BKT_CZ] - cz
    dpx = par[P_PAY_X] - cx
    dpz = par[P_PAY_Z] - cz
    par[P_M + 2] = m
    par[P_CX + 2] = cx
    par[P_CZ + 2] = cz
    par[P_I + 2] = par[P_BKT_I] + mb * (dbx * dbx + dbz * dbz) + mp * (dpx * dpx + dpz * dpz)


@njit(cache=True, nogil=True, inline="always")
def pump_flow(z, ps, par):
    """Flow the pump delivers into the supply node and its slope d/dps (its leakage)."""
    if par[P_ENGINE] > 0.0:
        q = par[P_DRAD] * par[P_RATIO] * z[Z_WE]
    else:
        q = par[P_QPUMP]
    return q - par[P_CPLEAK] * ps, par[P_CPLEAK]


@njit(cache=True, nogil=True, inline="always")
def governor_torque(w, par):
    """Droop governor: rated torque at rated speed, none at high idle, within 0 .. full-load torque."""
    t = par[P_TRATED] * (par[P_WHI] - w) / (par[P_WHI] - par[P_WRATED])
    if t < 0.0:
        return 0.0
    return t if t < par[P_TMAX] else par[P_TMAX]


@njit(cache=True, nogil=True, inline="always")
def pump_torque(ps, par):
    """Torque the pump takes at the engine shaft, N m."""
    return par[P_DRAD] * ps / par[P_ETAHM] * par[P_RATIO]


# ------------------------------------------------------------------------------ rigid body
@njit(cache=True, nogil=True, inline="always")
def rigid_body(par, t1, t2, t3, w1, w2, w3):
    """Planar boom/arm/bucket chain in relative joint angles.

    Returns the joint-space mass matrix (M11, M12, M13, M22, M23, M33; symmetric) and the bias
    torques b = C(theta, omega) omega + G(theta), so that M theta'' + b = tau.

    Built in absolute link angles a = T theta (T lower triangular ones), where for a planar chain
    M_a[j,k] = sum_i m_i l_ij l_ik cos(psi_ij - psi_ik) + delta_jk I_j and the velocity terms are
    sum_k S_jk a_k'^2 with S the same sum over sines; then M = T' M_a T, b = T' (S a'^2 + G_a).
    Only the sines and cosines of the three joint angles are evaluated; the rest are identities.
    """
    return rigid_body_trig(par, math.sin(t1), math.cos(t1), math.sin(t2), math.cos(t2), math.sin(t3),
                           math.cos(t3), w1, w2, w3)


@njit(cache=True, nogil=True, inline="always")
def rigid_body_trig(par, s1, c1, s2, c2, s3, c3, w1, w2, w3):
    """rigid_body from the sines and cosines of the joint angles (the integrator has them already)."""
    m1 = par[P_M]
    m2 = par[P_M + 1]
    m3 = par[P_M + 2]
    x1 = par[P_CX]
    x2 = par[P_CX + 1]
    x3 = par[P_CX + 2]
    y1 = par[P_CZ]
    y2 = par[P_CZ + 1]
    y3 = par[P_CZ + 2]
    l1 = par[P_L1]
    l2 = par[P_L2]
    g = par[P_GRAV]
    # absolute angles a2 = t1 + t2, a3 = a2 + t3, and t2 + t3
    ca2 = c1 * c2 - s1 * s2
    sa2 = s1 * c2 + c1 * s2
    ca3 = ca2 * c3 - sa2 * s3
    sa3 = sa2 * c3 + ca2 * s3
    c23 = c2 * c3 - s2 * s3
    s23 = s2 * c3 + c2 * s3
    d1 = w1
    d2 = w1 + w2
    d3 = d2 + w3

    A11 = par[P_I] + m1 * (x1 * x1 + y1 * y1) + (m2 + m3) * l1 * l1
    A22 = par[P_I + 1] + m2 * (x2 * x2 + y2 * y2) + m3 * l2 * l2
    A33 = par[P_I + 2] + m3 * (x3 * x3 + y3 * y3)
    A12 = m2 * l1 * (x2 * c2 - y2 * s2) + m3 * l1 * l2 * c2
    S12 = -m2 * l1 * (x2 * s2 + y2 * c2) - m3 * l1 * l2 * s2
    A13 = m3 * l1 * (x3 * c23 - y3 * s23)
    S13 = -m3 * l1 * (x3 * s23 + y3 * c23)
    A23 = m3 * l2 * (x3 * c3 - y3 * s3)
    S23 = -m3 * l2 * (x3 * s3 + y3 * c3)

    # centrifugal / Coriolis in absolute coordinates (S antisymmetric)
    h1 = S12 * d2 * d2 + S13 * d3 * d3
    h2 = -S12 * d1 * d1 + S23 * d3 * d3
    h3 = -S13 * d1 * d1 - S23 * d2 * d2
    # gravity (z up): gradient of the potential in absolute coordinates
    G1 = g * (m1 * (x1 * c1 - y1 * s1) + (m2 + m3) * l1 * c1)
    G2 = g * (m2 * (x2 * ca2 - y2 * sa2) + m3 * l2 * ca2)
    G3 = g * m3 * (x3 * ca3 - y3 * sa3)
    q1 = h1 + G1
    q2 = h2 + G2
    q3 = h3 + G3

    M33 = A33
    M23 = A23 + A33
    M13 = A13 + A23 + A33
    M22 = A22 + 2.0 * A23 + A33
    M12 = A12 + A13 + A22 + 2.0 * A23 + A33
    M11 = A11 + A22 + A33 + 2.0 * (A12 + A13 + A23)
    return M11, M12, M13, M22, M23, M33, q1 + q2 + q3, q2 + q3, q3


@njit(cache=True, nogil=True, inline="always")
def lengths_and_ratios(g, s1, c1, s2, c2, s3, c3, t3):
    """exhil_lib.linkage's cylinder_lengths and length_ratios at the joint angles whose sines and cosines
    are given (t3: the bucket's angle itself, for its four-bar's derivative), the same expressions so
    the same values to the bit (hil_tests/test_plant.py holds them equal)."""
    dx = c1 * g.boom_rod_x - s1 * g.boom_rod_z - g.boom_base_x
    dz = s1 * g.boom_rod_x + c1 * g.boom_rod_z - g.boom_base_z
    d = math.sqrt(dx * dx + dz * dz)
    l1 = d
    px = c1 * g.boom_rod_x - s1 * g.boom_rod_z
    pz = s1 * g.boom_rod_x + c1 * g.boom_rod_z
    r1 = (dx * (-pz) + dz * px) / d
    dx = g.boom_length + c2 * g.arm_rod_x - s2 * g.arm_rod_z - g.arm_base_x
    dz = s2 * g.arm_rod_x + c2 * g.arm_rod_z - g.arm_base_z
    l2 = math.sqrt(dx * dx + dz * dz)
    rx = c2 * g.arm_rod_x - s2 * g.arm_rod_z
    rz = s2 * g.arm_rod_x + c2 * g.arm_rod_z
    dx = g.boom_length + rx - g.arm_base_x
    dz = rz - g.arm_base_z
    r2 = (dx * (-rz) + dz * rx) / math.sqrt(dx * dx + dz * dz)
    kx = g.arm_length + c3 * g.link_pin_x - s3 * g.link_pin_z
    kz = s3 * g.link_pin_x + c3 * g.link_pin_z
    hx, hz = _circle_intersection(g.rocker_x, g.rocker_z, g.rocker_length, kx, kz, g.link_length)
    dx = hx - g.bucket_base_x
    dz = hz - g.bucket_base_z
    l3 = math.sqrt(dx * dx + dz * dz)
    return l1, l2, l3, r1, r2, (_bucket_length(g, t3 + _FD_STEP) - _bucket_length(g, t3 - _FD_STEP)) / (2.0 * _FD_STEP)


@njit(cache=True, nogil=True, inline="always")
def _bucket_length(g, theta3):
    c = math.cos(theta3)
    s = math.sin(theta3)
    kx = g.arm_length + c * g.link_pin_x - s * g.link_pin_z
    kz = s * g.link_pin_x + c * g.link_pin_z
    hx, hz = _circle_intersection(g.rocker_x, g.rocker_z, g.rocker_length, kx, kz, g.link_length)
    dx = hx - g.bucket_base_x
    dz = hz - g.bucket_base_z
    return math.sqrt(dx * dx + dz * dz)


@njit(cache=True, nogil=True)
def gravity_torques(par, t1, t2, t3):
    """G(theta): the joint torques that hold the linkage at rest, N m."""
    r = rigid_body(par, t1, t2, t3, 0.0, 0.0, 0.0)
    return r[6], r[7], r[8]


@njit(cache=True, nogil=True)
def _solve_sym3(a11, a12, a13, a22, a23, a33, b1, b2, b3):
    """Solve a symmetric positive definite 3x3 system (Cramer's rule, cofactors)."""
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    inv_det = 1.0 / (a11 * c11 + a12 * c12 + a13 * c13)
    return ((c11 * b1 + c12 * b2 + c13 * b3) * inv_det,
            (c12 * b1 + c22 * b2 + c23 * b3) * inv_det,
            (c13 * b1 + c23 * b2 + c33 * b3) * inv_det)


# ------------------------------------------------------------------------------ the integrator
@njit(cache=True, nogil=True)
def _damping_weight(x):
    """theta of the implicit damping in the trapezoidal scheme, x = h D / M: 1/2 (the trapezoid,
    second order) while x <= 2, then 1 - 1/x, which takes a stiff damper's velocity to rest in one
    substep instead of flipping its sign (1/2 would give the factor (1 - x/2) / (1 + x/2) -> -1)."""
    return 0.5 if x <= 2.0 else 1.0 - 1.0 / x


@njit(cache=True, nogil=True)
def advance(z, cyl, par, ga, u, u_prev, n_prev, fext, nsub, h, out):
    """Advance the state z in place by nsub substeps of h seconds (one control period).

    u: (3,) valve commands (-1..1), fext: (3,) external forces on the rods (N, + opposes extension),
    both held over the period; the valve drivers' delay (docs/plant.md) is u_prev for the first
    n_prev substeps (0 without a delay). Writes the outputs (layout O_*) at the end of the period
    into out.

    Per substep (docs/plant.md, "Integration"):
      1. spool: exact zero-order-hold transition of the linear 2nd-order valve, then the +-1 stop
         (before it, when on: the current loop's lag and the hysteresis play);
      2. mechanics: semi-implicit (symplectic) Euler, forces from the pressures at the start of the
         substep, friction, digging resistance and end-stop damping linearised implicitly;
      3. pressures: linearly implicit Euler on each pressure's own flow terms (the stiff part:
         orifice conductance over a small chamber volume), chamber motion from the updated velocity,
         coupling between nodes (supply <-> chambers, cap <-> rod) taken from the start of the substep.
    The trapezoidal scheme (par[P_SCHEME] = 1) meters the flows at the spool's mean over the substep
    instead of its end, and weighs the implicit damping (friction, end stops, digging) by theta = 1/2
    where it is not stiff (h D / M <= 2), rising towards 1 - 1/x where it is (no ringing).

    Cost (docs/plant.md, "How the kernel is built"): the helpers that take the tables are inlined and the
    tables viewed without their memory record, so the loop counts no references; each joint angle's sine
    and cosine is taken once a substep (lengths_and_ratios, rigid_body_trig).
    """
    g = geometry_from_array(ga)
    z = _unmanaged(z)           # the caller holds them for the call
    cyl = _unmanaged(cyl)
    par = _unmanaged(par)
    beta = par[P_BETA]
    kv = par[P_KV]
    plam = par[P_PLAM]
    eps = par[P_EPS]
    pt = par[P_PT]
    pmin = par[P_PMIN]
    kes = par[P_KES]
    ces = par[P_CES]
    ramp = par[P_ESRAMP]
    vminf = par[P_VMINF]
    phi00 = par[P_PHI]
    phi01 = par[P_PHI + 1]
    phi10 = par[P_PHI + 2]
    phi11 = par[P_PHI + 3]
    gam0 = par[P_GAM]
    gam1 = par[P_GAM + 1]
    dz = par[P_DZ]
    beta_vs = beta / par[P_VSUP]
    drive = par[P_DRIVE] > 0.0
    valvex = par[P_VALVEX] > 0.0
    hoses = par[P_HOSES] > 0.0
    lugre_on = par[P_LUGRE] > 0.0
    soil_on = par[P_SOIL] > 0.0
    engine_on = par[P_ENGINE] > 0.0
    ports = par[P_PORTP] > 0.0 or par[P_ACAV] > 0.0
    pump_ext = engine_on or par[P_CPLEAK] > 0.0
    hw = par[P_HYST]
    acur = par[P_ACUR]
    trapezoidal = par[P_SCHEME] > 0.0
    dig = 0.0

    ue0 = dead_zone(u[0], dz)
    ue1 = dead_zone(u[1], dz)
    ue2 = dead_zone(u[2], dz)
    up0 = dead_zone(u_prev[0], dz)
    up1 = dead_zone(u_prev[1], dz)
    up2 = dead_zone(u_prev[2], dz)
    if par[P_PAYLOAD] > 0.0:
        bucket_with_payload(par, z[Z_SOIL])   # the soil carried changes slowly: once a period

    t1 = z[0]
    t2 = z[1]
    t3 = z[2]
    sn1 = math.sin(t1)
    cs1 = math.cos(t1)
    sn2 = math.sin(t2)
    cs2 = math.cos(t2)
    sn3 = math.sin(t3)
    cs3 = math.cos(t3)
    l1, l2, l3, r1, r2, r3 = lengths_and_ratios(g, sn1, cs1, sn2, cs2, sn3, cs3, t3)
    qp_total = 0.0
    q_rel = 0.0

    for k in range(nsub):
        # 1. spools
        x_start0 = z[Z_X]
        x_start1 = z[Z_X + 1]
        x_start2 = z[Z_X + 2]
        for i in range(3):
            if k < n_prev:
                ue = up0 if i == 0 else (up1 if i == 1 else up2)
            else:
                ue = ue0 if i == 0 else (ue1 if i == 1 else ue2)
            if drive:
                if acur > 0.0:
                    c = z[Z_CUR + i] + acur * (ue - z[Z_CUR + i])
                    z[Z_CUR + i] = c
                    ue = c
                if hw > 0.0:
                    xp = z[Z_HYS + i]
                    if ue > xp + hw:
                        xp = ue - hw
                    elif ue < xp - hw:
                        xp = ue + hw
                    z[Z_HYS + i] = xp
                    ue = xp
            x = z[Z_X + i]
            xd = z[Z_XDOT + i]
            xn = phi00 * x + phi01 * xd + gam0 * ue
            xdn = phi10 * x + phi11 * xd + gam1 * ue
            if xn > 1.0:
                xn = 1.0
                if xdn > 0.0:
                    xdn = 0.0
            elif xn < -1.0:
                xn = -1.0
                if xdn < 0.0:
                    xdn = 0.0
            z[Z_X + i] = xn
            z[Z_XDOT + i] = xdn

        # 2. mechanics
        w1 = z[3]
        w2 = z[4]
        w3 = z[5]
        tau1 = 0.0
        tau2 = 0.0
        tau3 = 0.0
        dmp1 = 0.0
        dmp2 = 0.0
        dmp3 = 0.0
        for i in range(3):
            if i == 0:
                r = r1
                y = l1 - cyl[CY_RETRACTED, 0]
                w = w1
            elif i == 1:
                r = r2
                y = l2 - cyl[CY_RETRACTED, 1]
                w = w2
            else:
                r = r3
                y = l3 - cyl[CY_RETRACTED, 2]
                w = w3
            v = r * w
            if lugre_on and cyl[CY_S0, i] > 0.0:
                ff, dff, gv = lugre(v, z[Z_BR + i], cyl[CY_FC, i], cyl[CY_FS, i], cyl[CY_VS, i],
                                    cyl[CY_BV, i], cyl[CY_S0, i], cyl[CY_S1, i])
            else:
                ff, dff = friction(v, cyl[CY_FC, i], cyl[CY_FS, i], cyl[CY_VS, i], cyl[CY_BV, i],
                                   cyl[CY_VT, i])
            fes, ces_i = end_stop(y, v, cyl[CY_STROKE, i], kes, ces, ramp)
            force = (cyl[CY_A1, i] * z[Z_P1 + i] - cyl[CY_A2, i] * z[Z_P2 + i]
                     - ff + fes - fext[i])
            c = (dff if dff > 0.0 else 0.0) + ces_i
            if i == 0:
                tau1 = force * r
                dmp1 = c * r * r
            elif i == 1:
                tau2 = force * r
                dmp2 = c * r * r
            else:
                tau3 = force * r
                dmp3 = c * r * r
        M11, M12, M13, M22, M23, M33, b1, b2, b3 = rigid_body_trig(par, sn1, cs1, sn2, cs2, sn3, cs3, w1, w2, w3)
        if soil_on:
            (tn1, tn2, tn3, cs, q11, q12, q13, q22, q23, q33, dig, depth, speed,
             a3) = soil_force(par, t1, t2, t3, w1, w2, w3)
            if cs > 0.0:
                # tangential part: a damper on the tip, -cs J^T J omega, implicit; normal part explicit
                tau1 += tn1 - cs * (q11 * w1 + q12 * w2 + q13 * w3)
                tau2 += tn2 - cs * (q12 * w1 + q22 * w2 + q23 * w3)
                tau3 += tn3 - cs * (q13 * w1 + q23 * w2 + q33 * w3)
                hc = h * cs
                if trapezoidal:
                    hc *= _damping_weight(hc * max(q11 / M11, q22 / M22, q33 / M33))
                M11 += hc * q11
                M12 += hc * q12
                M13 += hc * q13
                M22 += hc * q22
                M23 += hc * q23
                M33 += hc * q33
            # the bucket fills with what it cuts (up to its capacity) and empties when opened
            ms = z[Z_SOIL]
            if depth > 0.0 and ms < par[P_SCAP]:
                ms += h * par[P_RHOW] * depth * speed
                if ms > par[P_SCAP]:
                    ms = par[P_SCAP]
            if a3 > par[P_DUMP] and ms > 0.0:
                ms -= h * ms / par[P_TDUMP]
            z[Z_SOIL] = ms
        if trapezoidal:
            hd1 = h * _damping_weight(h * dmp1 / M11)
            hd2 = h * _damping_weight(h * dmp2 / M22)
            hd3 = h * _damping_weight(h * dmp3 / M33)
        else:
            hd1 = h
            hd2 = h
            hd3 = h
        dw1, dw2, dw3 = _solve_sym3(M11 + hd1 * dmp1, M12, M13, M22 + hd2 * dmp2, M23, M33 + hd3 * dmp3,
                                    h * (tau1 - b1), h * (tau2 - b2), h * (tau3 - b3))
        w1 += dw1
        w2 += dw2
        w3 += dw3
        t1 += h * w1
        t2 += h * w2
        t3 += h * w3
        z[0] = t1
        z[1] = t2
        z[2] = t3
        z[3] = w1
        z[4] = w2
        z[5] = w3
        if lugre_on:
            # bristles: implicit in their own relaxation, with the new velocity
            for i in range(3):
                s0 = cyl[CY_S0, i]
                if s0 > 0.0:
                    v = (r1 * w1) if i == 0 else ((r2 * w2) if i == 1 else (r3 * w3))
                    rr = v / cyl[CY_VS, i]
                    gv = cyl[CY_FC, i] + (cyl[CY_FS, i] - cyl[CY_FC, i]) * (math.exp(-rr * rr) if abs(rr) < 6.0 else 0.0)
                    z[Z_BR + i] = (z[Z_BR + i] + h * v) / (1.0 + h * s0 * abs(v) / gv)
        # the joint angles' sines and cosines, once a substep: the lengths, the ratios and the mass matrix
        sn1 = math.sin(t1)
        cs1 = math.cos(t1)
        sn2 = math.sin(t2)
        cs2 = math.cos(t2)
        sn3 = math.sin(t3)
        cs3 = math.cos(t3)
        l1, l2, l3, r1, r2, r3 = lengths_and_ratios(g, sn1, cs1, sn2, cs2, sn3, cs3, t3)

        # 3. pressures
        ps = z[Z_PS]
        qp_total = 0.0
        gs_total = 0.0
        for i in range(3):
            if i == 0:
                y = l1 - cyl[CY_RETRACTED, 0]
                v = r1 * w1
            elif i == 1:
                y = l2 - cyl[CY_RETRACTED, 1]
                v = r2 * w2
            else:
                y = l3 - cyl[CY_RETRACTED, 2]
                v = r3 * w3
            a1 = cyl[CY_A1, i]
            a2 = cyl[CY_A2, i]
            v0c = cyl[CY_V0C, i]
            v0r = cyl[CY_V0R, i]
            vol1 = v0c + a1 * y
            if vol1 < vminf * v0c:
                vol1 = vminf * v0c
            vol2 = v0r + a2 * (cyl[CY_STROKE, i] - y)
            if vol2 < vminf * v0r:
                vol2 = vminf * v0r
            p1 = z[Z_P1 + i]
            p2 = z[Z_P2 + i]
            xv = z[Z_X + i]
            if trapezoidal:       # the spool's mean over the substep (its ends: trapezoid)
                xv = 0.5 * (xv + (x_start0 if i == 0 else (x_start1 if i == 1 else x_start2)))
            if valvex:
                q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows_ext(xv, ps, p1, p2, pt,
                                                                      kv * cyl[CY_KVS, i], plam, eps, par,
                                                                      cyl[CY_RL, i])
            else:
                q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows(xv, ps, p1, p2, pt, kv * cyl[CY_KVS, i],
                                                                  plam, eps)
            cint = cyl[CY_CINT, i]
            cext = cyl[CY_CEXT, i]
            q_int = cint * (p1 - p2)
            if hoses:
                k1 = 1.0 / (vol1 / beta + cyl[CY_CH1, i])
                k2 = 1.0 / (vol2 / beta + cyl[CY_CH2, i])
            else:
                k1 = beta / vol1
                k2 = beta / vol2
            if ports:
                qo1, go1 = port_valves(p1, pt, par)
                qo2, go2 = port_valves(p2, pt, par)
                f1 = k1 * (q_pa - q_at - q_int - cext * p1 - a1 * v - qo1)
                f2 = k2 * (q_pb - q_bt + q_int - cext * p2 + a2 * v - qo2)
                j1 = k1 * (g1 + cint + cext + go1)
                j2 = k2 * (g2 + cint + cext + go2)
            else:
                f1 = k1 * (q_pa - q_at - q_int - cext * p1 - a1 * v)
                f2 = k2 * (q_pb - q_bt + q_int - cext * p2 + a2 * v)
                j1 = k1 * (g1 + cint + cext)
                j2 = k2 * (g2 + cint + cext)
            p1 += h * f1 / (1.0 + h * j1)
            p2 += h * f2 / (1.0 + h * j2)
            z[Z_P1 + i] = p1 if p1 > pmin else pmin
            z[Z_P2 + i] = p2 if p2 > pmin else pmin
            qp_total += q_pa + q_pb
            gs_total += gsi
        q_rel, g_rel = relief_flow(ps, par[P_PRELIEF], par[P_KRELIEF], par[P_RDELTA])
        if pump_ext:
            qpump, gpump = pump_flow(z, ps, par)
            fs = beta_vs * (qpump - q_rel - qp_total)
            ps += h * fs / (1.0 + h * beta_vs * (g_rel + gs_total + gpump))
            if engine_on:
                # the engine and its droop governor (slow: explicit), the pump's torque from ps
                te = z[Z_TE] + (h / par[P_TAUE]) * (governor_torque(z[Z_WE], par) - z[Z_TE])
                z[Z_TE] = te
                z[Z_WE] += h * (te - pump_torque(z[Z_PS], par) - par[P_TAUX]) / par[P_JE]
        else:
            fs = beta_vs * (par[P_QPUMP] - q_rel - qp_total)
            ps += h * fs / (1.0 + h * beta_vs * (g_rel + gs_total))
        z[Z_PS] = ps if ps > pmin else pmin

    _outputs(z, cyl, par, g, l1, l2, l3, r1, r2, r3, out)
    out[O_DIGF] = dig


@njit(cache=True, nogil=True)
def _outputs(z, cyl, par, g, l1, l2, l3, r1, r2, r3, out):
    out[O_Y] = l1 - cyl[CY_RETRACTED, 0]
    out[O_Y + 1] = l2 - cyl[CY_RETRACTED, 1]
    out[O_Y + 2] = l3 - cyl[CY_RETRACTED, 2]
    out[O_V] = r1 * z[3]
    out[O_V + 1] = r2 * z[4]
    out[O_V + 2] = r3 * z[5]
    ps = z[Z_PS]
    qp = 0.0
    valvex = par[P_VALVEX] > 0.0
    for i in range(3):
        out[O_THETA + i] = z[i]
        out[O_P1 + i] = z[Z_P1 + i]
        out[O_P2 + i] = z[Z_P2 + i]
        out[O_X + i] = z[Z_X + i]
        if valvex:
            q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows_ext(z[Z_X + i], ps, z[Z_P1 + i], z[Z_P2 + i],
                                                                  par[P_PT], par[P_KV] * cyl[CY_KVS, i],
                                                                  par[P_PLAM], par[P_EPS], par, cyl[CY_RL, i])
        else:
            q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows(z[Z_X + i], ps, z[Z_P1 + i], z[Z_P2 + i],
                                                              par[P_PT], par[P_KV] * cyl[CY_KVS, i], par[P_PLAM],
                                                              par[P_EPS])
        qp += q_pa + q_pb
    out[O_PS] = ps
    out[O_QPUMP] = qp
    out[O_QRELIEF] = relief_flow(ps, par[P_PRELIEF], par[P_KRELIEF], par[P_RDELTA])[0]
    out[O_WPUMP] = par[P_RATIO] * z[Z_WE] if par[P_ENGINE] > 0.0 else par[P_QPUMP] / par[P_DRAD]
    out[O_PAYLOAD] = par[P_PAY_M] + z[Z_SOIL]
    out[O_DIGF] = 0.0


@njit(cache=True, nogil=True)
def outputs(z, cyl, par, ga, out):
    """Outputs (layout O_*) of a state, e.g. right after a reset."""
    g = geometry_from_array(ga)
    l1, l2, l3 = cylinder_lengths(g, z[0], z[1], z[2])
    r1, r2, r3 = length_ratios(g, z[0], z[1], z[2])
    _outputs(z, cyl, par, g, l1, l2, l3, r1, r2, r3, out)


# ------------------------------------------------------------------------------ continuous RHS
@njit(cache=True, nogil=True)
def derivatives(z, cyl, par, ga, u, fext, dz_out):
    """Continuous-time right-hand side dz/dt of the same model (no pressure floor, no spool stop,
    no delay; the hysteresis play is held where it is).

    Not used by `advance`; it exists to check the integrator against an independent stiff solver and
    to linearise the plant (exhil/studies/plant_linearize.py).
    """
    g = geometry_from_array(ga)
    beta = par[P_BETA]
    pt = par[P_PT]
    if par[P_PAYLOAD] > 0.0:
        bucket_with_payload(par, z[Z_SOIL])
    t1 = z[0]
    t2 = z[1]
    t3 = z[2]
    w1 = z[3]
    w2 = z[4]
    w3 = z[5]
    lens = cylinder_lengths(g, t1, t2, t3)
    rats = length_ratios(g, t1, t2, t3)
    om = (w1, w2, w3)
    tau = np.zeros(3)
    ps = z[Z_PS]
    qp_total = 0.0
    for i in range(NZ):
        dz_out[i] = 0.0
    for i in range(3):
        r = rats[i]
        y = lens[i] - cyl[CY_RETRACTED, i]
        v = r * om[i]
        if par[P_LUGRE] > 0.0 and cyl[CY_S0, i] > 0.0:
            ff, dff, gv = lugre(v, z[Z_BR + i], cyl[CY_FC, i], cyl[CY_FS, i], cyl[CY_VS, i], cyl[CY_BV, i],
                                cyl[CY_S0, i], cyl[CY_S1, i])
            dz_out[Z_BR + i] = v - cyl[CY_S0, i] * abs(v) * z[Z_BR + i] / gv
        else:
            ff, dff = friction(v, cyl[CY_FC, i], cyl[CY_FS, i], cyl[CY_VS, i], cyl[CY_BV, i], cyl[CY_VT, i])
        fes, ces_i = end_stop(y, v, cyl[CY_STROKE, i], par[P_KES], par[P_CES], par[P_ESRAMP])
        p1 = z[Z_P1 + i]
        p2 = z[Z_P2 + i]
        a1 = cyl[CY_A1, i]
        a2 = cyl[CY_A2, i]
        tau[i] = (a1 * p1 - a2 * p2 - ff + fes - fext[i]) * r
        vol1 = max(cyl[CY_V0C, i] + a1 * y, par[P_VMINF] * cyl[CY_V0C, i])
        vol2 = max(cyl[CY_V0R, i] + a2 * (cyl[CY_STROKE, i] - y), par[P_VMINF] * cyl[CY_V0R, i])
        if par[P_VALVEX] > 0.0:
            q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows_ext(z[Z_X + i], ps, p1, p2, pt,
                                                                  par[P_KV] * cyl[CY_KVS, i], par[P_PLAM],
                                                                  par[P_EPS], par, cyl[CY_RL, i])
        else:
            q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows(z[Z_X + i], ps, p1, p2, pt,
                                                              par[P_KV] * cyl[CY_KVS, i], par[P_PLAM], par[P_EPS])
        q_int = cyl[CY_CINT, i] * (p1 - p2)
        cext = cyl[CY_CEXT, i]
        qo1, go1 = port_valves(p1, pt, par)
        qo2, go2 = port_valves(p2, pt, par)
        c1 = vol1 / beta + cyl[CY_CH1, i]
        c2 = vol2 / beta + cyl[CY_CH2, i]
        dz_out[Z_P1 + i] = (q_pa - q_at - q_int - cext * p1 - a1 * v - qo1) / c1
        dz_out[Z_P2 + i] = (q_pb - q_bt + q_int - cext * p2 + a2 * v - qo2) / c2
        qp_total += q_pa + q_pb
    M11, M12, M13, M22, M23, M33, b1, b2, b3 = rigid_body(par, t1, t2, t3, w1, w2, w3)
    if par[P_SOIL] > 0.0:
        (tn1, tn2, tn3, cs, q11, q12, q13, q22, q23, q33, dig, depth, speed,
         a3) = soil_force(par, t1, t2, t3, w1, w2, w3)
        tau[0] += tn1 - cs * (q11 * w1 + q12 * w2 + q13 * w3)
        tau[1] += tn2 - cs * (q12 * w1 + q22 * w2 + q23 * w3)
        tau[2] += tn3 - cs * (q13 * w1 + q23 * w2 + q33 * w3)
        ms = z[Z_SOIL]
        rate = 0.0
        if depth > 0.0 and ms < par[P_SCAP]:
            rate += par[P_RHOW] * depth * speed
        if a3 > par[P_DUMP] and ms > 0.0:
            rate -= ms / par[P_TDUMP]
        dz_out[Z_SOIL] = rate
    a_1, a_2, a_3 = _solve_sym3(M11, M12, M13, M22, M23, M33, tau[0] - b1, tau[1] - b2, tau[2] - b3)
    dz_out[0] = w1
    dz_out[1] = w2
    dz_out[2] = w3
    dz_out[3] = a_1
    dz_out[4] = a_2
    dz_out[5] = a_3
    q_rel = relief_flow(ps, par[P_PRELIEF], par[P_KRELIEF], par[P_RDELTA])[0]
    qpump, gpump = pump_flow(z, ps, par)
    dz_out[Z_PS] = beta / par[P_VSUP] * (qpump - q_rel - qp_total)
    if par[P_ENGINE] > 0.0:
        dz_out[Z_TE] = (governor_torque(z[Z_WE], par) - z[Z_TE]) / par[P_TAUE]
        dz_out[Z_WE] = (z[Z_TE] - pump_torque(ps, par) - par[P_TAUX]) / par[P_JE]
    wn = par[P_WN]
    zeta = par[P_ZETA]
    tc = par[P_TAUCUR]
    for i in range(3):
        ue = dead_zone(u[i], par[P_DZ])
        if par[P_DRIVE] > 0.0:
            if tc > 0.0:
                dz_out[Z_CUR + i] = (ue - z[Z_CUR + i]) / tc
                ue = z[Z_CUR + i]
            if par[P_HYST] > 0.0:
                ue = z[Z_HYS + i]
        dz_out[Z_X + i] = z[Z_XDOT + i]
        dz_out[Z_XDOT + i] = wn * wn * (ue - z[Z_X + i]) - 2.0 * zeta * wn * z[Z_XDOT + i]
    return dz_out


# ------------------------------------------------------------------------------ equilibrium
@njit(cache=True, nogil=True)
def _chamber_net_flows(i, p1, p2, ps, cyl, par):
    """Net oil flow into the cap and rod chambers of cylinder i at rest, valve centred."""
    if par[P_VALVEX] > 0.0:
        q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows_ext(0.0, ps, p1, p2, par[P_PT],
                                                              par[P_KV] * cyl[CY_KVS, i], par[P_PLAM],
                                                              par[P_EPS], par, cyl[CY_RL, i])
    else:
        q_pa, q_at, q_pb, q_bt, g1, g2, gsi = valve_flows(0.0, ps, p1, p2, par[P_PT], par[P_KV] * cyl[CY_KVS, i],
                                                          par[P_PLAM], par[P_EPS])
    q_int = cyl[CY_CINT, i] * (p1 - p2)
    cext = cyl[CY_CEXT, i]
    if par[P_PORTP] > 0.0 or par[P_ACAV] > 0.0:
        qo1 = port_valves(p1, par[P_PT], par)[0]
        qo2 = port_valves(p2, par[P_PT], par)[0]
        return q_pa - q_at - q_int - cext * p1 - qo1, q_pb - q_bt + q_int - cext * p2 - qo2, q_pa + q_pb
    return q_pa - q_at - q_int - cext * p1, q_pb - q_bt + q_int - cext * p2, q_pa + q_pb


@njit(cache=True, nogil=True)
def holding_pressures(i, force, ps, cyl, par):
    """Chamber pressures of cylinder i holding `force` (N, + = the cylinder pushes) at rest with the
    valve centred, in hydraulic steady state: A1 p1 - A2 p2 = force and both chambers' net leakage
    flows consistent with one (small) drift velocity. Returns (p1, p2, drift velocity m/s).

    The residual is monotonic in p1 (docs/plant.md), so bisection is enough.
    """
    a1 = cyl[CY_A1, i]
    a2 = cyl[CY_A2, i]
    pmin = par[P_PMIN]
    lo = max(pmin, (force + a2 * pmin) / a1)
    hi = lo + 10.0 * (par[P_PRELIEF] + abs(force) / a2)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        p2 = (a1 * mid - force) / a2
        q1, q2, qp = _chamber_net_flows(i, mid, p2, ps, cyl, par)
        if q1 / a1 + q2 / a2 > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-6:
            break
    p1 = 0.5 * (lo + hi)
    p2 = (a1 * p1 - force) / a2
    q1, q2, qp = _chamber_net_flows(i, p1, p2, ps, cyl, par)
    return p1, p2, q1 / a1


@njit(cache=True, nogil=True)
def engine_speed_at(ps, par):
    """Engine speed where the governor's torque carries the pump at ps (plus the auxiliaries)."""
    lo = 0.0
    hi = par[P_WHI]
    load = pump_torque(ps, par) + par[P_TAUX]
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if governor_torque(mid, par) > load:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@njit(cache=True, nogil=True)
def equilibrium(forces, cyl, par, z, p1_out, p2_out, drift_out):
    """Supply and chamber pressures at rest with all valves centred (the reset state).

    forces: (3,) cylinder forces needed to hold the load (N). Fills p1_out, p2_out, drift_out and
    returns the supply pressure, where the pump flow = relief flow + the valves' null leakage. With
    an engine, z[Z_WE] and z[Z_TE] are set to its steady speed and torque at that pressure.
    """
    ps = par[P_PRELIEF] + par[P_QPUMP] / par[P_KRELIEF]
    engine_on = par[P_ENGINE] > 0.0
    pump_ext = engine_on or par[P_CPLEAK] > 0.0
    for _ in range(6):
        for i in range(3):
            p1, p2, vd = holding_pressures(i, forces[i], ps, cyl, par)
            p1_out[i] = p1
            p2_out[i] = p2
            drift_out[i] = vd
        lo = par[P_PMIN]
        hi = par[P_PRELIEF] + 10.0 * par[P_QPUMP] / par[P_KRELIEF]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            qp = 0.0
            for i in range(3):
                qp += _chamber_net_flows(i, p1_out[i], p2_out[i], mid, cyl, par)[2]
            q_rel = relief_flow(mid, par[P_PRELIEF], par[P_KRELIEF], par[P_RDELTA])[0]
            if pump_ext:
                if engine_on:
                    z[Z_WE] = engine_speed_at(mid, par)
                q_pump = pump_flow(z, mid, par)[0]
            else:
                q_pump = par[P_QPUMP]
            if q_pump - q_rel - qp > 0.0:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-6:
                break
        ps = 0.5 * (lo + hi)
    if engine_on:
        z[Z_WE] = engine_speed_at(ps, par)
        z[Z_TE] = pump_torque(ps, par) + par[P_TAUX]
    return ps
