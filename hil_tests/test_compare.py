"""The paper's comparison over the CAN path: `exhil compare` on a short horizon (bus-free, and over the
bus: the same figures to the last digit), and its indices."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from exhil.studies.compare import CONTROLLERS, chattering, improvement, markdown, run_compare, tip_error
from exhil_lib.machine import JOINTS, load_machine


def test_chattering_index_on_known_signals():
    T = 0.001
    t = np.arange(0, 2.0 + T / 2, T)
    slow = np.stack([0.5 * np.sin(2 * np.pi * 1.0 * t)] * 3, axis=1)         # TV of A sin: 4 A f per s
    fast = np.stack([0.01 * np.sin(2 * np.pi * 50.0 * t)] * 3, axis=1)
    c_slow, c_fast = chattering(slow, T), chattering(fast, T)
    assert c_slow["boom"]["tv_per_s"] == pytest.approx(4 * 0.5 * 1.0, rel=0.01)
    assert c_fast["arm"]["tv_per_s"] == pytest.approx(4 * 0.01 * 50.0, rel=0.01)
    assert c_slow["bucket"]["power_above_20hz"] < 1e-3 and c_fast["bucket"]["power_above_20hz"] > 0.99


def test_tip_error_and_improvement():
    m = load_machine()
    ref = np.tile(np.array([0.3, 0.3, 0.3]), (10, 1))
    assert tip_error(ref, ref, m) == {"rmse_mm": 0.0, "maxe_mm": 0.0}
    off = ref.copy()
    off[:, 0] += 0.001                                  # 1 mm on the boom cylinder
    e = tip_error(ref, off, m)
    assert 2.0 < e["maxe_mm"] < 30.0                    # a few mm at the tip: the boom's lever
    assert improvement(1.132, 2.776) == pytest.approx(59.2, abs=0.1)   # the paper's Table 6, S1 vs AFSMC


@pytest.mark.slow
def test_compare_on_a_short_horizon_bus_free_and_over_the_bus(tmp_path):
    out = run_compare(horizon=1.5, workers=2, progress=lambda *_: None)
    runs = out.pop("_runs")
    # over the bus (--over-bus): real frames went through, and every figure and row is the bus-free one's
    bus = run_compare(horizon=1.5, workers=2, progress=lambda *_: None, over_bus=True,
                      controllers=["fo-astsmc", "pid"], scenarios=["s1", "s2"])
    for (s, c, a), r in bus.pop("_runs").items():
        assert r["frames_in"] > 3 * 1500 and r["frames_out"] > 1500          # frames really went through
        assert r["metrics"] == runs[(s, c, a)]["metrics"], (s, c)
        for k in ("t", "reference", "position", "command", "loads"):
            assert np.array_equal(np.asarray(r[k]), np.asarray(runs[(s, c, a)][k])), (s, c, k)
    assert bus["method"]["over_bus"] and not out["method"]["over_bus"]
    assert "in lockstep on the embedded bus" in markdown(bus) and "bus-free" in markdown(out)
    for s in ("s1", "s2"):
        ranking = out["results"][s]["ranking_by_rmse"]
        assert sorted(ranking) == sorted(CONTROLLERS)
        for c in CONTROLLERS:
            r = out["results"][s][c]
            assert r["samples"] == 1501                    # 1.5 s at 1 kHz, every tick of the cycle
            values = [r["average"]["rmse_mm"], r["average"]["maxe_mm"]] + \
                     [r["joints"][j][k] for j in JOINTS for k in ("rmse_mm", "maxe_mm")]
            assert all(math.isfinite(v) and v >= 0 for v in values)
            assert all(math.isfinite(out["chattering"][s][c][j]["tv_per_s"]) for j in JOINTS)
            assert math.isfinite(out["tip"][s][c]["rmse_mm"])
        assert set(out["improvement"][s]) == {"afsmc", "tsmc", "pid"}
    # the known answers: each cell is what one run of that controller on that scenario gives alone (the
    # parallel workers' results land in the right cells), bit for bit; the ranking is the order of the
    # RMSEs; the improvement is the paper's formula applied to the cells
    from exhil.running.run import START_DELAY, RunConfig, resolve_profile, run_embedded_lockstep
    for s, c in (("s1", "fo-astsmc"), ("s2", "pid")):
        cfg = RunConfig(scenario=s, controller=c)
        gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), max_time=START_DELAY + 1.5)
        alone = gateway.metrics()
        assert out["results"][s][c]["average"] == alone["average"] and out["results"][s][c]["joints"] == alone["joints"]
    for s in ("s1", "s2"):
        res = out["results"][s]
        rmses = [res[c]["average"]["rmse_mm"] for c in res["ranking_by_rmse"]]
        assert rmses == sorted(rmses)
        for other in ("afsmc", "tsmc", "pid"):
            assert out["improvement"][s][other]["rmse_pct"] == improvement(res["fo-astsmc"]["average"]["rmse_mm"],
                                                                           res[other]["average"]["rmse_mm"])
    md = markdown(out)
    assert "| fo-astsmc |" in md and "Improvement of FO-ASTSMC" in md and "## Verdict" in md
    # a horizon's figures are not the paper's (whole-cycle) ones: said beside them, and no verdict; S2's
    # loads start at 7 s, so up to 1.5 s it is S1, and its rows are S1's
    assert "Only the first 1.5 s of the 22 s cycle were run (--horizon)" in md
    assert "paper average (whole cycle)" in md and "S2 equals S1 here" in md
    assert out["verdict"] == ["no verdict: only the first 1.5 s of the cycle were run; the paper's claim is about "
                              "the whole 22 s cycle (run without --horizon)"] and " beats " not in md
    assert out["results"]["s2"]["pid"]["average"] == out["results"]["s1"]["pid"]["average"]
    out["_runs"] = runs
    from exhil.studies.compare import plots
    from exhil.studies.compare_plots import skipped, tracking_figure
    paths = plots(out, tmp_path / "figs")
    # the digging (7-10 s) and unloading (18-21 s) windows lie beyond 1.5 s: not written empty
    assert {p.name for p in paths} == {"fig7_tracking_s1.png", "fig8_control_s1.png", "fig9_tracking_s2.png"}
    assert set(skipped(out)) == {"fig10_control_digging.png", "fig11_control_unloading.png"}
    for p in paths:
        assert p.stat().st_size > 20_000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # each cylinder's error panel: every law's legend entry is that cylinder's RMSE, not the average
    fig = tracking_figure(out, "s1")
    for i, j in enumerate(JOINTS):
        labels = [t.get_text() for t in fig.axes[3 + i].get_legend().get_texts()]
        for c in CONTROLLERS:
            assert f"{c.upper()} (RMSE {out['results']['s1'][c]['joints'][j]['rmse_mm']:.3f} mm)" in labels, labels


@pytest.mark.slow
def test_compare_cli_writes_json_and_markdown(tmp_path):
    path = tmp_path / "cmp.json"
    out = subprocess.run([sys.executable, "-m", "exhil.cli", "compare", "--horizon", "0.5", "--json", str(path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    data = json.loads(path.read_text())
    for s in ("s1", "s2"):
        for c in CONTROLLERS:
            r = data["results"][s][c]
            assert set(r["average"]) >= {"rmse_mm", "maxe_mm"}
            assert set(r["joints"]) == set(JOINTS)
    assert path.with_suffix(".md").exists()
    assert "about" in out.stdout and "left" in out.stdout          # progress: how far, how long is left


def test_without_the_feedforward_each_law_runs_on_its_own_tuned_gains():
    """`--feedforward none` is a separate experiment: gains tuned without the feedforward
    (gains/no-feedforward/), and the tuning's chattering allowance still referenced to the command the
    trajectory needs (the velocity feedforward's), not to the zero command of no feedforward."""
    from exhil.running.run import RunConfig, resolve_gains
    from exhil.studies.tune import evaluate
    for c in CONTROLLERS:
        src = resolve_gains(RunConfig(controller=c, feedforward="none"))["source"]
        assert src.replace("\\", "/").endswith(f"gains/no-feedforward/{c}.toml"), src
        assert resolve_gains(RunConfig(controller=c))["source"].replace("\\", "/").endswith(f"gains/{c}.toml")
    r = evaluate("pid", resolve_gains(RunConfig(controller="pid", feedforward="none")), feedforward="none")
    with_ff = evaluate("pid", resolve_gains(RunConfig(controller="pid")))
    assert r["error"] is None and min(r["tv_ff"]) > 0.0 and r["tv_ff"] == with_ff["tv_ff"]


@pytest.mark.slow
def test_compare_without_the_feedforward_on_a_short_horizon():
    out = run_compare(horizon=1.0, workers=2, progress=lambda *_: None, scenarios=["s1"], feedforward="none")
    runs = out.pop("_runs")
    assert out["method"]["feedforward_mode"] == "none"
    for c in CONTROLLERS:
        r = out["results"]["s1"][c]
        assert r["samples"] == 1001 and math.isfinite(r["average"]["rmse_mm"])
    assert all(r["job"]["feedforward"] == "none" for r in runs.values())
    assert "WITHOUT the shared feedforward" in markdown(out)


@pytest.mark.slow
def test_compare_takes_the_laws_to_compare_by_name(tmp_path):
    path = tmp_path / "cmp.json"
    out = subprocess.run([sys.executable, "-m", "exhil.cli", "compare", "--horizon", "0.3", "--controllers", "pid,tsmc",
                          "--json", str(path)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    data = json.loads(path.read_text())
    assert data["controllers"] == ["pid", "tsmc"]
    assert all(set(data["results"][s]) == {"pid", "tsmc", "ranking_by_rmse"} for s in ("s1", "s2", "s3"))
    assert "# PID, TSMC, over the CAN path" in out.stdout


def _doc_blocks(kind: str) -> list[str]:
    import textwrap
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "controllers.md").read_text()
    section = text[text.index("## Adding a law"):]
    return [textwrap.dedent(b.split("```", 1)[0]) for b in section.split(f"```{kind}\n")[1:]]


def test_a_law_added_as_the_docs_say_is_compared_with_no_list_edited(tmp_path):
    """docs/controllers.md, "Adding a law": its module and its gain file, as written there (under a name of
    this test's own), and `exhil compare`'s default (every registered law) runs it beside the others."""
    import importlib.util
    import uuid
    from exhil.studies.compare import every_law
    from exhil_lib.resources import data_dir
    name = f"doc-example-{uuid.uuid4().hex[:6]}"
    module_text, = _doc_blocks("python")
    gains_text, = _doc_blocks("toml")
    module = tmp_path / "doc_example_law.py"
    module.write_text(module_text.replace('register("pd")', f'register("{name}")'))
    gain_file = data_dir("exhil_lib.gains") / f"{name}.toml"       # gains/<name>.toml, where a law's gains live
    gain_file.write_text(gains_text.replace('controller = "pd"', f'controller = "{name}"'))
    try:
        spec = importlib.util.spec_from_file_location("doc_example_law", module)
        spec.loader.exec_module(importlib.util.module_from_spec(spec))
        assert name in every_law() and every_law()[:4] == CONTROLLERS
        out = run_compare(horizon=0.3, workers=1, scenarios=["s1"], progress=lambda *_: None)
    finally:
        gain_file.unlink()
    assert out["controllers"][-1] == name
    r = out["results"]["s1"][name]
    assert r["samples"] == 301 and r["average"]["rmse_mm"] < 1.0, r     # it tracks
    assert name.upper() in markdown(out)
