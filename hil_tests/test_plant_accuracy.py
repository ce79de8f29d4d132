"""The plant's integration (docs/plant.md, "Integration"): each shipped machine's own integration stays within
one step of the position signal's resolution against a fine reference, over a closed-loop command history
replayed in 100 ms windows (exhil/studies/plant_accuracy.py is the whole study; this is its bound on a short horizon)."""

from __future__ import annotations

import numpy as np
import pytest

from exhil_lib.errors import BadValue
from exhil_lib.machine import load_machine, with_plant_overrides
from plant_server.model import ExcavatorPlant


@pytest.mark.slow
@pytest.mark.parametrize("profile, horizon", [(None, 2.5), ("realistic", 8.0)], ids=["bench", "realistic"])
def test_the_machines_own_integration_stays_within_the_position_resolution(tmp_path, profile, horizon):
    # S1's first seconds with FO-ASTSMC: on the bench the valves chatter at 1-2 s, on the realistic machine
    # the bucket enters the soil at 7 s, the hardest windows of those horizons
    from exhil.running.engine import scenario_file, shipped_scenario
    from exhil.studies.plant_accuracy import record, reference, window_errors
    from exhil.running.run import RunConfig
    from exhil.studies.tune import truncated_scenario
    from exhil_lib.scenario import load_scenario

    path = scenario_file(shipped_scenario(truncated_scenario(load_scenario("s1"), horizon, "s1")), tmp_path)
    h = record("test", profile, "s1", cfg=RunConfig(scenario=path, controller="fo-astsmc", profile=profile))
    ref = reference(h, every=100)
    scheme, substeps = h.integration
    own = window_errors(h, scheme, substeps, 100, ref, every=100)
    assert own["position_max_um"] <= h.resolution * 1e6, own
    # the bound is not loose: a quarter of the substeps leaves it
    coarse = window_errors(h, scheme, max(1, substeps // 4), 100, ref, every=100)
    assert coarse["position_max_um"] > h.resolution * 1e6, coarse


def test_an_unknown_integration_scheme_or_substep_is_a_clear_error():
    m = load_machine()
    with pytest.raises(BadValue, match="integration.scheme must be one of euler, trapezoidal"):
        ExcavatorPlant(with_plant_overrides(m, {"integration.scheme": "rk4"}))
    with pytest.raises(BadValue, match="integration.scheme"):
        with_plant_overrides(m, {"integration.scheme": 2})
    with pytest.raises(BadValue, match="max_substep must be positive"):
        ExcavatorPlant(with_plant_overrides(m, {"integration.max_substep": 0.0}))
    # and a good one reaches the kernel
    plant = ExcavatorPlant(with_plant_overrides(m, {"integration.max_substep": 2.5e-4}))
    plant.step(1e-3, np.zeros(3))
    assert plant.substeps == 4
