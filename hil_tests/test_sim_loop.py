"""The bus-free simulation's compiled loop (exhil/running/sim_loop.py) against the same tick in Python
(exhil/running/sim.py `_simulate_python`: each part through its Python methods) and against a plant that
steps through Python (the loop an FMU takes): every recorded array, the fault and the sensors' counts equal
to the last bit. The runs over the bus are compared with the simulation in test_closed_loop.py and beside
each machine's tests."""

from __future__ import annotations

import numpy as np
import pytest

from dbc.codec import BusContract
from exhil.running import sim as sim_module
from exhil.running.run import RunConfig, build_control, resolve_profile
from exhil.running.sim import SimResult, simulate
from plant_server.plant_factory import make_plant_model

FIELDS = ("t", "reference", "position", "command", "true_position", "loads", "saturated")


def _python_loop(cfg: RunConfig) -> SimResult:
    profile = resolve_profile(cfg)
    machine, scenario, controller, table, ff = build_control(profile, cfg)
    plant = make_plant_model(profile, machine, scenario.get("plant", {}))
    return sim_module._simulate_python(profile, BusContract.from_profile(profile), machine, scenario, controller,
                                       table, ff, plant)


def _same(a: SimResult, b: SimResult) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and np.array_equal(x, y), f
    assert a.metrics == b.metrics and a.fault == b.fault and a.sensor_frames == b.sensor_frames
    assert a.plant_failure == b.plant_failure


@pytest.mark.parametrize("profile, controller", [(None, "fo-astsmc"), (None, "afsmc"), ("realistic", "fo-astsmc"),
                                                 ("canopen", "pid")])
def test_the_compiled_loop_equals_the_tick_in_python(profile, controller):
    cfg = RunConfig(scenario="s2", controller=controller, profile=profile)
    compiled = simulate(cfg)
    assert compiled.fault is None and len(compiled.position) > 20000
    _same(compiled, _python_loop(cfg))


def test_a_fault_ends_the_compiled_loop_where_it_ends_the_python_one(tmp_path):
    # a lost frame on the bench (max_counter_delta = 1): E2E_SEQUENCE, its text made from the kernel's codes
    scenario = tmp_path / "lossy.toml"
    scenario.write_text('base = "s1"\n[plant]\nsensors.frame_loss = 2e-4\nsensors.seed = 3\n')
    cfg = RunConfig(scenario=str(scenario), controller="fo-astsmc")
    compiled = simulate(cfg)
    assert compiled.fault["fault"] == "E2E_SEQUENCE" and "counter jumped" in compiled.fault["reason"]
    assert 0 < len(compiled.position) < 20000
    _same(compiled, _python_loop(cfg))


def test_a_plant_stepped_through_python_gives_the_compiled_loop_s_numbers(monkeypatch):
    # the loop of an FMU (its step from Python between the tick's compiled halves), on the built-in model
    from plant_server.model import ExcavatorPlant
    monkeypatch.setattr(ExcavatorPlant, "compiled_step", lambda self, dt: None)
    cfg = RunConfig(scenario="s1", profile="realistic")
    stepped = simulate(cfg)
    monkeypatch.undo()
    _same(stepped, simulate(cfg))
