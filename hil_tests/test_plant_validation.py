"""The plant against an independent model: the paper's third-order valve-cylinder model (Eq. 7).

The plant's own equations (ExcavatorPlant.derivatives, what `advance` integrates) are linearised
numerically at operating points along the S1 dig cycle; Eq. 7's coefficients are built from the
machine's parameters at the same points (exhil/studies/plant_linearize.py, docs/plant-validation.md). The
hydraulic natural frequency and damping of each cylinder must agree within 10 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from exhil_lib.machine import JOINTS, load_machine
from exhil.running.run import build_cycle
from exhil_lib.scenario import load_scenario
from exhil.studies import plant_linearize as lz
from plant_server.model import ExcavatorPlant

TOLERANCE = 0.10
#: Eq. 7 is third order: it keeps the load pressure and drops the chambers' common pressure level. That
#: mode, real, interacts with the hydraulic one when the rod chamber is small and its meter-out edge
#: damps hard (the boom lifting above ~80 % of its stroke): there the reduced model does not hold.
#: The check covers the points where the hydraulic mode is not that heavily damped.
MAX_DAMPING = 0.4


@pytest.fixture(scope="module")
def cycle_points():
    machine = load_machine()
    plant = ExcavatorPlant(machine)
    cycle = build_cycle(load_scenario("s1"), machine)
    points = []
    for t in np.arange(0.5, 22.0, 0.5):
        ref = cycle.cylinder_reference(float(t))
        moving = [j for j in range(3) if abs(ref.velocity[j]) >= 0.02]
        if not moving:
            continue
        z, _ = lz.moving_point(plant, ref.position, ref.velocity)
        for j in moving:
            points.append((float(t), j, lz.numerical_mode(plant, z, j), lz.eq7_model(plant, z, j),
                           lz.eq7_model(plant, z, j, printed=True)))
    return plant, points


def test_eq7_gives_each_cylinders_hydraulic_frequency_and_damping_along_the_cycle(cycle_points):
    plant, points = cycle_points
    checked = {j: 0 for j in range(3)}
    for t, j, mode, eq7, _ in points:
        if mode.damping >= MAX_DAMPING:
            continue
        checked[j] += 1
        assert eq7.natural_frequency == pytest.approx(mode.natural_frequency, rel=TOLERANCE), (t, JOINTS[j])
        assert eq7.damping == pytest.approx(mode.damping, rel=TOLERANCE), (t, JOINTS[j])
    # every cylinder, at most of the cycle's points where it moves
    for j in range(3):
        total = sum(1 for p in points if p[1] == j)
        assert checked[j] >= max(8, 0.75 * total), (JOINTS[j], checked[j], total)
    # only the boom's hard-damped lift is out of scope, and there the modes are far from 10 %
    assert all(p[1] == 0 for p in points if p[2].damping >= MAX_DAMPING)


def test_eq7_as_printed_holds_where_its_chambers_are_equal_and_not_with_the_texts_gamma():
    """Eq. 3 (V the two chambers' total volume) is derived for equal chambers: at that stroke the
    printed model agrees to a fraction of a per cent, if gamma = A2 / A1. The paper's text defines
    gamma = A1 / A2; with that the frequency is a third too high."""
    machine = load_machine()
    plant = ExcavatorPlant(machine)
    for j in range(3):
        pos = np.array([0.6, 0.4, 0.4]) * plant.strokes
        pos[j] = lz.equal_volume_position(plant, j)
        vel = np.zeros(3)
        vel[j] = 0.06
        z, _ = lz.moving_point(plant, pos, vel)
        mode = lz.numerical_mode(plant, z, j)
        printed = lz.eq7_model(plant, z, j, printed=True)
        assert printed.natural_frequency == pytest.approx(mode.natural_frequency, rel=0.01)
        assert printed.damping == pytest.approx(mode.damping, rel=0.01)
        text = lz.eq7_model(plant, z, j, printed=True, gamma_as_printed=True)
        assert text.natural_frequency > 1.3 * mode.natural_frequency


def test_bode_of_the_linearised_plant_follows_eq7(cycle_points):
    plant, _ = cycle_points
    machine = plant.machine
    cycle = build_cycle(load_scenario("s1"), machine)
    ref = cycle.cylinder_reference(17.0)               # discharging: arm and bucket moving
    z, _ = lz.moving_point(plant, ref.position, ref.velocity)
    for j in (1, 2):
        mode = lz.numerical_mode(plant, z, j)
        f = np.geomspace(0.5, 4.0 * mode.natural_frequency / (2 * np.pi), 60)
        p, m = lz.bode(plant, z, j, f)
        assert np.allclose(np.abs(m), np.abs(p), rtol=0.1)
        # the resonance: the same peak at the same frequency
        assert f[np.argmax(np.abs(p) * f)] == pytest.approx(f[np.argmax(np.abs(m) * f)], rel=0.1)


def test_ring_down_measures_a_decaying_oscillation_beside_another_mode():
    t = np.arange(2000) * 1e-3
    zeta, f = 0.05, 9.0
    wn = 2 * np.pi * f / np.sqrt(1 - zeta**2)
    y = (np.exp(-zeta * wn * t) * np.sin(2 * np.pi * f * t) + 0.3 * np.exp(-0.02 * 2 * np.pi * 30 * t)
         * np.sin(2 * np.pi * 30 * t) + 0.02 * t)
    f_m, zeta_m = lz.ringing(t, y)
    assert f_m == pytest.approx(f, rel=0.01) and zeta_m == pytest.approx(zeta, rel=0.05)


def test_the_hose_estimates_move_the_realistic_booms_frequency_as_the_docs_say():
    # docs/plant-validation.md, "What it shows, and what it does not": the validation against Eq. 7 cannot
    # see a wrong parameter (both sides are built from it); the hose wall modulus, an estimate, moves the
    # realistic boom's hydraulic frequency by about a quarter (7.69 Hz at 11 s of S1, 9.46 with a rigid wall)
    from exhil.studies.plant_validation import SENSITIVITY, estimate_sensitivity

    rows = {(r["variant"], r["t"]): r for r in estimate_sensitivity(variants=list(SENSITIVITY)[:2], times=(11.0,))}
    base, rigid = (rows[(v, 11.0)] for v in list(SENSITIVITY)[:2])
    assert round(base["plant_hz"], 2) == 7.69 and round(rigid["plant_hz"], 2) == 9.46
    assert 0.2 < rigid["plant_hz"] / base["plant_hz"] - 1 < 0.3
