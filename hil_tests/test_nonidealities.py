"""The non-idealities of a real machine in the plant model (docs/plant.md, "Non-idealities").

Each is a machine-file parameter, off in the paper's machine. These tests check that off means off
(bit for bit), and that each one, switched on alone on the paper's machine, does what the physics
says: known answers computed here from the parameters, not read back from the model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS, load_machine, parameter_paths, set_parameter, with_plant_overrides
from plant_server import hydraulics as hy
from plant_server.model import ExcavatorPlant, walther_viscosity, zelenin_coefficient

DT = 1e-3


@pytest.fixture(scope="module")
def paper():
    return load_machine()


@pytest.fixture(scope="module")
def realistic():
    return load_machine("realistic")


def run(plant, steps, u, f=None):
    u = np.asarray(u, dtype=float)
    f = None if f is None else np.asarray(f, dtype=float)
    for _ in range(steps):
        st = plant.step(DT, u, f)
    return st


def _random_drive(plant, steps=3000, seed=3):
    """A busy trajectory (random levels with a position keeper, random rod loads): the state after
    each step, for bit-for-bit comparisons."""
    rng = np.random.default_rng(seed)
    plant.reset(0.5 * plant.strokes, [1000.0, -500.0, 300.0])
    out = np.empty((steps, hy.NZ))
    u = np.zeros(3)
    f = np.zeros(3)
    for k in range(steps):
        if k % 150 == 0:
            u = rng.uniform(-1, 1, 3)
            f = rng.uniform(-5e3, 5e3, 3)
        cmd = np.clip(u + 4.0 * (0.5 * plant.strokes - plant.state.positions) / plant.strokes, -1, 1)
        plant.step(DT, cmd, f)
        out[k] = plant.state_vector()
    return out


# ------------------------------------------------------------------------------ off means off
OFF_VALUES = {
    "valves.overlap": 0.0, "valves.flow_curve": [], "valves.hysteresis": 0.0, "valves.delay": 0.0,
    "valves.current_time_constant": 0.0, "valves.compensator_pressure": 0.0, "valves.load_check": False,
    "valves.port_relief_pressure": 0.0, "valves.anti_cavitation": False, "supply.volumetric_efficiency": 1.0,
    "engine.rated_torque": 0.0, "payload.mass": 0.0, "soil.blow_count": 0.0,
    **{f"cylinders.{j}.hose_length": 0.0 for j in JOINTS},
    **{f"cylinders.{j}.bristle_stiffness": 0.0 for j in JOINTS},
}


def test_every_non_ideality_at_its_off_value_is_the_papers_machine_bit_for_bit(paper, realistic):
    """The realistic machine with each non-ideality set to its off value (and its other parameters
    left as they are) integrates exactly as the paper's machine: the switches really switch off."""
    reference = _random_drive(ExcavatorPlant(paper))
    off = with_plant_overrides(realistic, OFF_VALUES)
    # what the realistic layer changes that is not a non-ideality: the paper's values back
    off = with_plant_overrides(off, {"valves.dead_zone": paper.valves.dead_zone,
                                     "integration.max_substep": paper.integration.max_substep,
                                     **{f"cylinders.{j}.static_friction": paper.cylinders[j].static_friction
                                        for j in JOINTS}})
    off = set_parameter(off, "fluid.temperature", off.fluid.reference_temperature)
    assert np.array_equal(_random_drive(ExcavatorPlant(off)), reference)


def test_oil_at_the_reference_temperature_changes_nothing(paper):
    warm = set_parameter(paper, "fluid.temperature", paper.fluid.reference_temperature)
    assert np.array_equal(_random_drive(ExcavatorPlant(warm), 1000), _random_drive(ExcavatorPlant(paper), 1000))


CAMPAIGN_VARIATIONS = [  # issue 11: what a robustness campaign samples
    "cylinders.boom.valve_flow_scale", "valves.overlap", "valves.hysteresis", "cylinders.arm.internal_leakage",
    "cylinders.bucket.coulomb_friction", "cylinders.bucket.static_friction", "payload.mass",
    "fluid.temperature", "sensors.noise_rms", "sensors.frame_loss"]


def test_every_machine_parameter_is_reachable_by_its_dotted_path(realistic):
    paths = parameter_paths(realistic)
    assert set(CAMPAIGN_VARIATIONS) <= set(paths)
    for path, value in paths.items():
        assert set_parameter(realistic, path, value) == realistic, path
    changed = with_plant_overrides(realistic, {"valves": {"overlap": 0.13}, "sensors.frame_loss": 1e-3,
                                               "cylinders": {"arm": {"internal_leakage": 5e-13}}})
    assert (changed.valves.overlap, changed.sensors.frame_loss, changed.cylinders["arm"].internal_leakage) == \
        (0.13, 1e-3, 5e-13)
    for bad, match in (("valves.overlapp", "overlapp"), ("cylinders.stick.bore", "stick"),
                       ("cylinders.arm.stroke", "geometry"), ("sensors.seed", "int")):
        with pytest.raises(BadValue, match=match):
            set_parameter(realistic, bad, 1.5)


# ------------------------------------------------------------------------------ the valve
def test_overlapped_spool_meters_nothing_within_its_overlap_then_follows_the_flow_curve(paper, realistic):
    v = realistic.valves
    m = with_plant_overrides(paper, {"valves.dead_zone": 0.0, "valves.overlap": v.overlap,
                                     "valves.flow_curve": [list(p) for p in v.flow_curve]})
    plant = ExcavatorPlant(m)
    y0 = np.array([0.5, 0.35, 0.5]) * plant.strokes
    plant.reset(y0)
    st = run(plant, 300, [0.0, 0.9 * v.overlap, 0.0])
    assert st.spools[1] == pytest.approx(0.9 * v.overlap, rel=1e-3)     # the spool moved ...
    assert abs(st.positions[1] - y0[1]) < 0.1e-3                         # ... the cylinder did not
    # beyond it: the speed of the paper's (linear) valve at the opening the curve gives
    u = 0.5
    s = (u - v.overlap) / (1.0 - v.overlap)
    xs, ys = zip(*v.flow_curve)
    opening = float(np.interp(s, xs, ys))
    plant.reset(y0)
    curved = run(plant, 500, [0.0, u, 0.0]).velocities[1]
    linear = ExcavatorPlant(with_plant_overrides(paper, {"valves.dead_zone": 0.0}))
    linear.reset(y0)
    straight = run(linear, 500, [0.0, opening, 0.0]).velocities[1]
    assert curved == pytest.approx(straight, rel=0.01)
    assert curved < 0.7 * u * straight / opening                          # progressive: less than linear


def test_flow_curve_must_rise_from_0_0_to_1_1(paper):
    with pytest.raises(BadValue, match="flow_curve"):
        ExcavatorPlant(with_plant_overrides(paper, {"valves.flow_curve": [[0.0, 0.0], [0.5, 0.7], [0.4, 1.0]]}))


def test_hysteresis_is_a_play_band_between_command_and_spool(paper):
    band = 0.04
    plant = ExcavatorPlant(with_plant_overrides(paper, {"valves.dead_zone": 0.0, "valves.hysteresis": band}))
    plant.reset(0.5 * plant.strokes)
    up, down = [], []
    for u in np.linspace(0.0, 0.5, 251):            # slow ramp up then down: 0.5 s each way
        up.append((u, run(plant, 2, [u, 0.0, 0.0]).spools[0]))
    for u in np.linspace(0.5, 0.0, 251):
        down.append((u, run(plant, 2, [u, 0.0, 0.0]).spools[0]))
    x_up = np.interp(0.3, *zip(*up))
    x_down = np.interp(0.3, *zip(*reversed(down)))
    assert x_up == pytest.approx(0.3 - band / 2, abs=0.004)
    assert x_down == pytest.approx(0.3 + band / 2, abs=0.004)


@pytest.mark.parametrize("delay", [0.002, 0.0015])
def test_driver_delay_shifts_the_spool_response_by_the_delay(paper, delay):
    def spool_trace(m):
        plant = ExcavatorPlant(m)
        plant.reset(0.5 * plant.strokes)
        return np.array([run(plant, 1, [0.4 if k >= 5 else 0.0, 0.0, 0.0]).spools[0] for k in range(40)])

    ref = spool_trace(paper)
    late = spool_trace(with_plant_overrides(paper, {"valves.delay": delay}))
    n = int(delay / DT)
    if delay == n * DT:                                  # whole periods: the same trace, later
        assert np.array_equal(late[n:], ref[:-n])
    else:                 # between the whole-period shifts around it, while the spool is rising
        rising = slice(n + 1, 14)
        later, earlier = ref[:14 - n - 1], ref[1:14 - n]  # shifted by n + 1 and by n periods
        assert np.all(late[rising] >= later - 1e-12) and np.all(late[rising] <= earlier + 1e-12)
        assert np.any(late[rising] > later + 1e-3) and np.any(late[rising] < earlier - 1e-3)


def test_current_loop_is_a_first_order_lag(paper):
    tau = 0.01
    plant = ExcavatorPlant(with_plant_overrides(paper, {"valves.dead_zone": 0.0, "valves.current_time_constant": tau}))
    plant.reset(0.5 * plant.strokes)
    run(plant, 10, [0.5, 0.0, 0.0])
    current = plant.state_vector()[hy.Z_CUR]
    assert current == pytest.approx(0.5 * (1.0 - math.exp(-0.01 / tau)), rel=1e-9)


def test_pressure_compensated_section_gives_a_load_independent_flow(paper):
    def speeds(m):
        out = []
        for load in (0.0, 10e3):
            plant = ExcavatorPlant(m)
            plant.reset(np.array([0.5, 0.3, 0.5]) * plant.strokes, [0.0, load, 0.0])
            out.append(run(plant, 500, [0.0, 0.4, 0.0], [0.0, load, 0.0]).velocities[1])
        return out

    free, loaded = speeds(paper)
    assert loaded < 0.93 * free                         # plain orifice: the load slows it
    pc = 1.5e6
    free, loaded = speeds(with_plant_overrides(paper, {"valves.compensator_pressure": pc}))
    assert loaded == pytest.approx(free, rel=0.01)
    # and the flow is the orifice's at the compensator's drop
    c = paper.cylinders["arm"]
    x = (0.4 - paper.valves.dead_zone) / (1.0 - paper.valves.dead_zone)
    assert free * c.cap_area == pytest.approx(paper.valves.flow_coefficient * x * math.sqrt(pc), rel=0.02)


# ------------------------------------------------------------------------------ check and port valves
def test_load_drop_check_holds_the_boom_when_the_supply_sags_below_its_load(paper):
    """All three valves open: the pump cannot keep up, the supply falls below the boom's load pressure.
    Without a check the boom's oil flows back into the supply and it sinks although commanded up."""
    def boom_after(m):
        plant = ExcavatorPlant(m)
        plant.reset(0.5 * plant.strokes)
        run(plant, 200, [1.0, 1.0, 1.0])
        y = plant.state.positions[0]
        st = run(plant, 400, [1.0, 1.0, 1.0])
        assert st.supply_pressure < st.cap_pressures[0]
        return st.positions[0] - y

    assert boom_after(paper) < -1.5e-3
    assert abs(boom_after(with_plant_overrides(paper, {"valves.load_check": True}))) < 0.1e-3


def test_port_relief_caps_the_pressure_spike_of_a_closing_valve(paper):
    """The boom coming down fast under 20 kN near its retracted end, its valve closed at once."""
    def peaks(m):
        plant = ExcavatorPlant(m)
        plant.reset(np.array([0.3, 0.5, 0.5]) * plant.strokes)
        f = np.array([20e3, 0.0, 0.0])
        run(plant, 200, [-1.0, 0.0, 0.0], f)
        cap, rod = [], []
        for _ in range(300):
            st = plant.step(DT, np.zeros(3), f)
            cap.append(st.cap_pressures[0])
            rod.append(st.rod_pressures[0])
        return max(cap), min(rod)

    cap, rod = peaks(paper)
    assert cap > 250e5 and rod <= paper.cavitation_pressure + 1.0
    relief = 175e5
    m = with_plant_overrides(paper, {"valves.port_relief_pressure": relief, "valves.anti_cavitation": True,
                                     "valves.anti_cavitation_rated_flow": 2e-3})
    cap, rod = peaks(m)
    assert relief < cap < relief + m.valves.port_relief_override + 10e5
    assert rod > m.supply.tank_pressure - m.valves.anti_cavitation_cracking_pressure - 2e5   # made up from tank


# ------------------------------------------------------------------------------ lines
def test_line_edge_is_an_orifice_in_series_with_a_laminar_line():
    k, r = 2.7e-7, 3e8
    for dp in (-5e6, -1e4, 0.0, 3e3, 2e5, 3.5e6):
        q, g = hy.line_edge(k, dp, r)
        assert q * abs(q) / k**2 + r * q == pytest.approx(dp, rel=1e-9, abs=1e-6)
        num = (hy.line_edge(k, dp + 1.0, r)[0] - hy.line_edge(k, dp - 1.0, r)[0]) / 2.0
        assert g == pytest.approx(num, rel=1e-5)
    assert hy.line_edge(k, 0.0, r)[1] == pytest.approx(1.0 / r)


def test_hoses_soften_the_oil_spring_as_their_volume_and_wall_say(paper, realistic):
    """Hydraulic stiffness A1^2/C1 + A2^2/C2 with each chamber's compliance C = V/beta + the hose's
    V_h (1/beta + 1/beta_wall): the cylinder's oscillation frequency in the linearised plant."""
    from exhil.studies import plant_linearize as lz
    lengths = {f"cylinders.{j}.hose_length": realistic.cylinders[j].hose_length for j in JOINTS}
    hosed = with_plant_overrides(paper, lengths)
    pose = np.array([0.5, 0.4, 0.5])
    freqs = []
    for m in (paper, hosed):
        plant = ExcavatorPlant(m)
        z, _ = lz.moving_point(plant, pose * plant.strokes, [0.0, 0.05, 0.0])
        freqs.append((lz.numerical_mode(plant, z, 1).natural_frequency, z))
    c = paper.cylinders["arm"]
    beta = paper.bulk_modulus
    y = ExcavatorPlant(paper).linkage.cylinder_positions(freqs[1][1][:3])[1]
    v1 = c.dead_volume_cap + c.cap_area * y
    v2 = c.dead_volume_rod + c.rod_area * (c.stroke - y)
    vh = math.pi * c.hose_inner_diameter**2 / 4.0 * realistic.cylinders["arm"].hose_length
    ch = vh * (1.0 / beta + 1.0 / paper.lines.hose_wall_bulk_modulus)
    k0 = c.cap_area**2 / (v1 / beta) + c.rod_area**2 / (v2 / beta)
    k1 = c.cap_area**2 / (v1 / beta + ch) + c.rod_area**2 / (v2 / beta + ch)
    assert freqs[1][0] / freqs[0][0] == pytest.approx(math.sqrt(k1 / k0), rel=0.02)


def test_cold_oil_raises_the_line_loss_as_its_viscosity(paper, realistic):
    lengths = {f"cylinders.{j}.hose_length": realistic.cylinders[j].hose_length for j in JOINTS}
    speeds = {}
    for temp in (50.0, -10.0):
        plant = ExcavatorPlant(with_plant_overrides(paper, {**lengths, "fluid.temperature": temp}))
        plant.reset(np.array([0.5, 0.3, 0.5]) * plant.strokes)
        speeds[temp] = run(plant, 600, [0.0, 0.8, 0.0]).velocities[1]
    assert speeds[-10.0] < 0.9 * speeds[50.0]
    r50 = ExcavatorPlant(with_plant_overrides(paper, {**lengths, "fluid.temperature": 50.0}))._cyl[hy.CY_RL, 1]
    r_cold = ExcavatorPlant(with_plant_overrides(paper, {**lengths, "fluid.temperature": -10.0}))._cyl[hy.CY_RL, 1]
    assert r_cold / r50 == pytest.approx(walther_viscosity(paper.fluid, -10.0) / walther_viscosity(paper.fluid, 50.0),
                                         rel=1e-12)


# ------------------------------------------------------------------------------ supply
def test_pump_volumetric_efficiency_is_the_flow_lost_at_relief(paper):
    eta = 0.92
    plant = ExcavatorPlant(with_plant_overrides(paper, {"supply.volumetric_efficiency": eta}))
    st = plant.reset(0.5 * plant.strokes)
    s = paper.supply
    delivered = s.pump_flow * (1.0 - (1.0 - eta) * st.supply_pressure / s.relief_pressure)
    assert st.relief_flow + st.pump_flow == pytest.approx(delivered, rel=1e-4)
    st = run(plant, 500, np.zeros(3))
    assert st.relief_flow + st.pump_flow == pytest.approx(delivered, rel=1e-3)


def test_engine_speed_droops_with_the_pump_torque_as_its_governor_says(paper, realistic):
    e = realistic.engine
    m = with_plant_overrides(paper, {f"engine.{k}": getattr(e, k) for k in
                                     ("high_idle_speed", "rated_speed", "rated_torque", "max_torque",
                                      "inertia", "torque_time_constant", "pump_ratio", "auxiliary_torque")})
    plant = ExcavatorPlant(m)
    st = run(plant.reset(0.5 * plant.strokes) and plant, 1500, np.zeros(3))
    torque = paper.supply.pump_displacement / (2 * math.pi) * st.supply_pressure / m.supply.mechanical_efficiency
    load = torque * e.pump_ratio + e.auxiliary_torque
    rpm = e.high_idle_speed - (e.high_idle_speed - e.rated_speed) * load / e.rated_torque
    assert st.pump_speed * 60.0 / (2 * math.pi) == pytest.approx(rpm * e.pump_ratio, rel=1e-3)
    assert st.relief_flow + st.pump_flow == pytest.approx(
        paper.supply.pump_displacement * st.pump_speed / (2 * math.pi), rel=1e-3)
    # all valves open: the supply sags, the pump takes less torque and the engine speeds up
    st2 = run(plant, 400, [1.0, 1.0, 1.0])
    assert st2.supply_pressure < 0.5 * st.supply_pressure and st2.pump_speed > st.pump_speed


# ------------------------------------------------------------------------------ friction
def test_lugre_friction_sticks_below_the_break_away_force_and_slides_above():
    """A 200 kg mass on LuGre seals (a 1-D check of the law the plant uses): a force ramped to 90 %
    of the break-away force moves it only by the bristles' presliding; to 110 % it slides away."""
    fc, fs, vs, bv, s0, s1 = 350.0, 700.0, 0.005, 3000.0, 1e7, 2e4
    mass = 200.0
    h = 20e-6

    def push(peak):
        x = v = zb = 0.0
        for k in range(int(0.5 / h)):
            force = peak * min(1.0, k * h / 0.3)
            ff, slope, gv = hy.lugre(v, zb, fc, fs, vs, bv, s0, s1)
            v = (v + h * (force - ff) / mass) / (1.0 + h * slope / mass)
            zb = (zb + h * v) / (1.0 + h * s0 * abs(v) / gv)
            x += h * v
        return x, v

    # presliding: dz/dx = 1 - s0 z / fs until s0 z carries the force: x = (fs / s0) ln(1 / (1 - F / fs))
    x, v = push(0.9 * fs)
    assert x == pytest.approx(fs / s0 * math.log(10.0), rel=0.1) and abs(v) < 1e-3
    x, v = push(1.1 * fs)
    assert x > 10 * fs / s0 and v > 0.01
    # sliding steadily, it is the Stribeck curve
    for speed in (0.002, 0.01, 0.1):
        zb = (fc + (fs - fc) * math.exp(-(speed / vs) ** 2)) / s0
        f = hy.lugre(speed, zb, fc, fs, vs, bv, s0, s1)[0]
        assert f == pytest.approx(fc + (fs - fc) * math.exp(-(speed / vs) ** 2) + bv * speed, rel=1e-9)


# ------------------------------------------------------------------------------ loads
def test_payload_adds_its_weight_through_the_linkage(paper):
    mass, com = 150.0, (0.32, 0.12)
    plain = ExcavatorPlant(paper)
    loaded = ExcavatorPlant(with_plant_overrides(paper, {"payload.mass": mass, "payload.com": list(com)}))
    y = np.array([0.6, 0.4, 0.5]) * plain.strokes
    theta = plain.joint_angles(y)
    extra = loaded.static_cylinder_forces(theta) - plain.static_cylinder_forces(theta)
    # the payload's weight at its point in the bucket frame, through the joint Jacobian / lever ratios
    g = paper.linkage_geometry
    a = np.cumsum(theta)

    def point(th):
        aa = np.cumsum(th)
        return (g.boom_length * np.array([math.cos(aa[0]), math.sin(aa[0])])
                + g.arm_length * np.array([math.cos(aa[1]), math.sin(aa[1])])
                + np.array([math.cos(aa[2]) * com[0] - math.sin(aa[2]) * com[1],
                            math.sin(aa[2]) * com[0] + math.cos(aa[2]) * com[1]]))

    jac = np.column_stack([(point(theta + d) - point(theta - d)) / 2e-7 for d in np.eye(3) * 1e-7])
    torque = -jac.T @ np.array([0.0, -mass * paper.gravity])      # torque that holds the payload
    assert np.allclose(extra, torque / plain.linkage.length_ratios(theta), rtol=1e-5)
    del a


def test_digging_resistance_is_zelenins_formula_against_the_tip_motion(paper, realistic):
    soil = realistic.soil
    m = with_plant_overrides(paper, {f"soil.{k}": getattr(soil, k) for k in
                                     ("blow_count", "surface_height", "bucket_width", "cutting_angle",
                                      "tooth_factor", "normal_ratio", "smoothing_velocity")})
    plant = ExcavatorPlant(m)
    par = plant._par
    # a pose below the surface (S1's cut), the joints moving
    theta = plant.joint_angles(np.array([0.52, 0.45, 0.24]) * plant.strokes)
    omega = np.array([-0.01, -0.25, -0.1])
    res = hy.soil_force(par, *theta, *omega)
    g = paper.linkage_geometry
    a = np.cumsum(theta)
    lengths = (g.boom_length, g.arm_length, g.bucket_length)
    tip_z = g.foot_z + sum(length * math.sin(aa) for length, aa in zip(lengths, a))
    depth = soil.surface_height - tip_z
    assert depth > 0.05
    jac = np.array([[-sum(lengths[k] * math.sin(a[k]) for k in range(j, 3)) for j in range(3)],
                    [sum(lengths[k] * math.cos(a[k]) for k in range(j, 3)) for j in range(3)]])
    v_tip = jac @ omega
    speed = float(np.linalg.norm(v_tip))
    f = (10.0 * soil.blow_count * (100.0 * depth) ** 1.35 * (1 + 2.6 * soil.bucket_width)
         * (1 + 0.0075 * soil.cutting_angle) * soil.tooth_factor)
    assert zelenin_coefficient(soil) * depth**1.35 == pytest.approx(f, rel=1e-12)
    tangential = f * math.tanh(speed / soil.smoothing_velocity)
    assert res[10] == pytest.approx(tangential, rel=1e-9) and res[11] == pytest.approx(depth, rel=1e-9)
    # total torque: the tangential part against the tip's motion, the normal part across it, upwards
    tn = np.array(res[:3])
    cs = res[3]
    jtj = np.array([[res[4], res[5], res[6]], [res[5], res[7], res[8]], [res[6], res[8], res[9]]])
    torque = tn - cs * jtj @ omega
    normal = np.array([-v_tip[1], v_tip[0]]) / speed
    normal = normal if normal[1] > 0 else -normal
    force = -tangential * v_tip / speed + soil.normal_ratio * tangential * normal
    assert np.allclose(torque, jac.T @ force, rtol=1e-9)
    # above the surface: nothing
    above = hy.soil_force(par, *plant.joint_angles(np.array([0.79, 0.3, 0.15]) * plant.strokes), *omega)
    assert above[3] == 0.0 and above[10] == 0.0


def test_the_bucket_fills_with_what_it_cuts_and_empties_when_opened(realistic):
    """S1's cycle on the realistic machine's plant, followed by a plain feedforward + proportional
    loop: the soil in the bucket rises while the tip is below the surface, stays while it is
    carried, and falls out during discharging."""
    from exhil.running.run import build_cycle
    from exhil_lib.scenario import load_scenario
    from gateway.feedforward import VelocityFeedforward

    plant = ExcavatorPlant(realistic)
    table = build_cycle(load_scenario("s1"), realistic).tabulate(DT)
    ff = VelocityFeedforward(realistic)
    plant.reset(table.position[0])
    payload = np.empty(table.position.shape[0])
    st = plant.state
    for k in range(len(payload)):
        u = np.clip(np.array(ff.command(table.velocity[k])) + 30.0 * (table.position[k] - st.positions), -1, 1)
        st = plant.step(DT, u)
        payload[k] = st.payload
        assert abs(st.positions - table.position[k]).max() < 0.05      # it does follow the cycle
    t = np.arange(len(payload)) * DT
    cap = realistic.soil.density * realistic.soil.capacity
    assert payload[t < 4.5].max() == 0.0                   # not yet in the soil
    carried = payload[(t > 11.0) & (t < 17.0)]
    assert carried.min() > 0.3 * cap and carried.max() <= cap + 1e-9
    assert payload[-1] < 0.1 * carried.min()               # dumped


def test_viscosity_is_walthers_through_the_catalogue_points(paper):
    f = paper.fluid
    assert walther_viscosity(f, 40.0) == pytest.approx(f.viscosity_40, rel=1e-9)
    assert walther_viscosity(f, 100.0) == pytest.approx(f.viscosity_100, rel=1e-9)
    cold = walther_viscosity(f, 0.0)
    assert 400.0 < cold < 800.0                 # ISO VG 46, VI ~100: about 580 cSt at 0 degC
    plant = ExcavatorPlant(set_parameter(paper, "fluid.temperature", 0.0))
    ratio = cold / f.viscosity_40
    assert plant._cyl[hy.CY_CINT, 0] == pytest.approx(paper.cylinders["boom"].internal_leakage / ratio, rel=1e-12)
    assert plant._par[hy.P_BETA] == pytest.approx(paper.bulk_modulus * math.exp(0.005 * 40.0), rel=1e-12)


# ------------------------------------------------------------------------------ the integrator
def test_integrator_agrees_with_an_independent_stiff_solver_with_the_non_idealities_on(realistic):
    """As test_plant.py's check, on the realistic machine (its continuous parts: the valve's curve,
    overlap and current loop, checks, port valves, hoses and lines, pump, engine, LuGre friction, warm
    oil; without the hysteresis play and the driver delay, which are not continuous, and out of the
    soil)."""
    m = with_plant_overrides(realistic, {"valves.hysteresis": 0.0, "valves.delay": 0.0, "soil.blow_count": 0.0})
    u = np.array([0.6, -0.7, 0.8])
    f = np.array([0.0, 1000.0, -500.0])
    t_end = 0.25
    errors = []
    for max_substep in (100e-6, 50e-6):
        plant = ExcavatorPlant(m, max_substep=max_substep)
        plant.reset([0.25, 0.4, 0.3])
        z0 = plant.state_vector()
        st = run(plant, int(round(t_end / DT)), u, f)
        if max_substep == 100e-6:
            atol = np.r_[1e-10 * np.ones(6), 1e-2 * np.ones(7), 1e-10 * np.ones(6), 1e-10 * np.ones(9),
                         1e-6, 1e-4, 1e-6]
            sol = solve_ivp(lambda t, z: plant.derivatives(z, u, f), (0.0, t_end), z0, method="Radau",
                            rtol=1e-8, atol=atol)
            z_ref = sol.y[:, -1]
            y_ref = plant.linkage.cylinder_positions(z_ref[:3])
        errors.append(np.abs(st.positions - y_ref).max())
    assert errors[1] < 100e-6                     # default substep: < 0.1 mm after 0.25 s
    assert errors[0] > errors[1]                  # and it converges
    assert abs(y_ref - plant.linkage.cylinder_positions(z0[:3])).max() > 0.02
