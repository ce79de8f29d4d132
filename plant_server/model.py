"""The excavator plant: boom/arm/bucket linkage driven by three valve-controlled asymmetric cylinders.

Pure math: no I/O, no clock. Given a control period, valve commands and rod loads, `step` returns the
new state; the compiled kernels are in `plant_server.hydraulics`, the equations in docs/plant.md.

    plant = ExcavatorPlant(load_machine())
    plant.reset(positions)                                    # (3,) m, at rest, valves centred
    state = plant.step(0.001, spool_commands, external_forces)  # (3,) -1..1, (3,) N (+ opposes extension)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from exhil_lib import array_table, linkage
from exhil_lib.array_table import address_table, view_F, view_f, view_i
from exhil_lib.errors import BadValue
from exhil_lib.jit_cache import forget_stale_caches
from exhil_lib.linkage import Linkage
from exhil_lib.machine import JOINTS, Integration, Machine
from plant_server import hydraulics as hy
from plant_server.plant_model import PlantModel, PlantState  # noqa: F401 - PlantState: where callers find it

# numba keys each cache on its own file: this one's kernels compile in the integrator's (and the linkage's
# it inlines) and the table's views
forget_stale_caches(__file__, hy.__file__, linkage.__file__, array_table.__file__)

#: largest integration substep by default, s (docs/plant.md, "Integration": stable far beyond this, the
#: size is set by accuracy; 20 substeps per 1 ms control period); a machine's [integration] sets its own
MAX_SUBSTEP = Integration.max_substep
#: the end-stop damper ramps in over this overtravel, m
END_STOP_DAMPING_RAMP = 1.0e-4
#: width of the relief valve's rounded opening corner, as a fraction of relief_override
RELIEF_ONSET_FRACTION = 0.05
#: chamber volumes are kept above this fraction of their dead volume (overtravel into the end stop)
MIN_VOLUME_FRACTION = 0.1
#: the anti-cavitation checks' rated flow is given at this drop beyond cracking, Pa
ANTI_CAVITATION_RATED_DROP = 5.0e5


_SHAPE3 = (3,)


def _vector3(v, name: str) -> np.ndarray:
    a = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
    if a.shape != _SHAPE3:
        raise ValueError(f"{name} must have 3 values (boom, arm, bucket), got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    return a


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices, no scipy)."""
    norm = float(np.abs(a).sum(axis=1).max())
    k = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    b = a / 2.0**k
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for n in range(1, 20):
        term = term @ b / n
        result = result + term
    for _ in range(k):
        result = result @ result
    return result


def spool_transition(natural_frequency_hz: float, damping_ratio: float, h: float):
    """Exact zero-order-hold discretisation of x'' = wn^2 (u - x) - 2 zeta wn x' over h seconds.

    Returns (Phi (2, 2), Gamma (2,)): [x, x']_{k+1} = Phi [x, x']_k + Gamma u_k.
    """
    wn = 2.0 * math.pi * natural_frequency_hz
    aug = np.zeros((3, 3))
    aug[0, 1] = 1.0
    aug[1, 0] = -wn * wn
    aug[1, 1] = -2.0 * damping_ratio * wn
    aug[1, 2] = wn * wn
    e = _expm(aug * h)
    return e[:2, :2].copy(), e[:2, 2].copy()


# --------------------------------------------------------------------------- oil temperature
def walther_viscosity(fluid, temperature_c: float) -> float:
    """Kinematic viscosity (mm^2/s) of the oil at temperature_c, by Walther's equation (ASTM D341)
    through the oil's two catalogue points at 40 and 100 degC: log log (nu + 0.7) = A - B log T."""
    t40, t100 = 313.15, 373.15
    w40 = math.log10(math.log10(fluid.viscosity_40 + 0.7))
    w100 = math.log10(math.log10(fluid.viscosity_100 + 0.7))
    b = (w40 - w100) / (math.log10(t100) - math.log10(t40))
    a = w40 + b * math.log10(t40)
    return 10.0 ** (10.0 ** (a - b * math.log10(temperature_c + 273.15))) - 0.7


class OilState(NamedTuple):
    """What the run's oil temperature does to the machine file's values (factors 1 at the reference
    temperature; `scaled` False: no temperature given, no scaling at all)."""

    scaled: bool
    viscosity: float             # mm^2/s at the run's temperature (the reference one if none given)
    viscosity_ratio: float       # nu / nu_ref
    bulk_modulus: float          # Pa


def oil_state(machine: Machine) -> OilState:
    f = machine.fluid
    nu_ref = walther_viscosity(f, f.reference_temperature)
    if f.temperature is None:
        return OilState(False, nu_ref, 1.0, machine.bulk_modulus)
    nu = walther_viscosity(f, f.temperature)
    beta = machine.bulk_modulus * math.exp(-f.bulk_modulus_temperature_coefficient
                                           * (f.temperature - f.reference_temperature))
    return OilState(True, nu, nu / nu_ref, beta)


def line_resistance(machine: Machine, cylinder, viscosity_mm2s: float) -> float:
    """Laminar (Hagen-Poiseuille) resistance of one hose, Pa s/m^3: 128 mu L / (pi d^4)."""
    mu = machine.density * viscosity_mm2s * 1e-6
    d = cylinder.hose_inner_diameter
    return 128.0 * mu * cylinder.hose_length / (math.pi * d**4)


def zelenin_coefficient(soil) -> float:
    """F = coefficient * (depth in m)^1.35 N: Zelenin's 10 C h^1.35 (1 + 2.6 b)(1 + 0.0075 beta) z with
    h in cm (docs/plant.md)."""
    return (10.0 * soil.blow_count * 100.0**1.35 * (1.0 + 2.6 * soil.bucket_width)
            * (1.0 + 0.0075 * soil.cutting_angle) * soil.tooth_factor)


def _check_flow_curve(curve) -> list[tuple[float, float]]:
    pts = [(float(a), float(b)) for a, b in curve]
    if not pts:
        return pts
    xs = [a for a, _ in pts]
    ys = [b for _, b in pts]
    if (len(pts) < 2 or len(pts) > hy.N_CURVE or pts[0] != (0.0, 0.0) or pts[-1] != (1.0, 1.0)
            or any(b <= a for a, b in zip(xs, xs[1:])) or any(b < a for a, b in zip(ys, ys[1:]))):
        raise BadValue(f"valves.flow_curve: 2 to {hy.N_CURVE} points from (0, 0) to (1, 1), opening "
                       f"increasing and flow not decreasing; got {pts}")
    return pts


def pack_parameters(machine: Machine) -> tuple[np.ndarray, np.ndarray]:
    """The machine description as the kernels' flat tables: (cyl (N_CY, 3), par (N_P,))."""
    cyl = np.zeros((hy.N_CY, 3))
    for i, j in enumerate(JOINTS):
        c = machine.cylinders[j]
        cyl[hy.CY_A1, i] = c.cap_area
        cyl[hy.CY_A2, i] = c.rod_area
        cyl[hy.CY_STROKE, i] = c.stroke
        cyl[hy.CY_RETRACTED, i] = c.retracted_length
        cyl[hy.CY_V0C, i] = c.dead_volume_cap
        cyl[hy.CY_V0R, i] = c.dead_volume_rod
        cyl[hy.CY_FC, i] = c.coulomb_friction
        cyl[hy.CY_FS, i] = c.static_friction
        cyl[hy.CY_VS, i] = c.stribeck_velocity
        cyl[hy.CY_BV, i] = c.viscous_friction
        cyl[hy.CY_VT, i] = c.friction_smoothing_velocity
        cyl[hy.CY_CINT, i] = c.internal_leakage
        cyl[hy.CY_CEXT, i] = c.external_leakage
        cyl[hy.CY_KVS, i] = c.valve_flow_scale

    oil = oil_state(machine)
    beta = oil.bulk_modulus
    if oil.scaled:
        # laminar leakage paths pass 1/viscosity; the seals' viscous friction ~ viscosity^exponent
        fr = oil.viscosity_ratio ** machine.fluid.friction_viscosity_exponent
        for i, j in enumerate(JOINTS):
            cyl[hy.CY_CINT, i] /= oil.viscosity_ratio
            cyl[hy.CY_CEXT, i] /= oil.viscosity_ratio
            cyl[hy.CY_BV, i] *= fr
    for i, j in enumerate(JOINTS):
        c = machine.cylinders[j]
        if c.hose_length > 0.0:
            volume = math.pi * c.hose_inner_diameter**2 / 4.0 * c.hose_length
            compliance = volume * (1.0 / beta + 1.0 / machine.lines.hose_wall_bulk_modulus)
            cyl[hy.CY_CH1, i] = compliance
            cyl[hy.CY_CH2, i] = compliance
            cyl[hy.CY_RL, i] = line_resistance(machine, c, oil.viscosity)
        cyl[hy.CY_S0, i] = c.bristle_stiffness
        cyl[hy.CY_S1, i] = c.bristle_damping

    v, s = machine.valves, machine.supply
    par = np.zeros(hy.N_P)
    par[hy.P_BETA] = beta
    par[hy.P_KV] = v.flow_coefficient
    par[hy.P_PLAM] = v.laminar_pressure
    # null leakage: two paths P->A->T and P->B->T, each through two edges opened eps/2, half the drop each
    edge_root = hy.orifice_root(0.5 * v.null_leakage_pressure_drop, v.laminar_pressure)[0]
    null_leakage = v.null_leakage_flow / oil.viscosity_ratio if oil.scaled else v.null_leakage_flow
    par[hy.P_EPS] = null_leakage / (v.flow_coefficient * edge_root)
    par[hy.P_PT] = s.tank_pressure
    par[hy.P_QPUMP] = s.pump_flow
    par[hy.P_PRELIEF] = s.relief_pressure
    par[hy.P_KRELIEF] = s.pump_flow / s.relief_override
    par[hy.P_RDELTA] = RELIEF_ONSET_FRACTION * s.relief_override
    par[hy.P_VSUP] = s.volume
    par[hy.P_PMIN] = machine.cavitation_pressure
    par[hy.P_KES] = machine.end_stop_stiffness
    par[hy.P_CES] = machine.end_stop_damping
    par[hy.P_ESRAMP] = END_STOP_DAMPING_RAMP
    par[hy.P_GRAV] = machine.gravity
    par[hy.P_DZ] = v.dead_zone
    for i, j in enumerate(JOINTS):
        link = machine.links[j]
        par[hy.P_M + i] = link.mass
        par[hy.P_I + i] = link.inertia
        par[hy.P_CX + i] = link.com[0]
        par[hy.P_CZ + i] = link.com[1]
    par[hy.P_L1] = machine.links["boom"].length
    par[hy.P_L2] = machine.links["arm"].length
    par[hy.P_VMINF] = MIN_VOLUME_FRACTION
    par[hy.P_WN] = 2.0 * math.pi * v.natural_frequency
    par[hy.P_ZETA] = v.damping_ratio
    scheme = machine.integration.scheme
    if scheme not in hy.SCHEMES:
        raise BadValue(f"integration.scheme must be one of {', '.join(hy.SCHEMES)}, got {scheme!r}")
    par[hy.P_SCHEME] = hy.SCHEMES.index(scheme)
    _pack_nonidealities(machine, oil, cyl, par)
    return cyl, par


def _pack_nonidealities(machine: Machine, oil: OilState, cyl: np.ndarray, par: np.ndarray) -> None:
    v, s = machine.valves, machine.supply
    curve = _check_flow_curve(v.flow_curve)
    if not 0.0 <= v.overlap < 1.0:
        raise BadValue(f"valves.overlap must be in 0 .. 1 (of spool travel), got {v.overlap}")
    par[hy.P_OVERLAP] = v.overlap
    par[hy.P_NCURVE] = len(curve)
    for k, (a, b) in enumerate(curve):
        par[hy.P_CURVE_X + k] = a
        par[hy.P_CURVE_Y + k] = b
    par[hy.P_HYST] = 0.5 * v.hysteresis
    par[hy.P_TAUCUR] = v.current_time_constant
    par[hy.P_PC] = v.compensator_pressure
    par[hy.P_PCDELTA] = 0.05 * v.compensator_pressure
    par[hy.P_CHECK] = 1.0 if v.load_check else 0.0
    par[hy.P_CHECKCRACK] = v.load_check_cracking_pressure
    par[hy.P_PORTP] = v.port_relief_pressure
    par[hy.P_KPORT] = v.port_relief_rated_flow / v.port_relief_override
    par[hy.P_PORTDELTA] = RELIEF_ONSET_FRACTION * v.port_relief_override
    par[hy.P_ACAV] = 1.0 if v.anti_cavitation else 0.0
    par[hy.P_ACAVCRACK] = v.anti_cavitation_cracking_pressure
    par[hy.P_KACAV] = v.anti_cavitation_rated_flow / ANTI_CAVITATION_RATED_DROP
    par[hy.P_ACAVDELTA] = RELIEF_ONSET_FRACTION * ANTI_CAVITATION_RATED_DROP
    # pump: volumetric efficiency as a laminar leakage ~ pressure / viscosity
    leak = (1.0 - s.volumetric_efficiency) * s.pump_flow / s.relief_pressure
    par[hy.P_CPLEAK] = leak / oil.viscosity_ratio if oil.scaled else leak
    par[hy.P_DRAD] = s.pump_displacement / (2.0 * math.pi)
    par[hy.P_RATIO] = 1.0
    e = machine.engine
    if e.enabled:
        if not e.high_idle_speed > e.rated_speed > 0.0 or e.max_torque < e.rated_torque:
            raise BadValue("engine: needs high_idle_speed > rated_speed > 0 and max_torque >= rated_torque")
        par[hy.P_ENGINE] = 1.0
        par[hy.P_RATIO] = e.pump_ratio
        par[hy.P_WHI] = e.high_idle_speed * 2.0 * math.pi / 60.0
        par[hy.P_WRATED] = e.rated_speed * 2.0 * math.pi / 60.0
        par[hy.P_TRATED] = e.rated_torque
        par[hy.P_TMAX] = e.max_torque
        par[hy.P_JE] = e.inertia
        par[hy.P_TAUE] = e.torque_time_constant
        par[hy.P_ETAHM] = s.mechanical_efficiency
        par[hy.P_TAUX] = e.auxiliary_torque
    soil = machine.soil
    if soil.enabled:
        par[hy.P_SOIL] = 1.0
        par[hy.P_SURF] = soil.surface_height
        par[hy.P_KZ] = zelenin_coefficient(soil)
        par[hy.P_PSI] = soil.normal_ratio
        par[hy.P_SVS] = soil.smoothing_velocity
        par[hy.P_RHOW] = soil.density * soil.bucket_width
        par[hy.P_SCAP] = soil.density * soil.capacity
        par[hy.P_DUMP] = math.radians(soil.dump_angle)
        par[hy.P_TDUMP] = soil.dump_time_constant
    bucket = machine.links["bucket"]
    par[hy.P_BKT_M] = bucket.mass
    par[hy.P_BKT_I] = bucket.inertia
    par[hy.P_BKT_CX] = bucket.com[0]
    par[hy.P_BKT_CZ] = bucket.com[1]
    par[hy.P_PAY_M] = machine.payload.mass
    par[hy.P_PAY_X] = machine.payload.com[0]
    par[hy.P_PAY_Z] = machine.payload.com[1]
    par[hy.P_PAYLOAD] = 1.0 if (machine.payload.mass > 0.0 or soil.enabled) else 0.0
    par[hy.P_L3] = bucket.length
    par[hy.P_FOOTX] = machine.linkage_geometry.foot_x
    par[hy.P_FOOTZ] = machine.linkage_geometry.foot_z
    par[hy.P_VALVEX] = 1.0 if (v.overlap > 0.0 or curve or v.compensator_pressure > 0.0 or v.load_check
                               or np.any(cyl[hy.CY_RL] > 0.0)) else 0.0
    par[hy.P_HOSES] = 1.0 if np.any(cyl[hy.CY_CH1] > 0.0) else 0.0
    par[hy.P_LUGRE] = 1.0 if np.any(cyl[hy.CY_S0] > 0.0) else 0.0
    par[hy.P_DRIVE] = 1.0 if (v.hysteresis > 0.0 or v.current_time_constant > 0.0) else 0.0


class ExcavatorPlant(PlantModel):
    """The nonlinear plant; one `step` per control period, substepped inside one compiled call (the
    built-in implementation of plant_server.plant_model.PlantModel; the machine's `integration`: substep
    size and scheme)."""

    def __init__(self, machine: Machine, max_substep: float | None = None):
        self.machine = machine
        self.description = f"the built-in model of {machine.name}"
        self.linkage = Linkage(machine.linkage_geometry)
        self.strokes = np.array(machine.strokes, dtype=float)
        # the machine's own substep (its [integration] table) unless the caller gives one
        self.max_substep = float(machine.integration.max_substep if max_substep is None else max_substep)
        if not self.max_substep > 0.0:
            raise BadValue(f"integration.max_substep must be positive, got {self.max_substep!r}")
        self._g = np.array(machine.linkage_geometry, dtype=np.float64)
        self._cyl, self._par = pack_parameters(machine)
        self._z = np.zeros(hy.NZ)
        self._out = np.zeros(hy.N_OUT)
        self._zeros3 = np.zeros(3)
        self._dt = -1.0
        self._nsub = 1
        self._h = 0.0
        self._time = 0.0
        self._t_base = 0.0
        self._steps = 0
        self._delay_periods = 0
        self._delay_substeps = 0
        self._history = np.zeros((1, 3))   # the valve drivers' command history (a ring), set with dt
        self.kernel_state = None           # plant_kernel_step's arrays, made with dt (compiled_step)
        self._table = None                 # ... their addresses, for `advance` (made with them)
        #: drift velocities (m/s) that the leakage explains at the reset pose, valves centred
        self.drift_velocities = np.zeros(3)
        self._state: PlantState | None = None
        self._state_due = False            # `advance` has stepped: `state` is built when first read
        self.reset(0.5 * self.strokes)
        self._load_integrator()

    def _load_integrator(self) -> None:
        """numba loads the compiled integrator from its cache on its first call: make that call here, on
        copies of the state, so that it is not the first tick's (~0.1 s: a deadline missed in real time)."""
        z, out, u = self._z.copy(), self._out.copy(), self._zeros3
        hy.advance(z, self._cyl.copy(), self._par.copy(), self._g.copy(), u, u, 0, u, 1, 1e-4, out)
        copies = (z, self._cyl.copy(), self._par.copy(), self._g.copy(), out, np.zeros((1, 3)),
                  np.array([1, 0, 0, 0, 0], dtype=np.int64), np.array([1e-4]))
        _plant_kernel_step_at(address_table(copies), u, u)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_table"] = None             # the addresses are this object's arrays' (a copy has its own)
        return state

    # ---------------------------------------------------------------------------- set-up
    def _set_dt(self, dt: float) -> None:
        if not dt > 0.0:
            raise ValueError(f"dt must be positive, got {dt!r}")
        self._nsub = max(1, int(math.ceil(dt / self.max_substep - 1e-9)))
        self._h = dt / self._nsub
        phi, gam = spool_transition(self.machine.valves.natural_frequency,
                                    self.machine.valves.damping_ratio, self._h)
        self._par[hy.P_PHI:hy.P_PHI + 4] = phi.ravel()
        self._par[hy.P_GAM:hy.P_GAM + 2] = gam
        tau = self.machine.valves.current_time_constant
        self._par[hy.P_ACUR] = -math.expm1(-self._h / tau) if tau > 0.0 else 0.0
        # the valve drivers' delay: whole periods through the command history, the rest as the
        # first substeps of a period still on the previous command
        delay = self.machine.valves.delay
        periods = int(math.floor(delay / dt + 1e-9))
        self._delay_periods = periods
        self._delay_substeps = min(self._nsub, int(math.ceil((delay - periods * dt) / self._h - 1e-9)))
        self._history = np.zeros((periods + 2 if delay > 0.0 else 1, 3))
        self._ints = np.array([self._nsub, periods, self._delay_substeps, 0, 1 if delay > 0.0 else 0],
                              dtype=np.int64)
        self.kernel_state = (self._z, self._cyl, self._par, self._g, self._out, self._history, self._ints,
                             np.array([self._h]))
        self._table = None
        self._dt = dt
        self._t_base = self._time  # time = t_base + steps * dt, no drift from summing dt
        self._steps = 0

    def compiled_step(self, dt: float):
        """Set the control period (as the first `step` of that dt does) and return the arrays that
        `plant_kernel_step` advances: a compiled loop steps the plant with them, no Python per period.
        None for a subclass whose `step` does more (plant_model.PlantModel.compiled_step)."""
        if type(self).step is not _BUILT_IN_STEP:
            return None
        if dt != self._dt:
            self._set_dt(dt)
        return self.kernel_state

    @property
    def sensors(self):
        return self.machine.sensors

    @property
    def substeps(self) -> int:
        """Substeps per `step` at the current dt."""
        return self._nsub

    @property
    def time(self) -> float:
        return self._time

    # ---------------------------------------------------------------------------- kinematics & loads
    def joint_angles(self, positions) -> np.ndarray:
        """Cylinder positions (m) -> joint angles (rad)."""
        return self.linkage.joint_angles(positions)

    def mass_matrix(self, joint_angles) -> np.ndarray:
        """(3, 3) joint-space mass matrix M(theta), kg m^2."""
        t = np.asarray(joint_angles, dtype=float)
        m11, m12, m13, m22, m23, m33, *_ = hy.rigid_body(self._par, t[0], t[1], t[2], 0.0, 0.0, 0.0)
        return np.array([[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]])

    def bias_torques(self, joint_angles, joint_rates) -> np.ndarray:
        """C(theta, omega) omega + G(theta), N m (M theta'' + bias = tau)."""
        t = np.asarray(joint_angles, dtype=float)
        w = np.asarray(joint_rates, dtype=float)
        return np.array(hy.rigid_body(self._par, t[0], t[1], t[2], w[0], w[1], w[2])[6:])

    def gravity_torques(self, joint_angles) -> np.ndarray:
        """G(theta): joint torques that hold the linkage at rest, N m."""
        t = np.asarray(joint_angles, dtype=float)
        return np.array(hy.gravity_torques(self._par, t[0], t[1], t[2]))

    def static_cylinder_forces(self, joint_angles) -> np.ndarray:
        """Gravity load on each cylinder at rest, N: the piston force A1 p1 - A2 p2 that holds the
        linkage (positive = the cylinder must push, i.e. gravity tends to retract it)."""
        t = np.asarray(joint_angles, dtype=float)
        return self.gravity_torques(t) / self.linkage.length_ratios(t)

    def static_cylinder_forces_at(self, positions) -> np.ndarray:
        """`static_cylinder_forces` at cylinder positions (m)."""
        return self.static_cylinder_forces(self.joint_angles(positions))

    # ---------------------------------------------------------------------------- simulation
    def reset(self, positions, external_forces=None) -> PlantState:
        """At rest at `positions` (m), valves centred, in static and hydraulic equilibrium.

        The chamber pressures hold gravity plus `external_forces` (N, + opposes extension) with the
        leakage flows balanced (the remaining drift is `drift_velocities`); the supply pressure is
        where the relief valve passes the pump flow less the valves' null leakage.
        """
        y = np.asarray(positions, dtype=float).reshape(3)
        if np.any(y < -1e-3) or np.any(y > self.strokes + 1e-3):
            raise ValueError(f"positions {y} outside the strokes {self.strokes}")
        y = np.clip(y, 0.0, self.strokes)
        fext = self._zeros3 if external_forces is None else _vector3(external_forces, "external_forces")
        if self._par[hy.P_PAYLOAD] > 0.0:
            hy.bucket_with_payload(self._par, 0.0)     # the fixed payload, no soil yet
        theta = self.joint_angles(y)
        hold = self.static_cylinder_forces(theta) + fext
        p1 = np.empty(3)
        p2 = np.empty(3)
        drift = np.empty(3)
        z = self._z
        z[:] = 0.0
        ps = hy.equilibrium(hold, self._cyl, self._par, z, p1, p2, drift)
        z[hy.Z_THETA:hy.Z_THETA + 3] = theta
        z[hy.Z_P1:hy.Z_P1 + 3] = p1
        z[hy.Z_P2:hy.Z_P2 + 3] = p2
        z[hy.Z_PS] = ps
        self.drift_velocities = drift
        self._time = 0.0
        self._t_base = 0.0
        self._steps = 0
        self._history[:] = 0.0
        hy.outputs(z, self._cyl, self._par, self._g, self._out)
        self.state = self._make_state()
        return self.state

    def step(self, dt: float, spool_commands, external_forces=None) -> PlantState:
        """Advance one control period of dt seconds with the commands and loads held over it."""
        if dt != self._dt:
            self._set_dt(dt)
        u = spool_commands
        if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != _SHAPE3 \
                or not u.flags.c_contiguous:
            u = _vector3(u, "spool_commands")
        f = external_forces
        if f is None:
            f = self._zeros3
        elif type(f) is not np.ndarray or f.dtype != np.float64 or f.shape != _SHAPE3 \
                or not f.flags.c_contiguous:
            f = _vector3(f, "external_forces")
        self.advance(dt, u, f)
        return self.state

    def advance(self, dt: float, u: np.ndarray, f: np.ndarray) -> None:
        """`step` without its checks and its PlantState: the plant node's tick (u, f: its own float64 (3,)
        C-contiguous arrays). `state` is built from the outputs when it is first read; `live_positions`
        shows the positions at once."""
        if dt != self._dt:
            self._set_dt(dt)
        table = self._table
        if table is None:
            table = self._table = address_table(self.kernel_state)
        _plant_kernel_step_at(table, u, f)
        self._steps += 1
        self._time = self._t_base + self._steps * dt
        self._state_due = True

    @property
    def state(self) -> PlantState | None:
        """The last state (reset's or step's): fresh copies, safe to keep."""
        if self._state_due:
            self._state = self._make_state()
            self._state_due = False
        return self._state

    @state.setter
    def state(self, value: PlantState | None) -> None:
        self._state = value
        self._state_due = False

    @property
    def live_positions(self) -> np.ndarray:
        """The cylinder positions (3,) m of the last state, as an array the model updates in place at each
        step (the node's sensors read it every tick; `state.positions` is a copy)."""
        return self._out[0:3]

    @property
    def live_spools(self) -> np.ndarray:
        """The actual spool positions (3,) of the last state, updated in place as `live_positions`."""
        return self._out[15:18]

    def _make_state(self) -> PlantState:
        c = self._out.copy()
        return PlantState(self._time, c[0:3], c[3:6], c[6:9], c[9:12], c[12:15], c[15:18],
                          c.item(18), c.item(19), c.item(20), c.item(21), c.item(22), c.item(23))

    # ---------------------------------------------------------------------------- introspection
    def state_vector(self) -> np.ndarray:
        """A copy of the integrator's state (layout in plant_server.hydraulics)."""
        return self._z.copy()

    def load_state(self, z) -> PlantState:
        """Continue from the integrator state z, a `state_vector()` of a plant of the same machine (time
        and the valve drivers' command history stay this plant's): to restart one integration from
        another's state (exhil/studies/plant_accuracy.py)."""
        z = np.asarray(z, dtype=np.float64)
        if z.shape != self._z.shape:
            raise ValueError(f"state vector must have {self._z.size} values, got shape {z.shape}")
        self._z[:] = z
        hy.outputs(self._z, self._cyl, self._par, self._g, self._out)
        self.state = self._make_state()
        return self.state

    def derivatives(self, z, spool_commands, external_forces=None) -> np.ndarray:
        """Continuous-time dz/dt of the same model (for checking the integrator)."""
        f = self._zeros3 if external_forces is None else np.asarray(external_forces, float)
        return hy.derivatives(np.asarray(z, float), self._cyl, self._par, self._g,
                              np.asarray(spool_commands, float), np.asarray(f, float), np.empty(hy.NZ))

    @property
    def null_leakage_opening(self) -> float:
        """Opening of each metering edge of a centred valve, fraction of full travel."""
        return 0.5 * float(self._par[hy.P_EPS])


_BUILT_IN_STEP = ExcavatorPlant.step     # (the class's own: a study may rebind the module's name to a subclass)

# plant_kernel_step's integers (ExcavatorPlant.kernel_state[6])
K_NSUB, K_DELAY_PERIODS, K_DELAY_SUBSTEPS, K_HEAD, K_HAS_DELAY = range(5)


@njit(cache=True, nogil=True)
def plant_kernel_step(state, u, f):
    """One control period of the built-in model, in place: `ExcavatorPlant.step`'s integration (the
    node's) and the bus-free simulation's compiled loop both call it. state: `ExcavatorPlant.compiled_step(dt)`;
    u: (3,) valve commands held over the period, f: (3,) external forces (N). With a valve-driver delay the
    drivers apply a command `delay` after it arrived: the ring `history` holds the last periods + 2
    commands, the oldest at `ints[K_HEAD]`."""
    z, cyl, par, g, out, history, ints, h = state
    if ints[K_HAS_DELAY] == 0:
        hy.advance(z, cyl, par, g, u, u, 0, f, ints[K_NSUB], h[0], out)
        return
    n = history.shape[0]
    newest = ints[K_HEAD]
    history[newest, 0], history[newest, 1], history[newest, 2] = u[0], u[1], u[2]
    ints[K_HEAD] = newest + 1 if newest + 1 < n else 0
    m = ints[K_DELAY_PERIODS]
    applied = (newest - m) % n
    before = (newest - m - 1) % n
    hy.advance(z, cyl, par, g, history[applied], history[before], ints[K_DELAY_SUBSTEPS], f, ints[K_NSUB], h[0],
               out)


@njit(cache=True, nogil=True)
def _plant_kernel_step_at(table, u, f):
    """plant_kernel_step over `ExcavatorPlant.kernel_state` given by the table of its addresses
    (exhil_lib/array_table.py: one array unboxed instead of eight on a call from Python)."""
    state = (view_f(table, 0), view_F(table, 1), view_f(table, 2), view_f(table, 3), view_f(table, 4),
             view_F(table, 5), view_i(table, 6), view_f(table, 7))
    plant_kernel_step(state, u, f)
