"""exhil.studies.tune: the search-space convention, the objective's bookkeeping, and a tiny tuning run.

The tuning run uses a short horizon (the first 1.95 s of S1: the scenario file is truncated to the
waypoints before it) and a budget of 6 closed-loop runs over 2 workers; twice with the same seed to
check determinism. About 15-30 s on 2 cores.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from exhil.studies.tune import (ObjectiveWeights, Param, apply_values, candidate_gains, evaluate, search_space,
                        short_scenario, toml_dumps, tune, write_gain_file)
from gateway.controllers.base import load_gains, make_controller

HORIZON = 1.95      # s: start pose + two waypoints of the contacting phase


def test_param_scales_round_trip():
    p = Param("common.lambda0", 1.0, 100.0, "log")
    assert p.decode(0.0) == pytest.approx(1.0) and p.decode(1.0) == pytest.approx(100.0)
    assert p.decode(0.5) == pytest.approx(10.0)
    assert p.encode(p.decode(0.3)) == pytest.approx(0.3)
    assert p.decode(-1.0) == pytest.approx(1.0) and p.decode(2.0) == pytest.approx(100.0)   # clipped
    q = Param("common.memory", 50, 3000, "logint")
    assert isinstance(q.decode(0.37), int) and 50 <= q.decode(0.37) <= 3000
    r = Param("boom.k_int", -1.0, 1.0, "lin")
    assert r.decode(0.75) == pytest.approx(0.5) and r.section == "boom" and r.name == "k_int"


def test_fo_astsmc_search_space_is_valid_and_builds_a_controller():
    space = search_space("fo-astsmc")
    assert 6 <= space.dim <= 12
    base = load_gains("fo-astsmc")
    for x in (np.zeros(space.dim), np.full(space.dim, 0.5), np.ones(space.dim)):
        g = candidate_gains(space, base, space.decode(x))
        ctrl = make_controller("fo-astsmc", g, 0.001)       # every corner of the box is a valid gain set
        ctrl.reset(np.zeros(3))
        assert np.all(np.isfinite(ctrl.update(np.array([1e-3, -1e-3, 0.0]))))


def test_common_value_replaces_inherited_joint_values():
    base = {"common": {"k_int": 1.0}, "boom": {"k_int": 5.0, "h": 0.2}, "arm": {}, "bucket": {}}
    g = apply_values(base, {"bucket.k_int": 3.0, "common.k_int": 2.0, "lambda0": 7.0})
    assert g["common"] == {"k_int": 2.0, "lambda0": 7.0}
    assert g["boom"] == {"h": 0.2}          # the inherited boom k_int is gone, its h stays
    assert g["bucket"] == {"k_int": 3.0}    # joint keys are applied after common ones, whatever the order
    assert base["boom"]["k_int"] == 5.0     # the base is not modified


def test_short_scenario_and_toml_writer(tmp_path):
    path = short_scenario("s2", HORIZON, tmp_path)
    from exhil_lib.scenario import load_scenario

    sc = load_scenario(path)
    assert sc["duration"] == pytest.approx(HORIZON)
    assert [w["t"] for ph in sc["phases"] for w in ph["waypoints"]] == [0.65, 1.95]
    assert len(sc["loads"]) == 6                        # loads are kept (they start later)
    d = {"a": 1, "b": [1.5, 2.0], "t": {"x": "y"}, "arr": [{"k": 1, "w": [{"t": 1.0}]}]}
    assert tomllib.loads(toml_dumps(d)) == d


def test_failed_candidate_scores_the_failure_value():
    bad = {"common": {"lambda0": -1.0}}
    res = evaluate("fo-astsmc", bad, "s1")
    assert res["objective"] == ObjectiveWeights().failure and res["error"]


def test_tiny_tuning_run_is_deterministic_respects_the_budget_and_writes_a_loadable_file(tmp_path):
    reports = []
    runs = []
    for k in range(2):
        out = tmp_path / f"tuned{k}.toml"
        r = tune("fo-astsmc", budget=6, workers=2, seed=4, scenario="s1", horizon=HORIZON,
                 progress=reports.append if k == 0 else None, output=out, popsize=2, local_fraction=0.34)
        runs.append(r)
        assert r.evaluations == 6 and len(r.history) == 6
        assert [h["i"] for h in r.history] == list(range(1, 7))
        assert {h["stage"] for h in r.history} == {"global", "local"}
        assert r.objective == min(h["objective"] for h in r.history)
        g = load_gains(out)                                  # loadable, and the best candidate's gains
        make_controller("fo-astsmc", g, 0.001)
        assert g["controller"] == "fo-astsmc"
        for key, v in r.values.items():
            section, name = key.split(".")
            assert g[section][name] == pytest.approx(v)
        text = out.read_text()
        assert text.startswith("# fo-astsmc gains obtained by exhil.studies.tune.tune()")
        assert "budget 6" in text and "objective J" in text and "RMSE / MAXE" in text
    a, b = runs
    assert a.objective == b.objective and a.values == b.values
    assert [h["objective"] for h in a.history] == [h["objective"] for h in b.history]
    # progress: one start report, then one per evaluation with the bookkeeping filled in
    assert reports[0]["stage"] == "start" and reports[0]["i"] == 0
    evals = reports[1:]
    assert [p["i"] for p in evals] == list(range(1, 7)) and all(p["n"] == 6 for p in evals)
    assert all(p["eta_s"] >= 0 for p in evals) and evals[-1]["eta_s"] == 0
    assert all(evals[i]["best"] >= evals[i + 1]["best"] for i in range(5))


def test_write_gain_file_round_trips(tmp_path):
    g = {"common": {"memory": 1000, "lambda0": 22.0, "k_min": 1e-4}, "boom": {"k_int": 0.5}, "arm": {},
         "bucket": {}, "description": "x"}
    p = write_gain_file(tmp_path / "g.toml", g, "fo-astsmc", header=["line one", ""])
    d = tomllib.loads(p.read_text())
    assert d["common"] == g["common"] and isinstance(d["common"]["memory"], int)
    assert d["boom"] == {"k_int": 0.5} and d["controller"] == "fo-astsmc" and d["description"] == "x"
    assert p.read_text().startswith("# line one\n#\n")
