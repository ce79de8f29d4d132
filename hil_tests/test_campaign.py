"""exhil campaign: campaign files, seeded samples, the Dask engine, the streamed table, the report, and
`exhil run --sample CAMPAIGN:K` giving a campaign's numbers exactly.

The campaigns here are small and short (the first seconds of S1 / S2) so that the engine's behaviour, not
the length of a dig cycle, is what is tested. The embedded cluster is real (worker processes of
dask.distributed's LocalCluster); the test that kills one kills a real worker process.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal

import numpy as np
import pytest

from exhil.campaign.driver import run_campaign
from exhil.campaign.runner import METRICS, base_scenarios, gain_dicts, make_job, run_sample
from exhil.campaign.spec import Distribution, load_campaign, parse_campaign
from exhil.campaign.table import read_rows
from exhil.running.engine import Engine, scenario_file, shipped_scenario
from exhil_lib.errors import BadValue, NotFound
from exhil_lib.machine import load_machine, with_plant_overrides
from exhil.running import machine_paths

SMALL = """
name = "small"
seed = 5
draws = {draws}
scenarios = ["s1", "s2"]
controllers = ["pid", "fo-astsmc"]
horizon = {horizon}

[[parameter]]
path = "plant.valve_flow_scale.boom"
dist = "normal"
mean = 1.0
std = 0.04
low = 0.9
high = 1.1

[[parameter]]
path = "machine.cylinders.arm.coulomb_friction"
dist = "uniform"
low = 0.7
high = 1.4
relative = true

[[parameter]]
path = "machine.valves.natural_frequency"
dist = "uniform"
low = 0.75
high = 1.25
relative = true

[[parameter]]
path = "plant.sensor_noise"
dist = "choice"
values = [0.0, 3.0e-6]

[[parameter]]
path = "plant.noise_seed"
dist = "integer"
low = 0
high = 1000
"""


def write_campaign(tmp_path, draws=3, horizon=1.95, name="small.toml"):
    path = tmp_path / name
    path.write_text(SMALL.format(draws=draws, horizon=horizon))
    return path


def metrics_of(row):
    return [row[m] for m in METRICS]


@pytest.fixture(scope="module")
def engine():
    with Engine(2) as e:
        yield e


# ---------------------------------------------------------------------------- machine paths
def test_a_machine_path_reaches_any_field_and_names_what_exists():
    m = load_machine()
    # a campaign's machine.<path> values, as its samples set them: [plant.machine] (one setter,
    # exhil_lib.machine.set_parameter), the non-idealities included
    new = with_plant_overrides(m, {"machine": machine_paths.nest({
        "valves.dead_zone": 0.05, "cylinders.arm.coulomb_friction": 400, "bulk_modulus": 1.0e9,
        "valves.hysteresis": 0.03, "cylinders.boom.bristle_stiffness": 1.0e7, "fluid.temperature": -10,
        "payload.mass": 80, "sensors.frame_loss": 1e-4})})
    assert new.valves.dead_zone == 0.05 and new.bulk_modulus == 1.0e9 and new.valves.hysteresis == 0.03
    assert new.cylinders["arm"].coulomb_friction == 400.0 and isinstance(new.cylinders["arm"].coulomb_friction, float)
    assert new.cylinders["boom"].bristle_stiffness == 1.0e7 and new.fluid.temperature == -10.0
    assert new.payload.mass == 80.0 and new.sensors.frame_loss == 1e-4
    assert new.cylinders["bucket"] == m.cylinders["bucket"] and m.valves.dead_zone == 0.01   # the original is kept
    assert machine_paths.get_value(new, "cylinders.arm.coulomb_friction") == 400.0
    with pytest.raises(BadValue, match="no 'dead_band'.*dead_zone"):
        with_plant_overrides(m, {"machine": {"valves": {"dead_band": 0.1}}})
    with pytest.raises(BadValue, match="is a table"):
        with_plant_overrides(m, {"machine": {"valves": 0.1}})
    with pytest.raises(BadValue, match="not a float"):
        with_plant_overrides(m, {"machine": {"valves": {"dead_zone": "wide"}}})
    # [plant.machine] goes over the rest of the [plant] table
    both = with_plant_overrides(m, {"valves.overlap": 0.1, "machine": {"valves": {"overlap": 0.12}}})
    assert both.valves.overlap == 0.12
    assert with_plant_overrides(m, {"valve_flow_scale": {"arm": 1.08}}).valves == m.valves


# ---------------------------------------------------------------------------- distributions and samples
def test_distributions_stay_in_their_bounds_and_follow_their_law():
    rng = np.random.default_rng(1)
    n = 4000
    u = [Distribution.parse({"dist": "uniform", "low": 2.0, "high": 3.0}, "t").draw(rng) for _ in range(n)]
    assert 2.0 <= min(u) and max(u) <= 3.0 and abs(np.mean(u) - 2.5) < 0.02
    tn = Distribution.parse({"dist": "normal", "mean": 1.0, "std": 0.04, "low": 0.95, "high": 1.1}, "t")
    x = np.array([tn.draw(rng) for _ in range(n)])
    assert x.min() >= 0.95 and x.max() <= 1.1
    # truncated at -1.25 and +2.5 sigma: mean 1 + 0.04 (phi(a) - phi(b)) / Z = 1.00744, sd 0.0325
    assert abs(np.mean(x) - 1.00744) < 4 * 0.0325 / math.sqrt(n) and abs(np.std(x) - 0.0325) < 0.002
    lu = np.array([Distribution.parse({"dist": "loguniform", "low": 0.5, "high": 5.0}, "t").draw(rng) for _ in range(n)])
    assert lu.min() >= 0.5 and lu.max() <= 5.0 and abs(np.median(lu) - math.sqrt(2.5)) < 0.1
    ch = Distribution.parse({"dist": "choice", "values": ["a", "b"], "weights": [3, 1]}, "t")
    c = [ch.draw(rng) for _ in range(n)]
    assert set(c) == {"a", "b"} and abs(c.count("a") / n - 0.75) < 0.03
    ints = [Distribution.parse({"dist": "integer", "low": 3, "high": 5}, "t").draw(rng) for _ in range(600)]
    assert set(ints) == {3, 4, 5}
    assert Distribution.parse({"dist": "fixed", "value": 7}, "t").draw(rng) == 7
    for bad, why in (({"dist": "uniform", "low": 1, "high": 1}, "low < high"),
                     ({"dist": "normal", "mean": 0, "std": 1, "low": 50, "high": 60}, "almost none"),
                     ({"dist": "gamma"}, "use one of"),
                     ({"dist": "uniform", "low": 0, "high": 1, "mean": 3}, "not mean")):
        with pytest.raises(BadValue, match=why):
            Distribution.parse(bad, "t")


def test_a_sample_depends_on_the_seed_and_its_index_only(tmp_path):
    c = load_campaign(write_campaign(tmp_path, draws=3))
    assert c.size == 3 * 2 * 2
    a, b = c.sample(9), load_campaign(write_campaign(tmp_path, draws=50, name="again.toml")).sample(9)
    assert a.values == b.values and (a.draw, a.scenario, a.controller) == (b.draw, b.scenario, b.controller) == (2, "s1", "fo-astsmc")
    # every controller and scenario meets the same machine of a draw (common random numbers)
    assert all(c.sample(k).values == c.sample(8).values for k in (8, 9, 10, 11))
    assert c.sample(4).values != c.sample(8).values
    # the relative draw multiplies the machine file's value
    friction = c.sample(0).values["machine.cylinders.arm.coulomb_friction"]
    assert 0.7 * 280.0 <= friction <= 1.4 * 280.0
    # a parameter added to the campaign leaves the others' values as they were
    text = write_campaign(tmp_path).read_text() + '\n[[parameter]]\npath = "machine.bulk_modulus"\ndist = "uniform"\nlow = 1.0e9\nhigh = 1.4e9\n'
    (tmp_path / "more.toml").write_text(text)
    more = load_campaign(tmp_path / "more.toml")
    assert {k: v for k, v in more.sample(9).values.items() if k != "machine.bulk_modulus"} == a.values
    assert more.fingerprint() != c.fingerprint()
    # another seed, other machines
    other = parse_campaign({**_raw(tmp_path), "seed": 6})
    assert other.sample(9).values != a.values
    # the sample's [plant] table
    plant = a.plant
    assert plant["valve_flow_scale"]["boom"] == a.values["plant.valve_flow_scale.boom"]
    assert plant["machine"]["valves"]["natural_frequency"] == a.values["machine.valves.natural_frequency"]
    with pytest.raises(BadValue, match="not one of 0..11"):
        c.sample(12)


def _raw(tmp_path):
    import tomllib
    return tomllib.loads(write_campaign(tmp_path).read_text())


def test_campaign_file_mistakes_are_one_line_errors(tmp_path):
    raw = _raw(tmp_path)

    def bad(change, match):
        d = {**raw, **change}
        with pytest.raises(BadValue, match=match):
            parse_campaign(d)

    bad({"sceanrios": ["s1"]}, "unknown key")
    bad({"draws": 0}, "draws must be")
    bad({"controllers": ["pid", "nope"]}, "no controller 'nope'")
    bad({"parameter": [{"path": "plant.sensor_nose", "dist": "fixed", "value": 1}]}, "has no key 'sensor_nose'")
    bad({"parameter": [{"path": "machine.valves.dead_band", "dist": "fixed", "value": 1}]}, "dead_zone")
    bad({"parameter": [{"path": "machine.valves", "dist": "fixed", "value": 1}]}, "is a table")
    bad({"parameter": [{"path": "plant.sensor_noise", "dist": "uniform", "low": 0, "high": 1, "relative": True}]},
        "relative draws need a machine")
    bad({"parameter": [{"path": "valves.dead_zone", "dist": "fixed", "value": 1}]}, "starts with plant")
    bad({"parameter": [raw["parameter"][0], raw["parameter"][0]]}, "given twice")
    bad({"gains": {"tsmc": "tsmc"}}, "does not run")
    bad({"parameter": [{"path": "machine.cylinders.boom.stroke", "dist": "fixed", "value": 1}]}, "linkage geometry")
    bad({"parameter": [{"path": "machine.fluid.temperature", "dist": "uniform", "low": 0.9, "high": 1.1,
                        "relative": True}]}, "relative needs a number")     # the paper's machine has none
    with pytest.raises(NotFound, match="tolerances"):
        load_campaign("no-such-campaign")


def test_the_packaged_campaigns_load_and_apply_to_their_machines():
    from exhil.campaign.spec import check_campaign
    c = load_campaign("tolerances")
    check_campaign(c)
    assert c.size >= 200 * len(c.controllers) and set(c.controllers) == {"fo-astsmc", "tsmc", "afsmc", "pid"}
    assert all(p.source for p in c.parameters)
    r = load_campaign("realistic-tolerances")
    check_campaign(r)
    assert r.profile == "realistic" and all(p.source for p in r.parameters)
    # issue 11's tolerances that the machine description has, each reaching the plant's machine
    paths = {p.path for p in r.parameters}
    for path in ("machine.cylinders.boom.valve_flow_scale", "machine.valves.overlap", "machine.valves.hysteresis",
                 "machine.cylinders.arm.internal_leakage", "machine.cylinders.bucket.static_friction",
                 "machine.payload.mass", "machine.fluid.temperature", "machine.sensors.noise_rms",
                 "machine.sensors.frame_loss"):
        assert path in paths
    s = r.sample(3)
    m = with_plant_overrides(load_machine("realistic"), s.plant)
    assert m.valves.hysteresis == s.values["machine.valves.hysteresis"]
    assert m.fluid.temperature == s.values["machine.fluid.temperature"]
    assert m.payload.mass == s.values["machine.payload.mass"]
    assert m.cylinders["bucket"].static_friction == s.values["machine.cylinders.bucket.static_friction"]


def test_a_shipped_scenario_runs_exactly_as_the_original():
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate
    from exhil.studies.tune import truncated_scenario
    from exhil_lib.scenario import load_scenario

    short = truncated_scenario(load_scenario("s3"), 1.95, "s3")
    a = simulate(RunConfig(scenario=scenario_file(shipped_scenario(short)), controller="pid"))
    from exhil.studies.tune import short_scenario
    b = simulate(RunConfig(scenario=short_scenario("s3", 1.95, os.environ.get("TMPDIR", "/tmp")), controller="pid"))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.command, b.command)


# ---------------------------------------------------------------------------- the engine and the table
def test_a_campaign_streams_into_its_table_resumes_and_each_sample_reruns_alone(tmp_path, engine):
    path = write_campaign(tmp_path, draws=2)
    c = load_campaign(path)
    out = tmp_path / "out"
    seen = []
    first = run_campaign(c, out, engine=engine, on_row=lambda row, _: seen.append(row["sample"]))
    assert first["ran"] == c.size == 8 and first["lost"] == 0
    rows = read_rows(out / "samples.csv")
    assert sorted(r["sample"] for r in rows) == list(range(8)) and [r["sample"] for r in rows] == seen
    assert all(r["status"] == "ok" and r["mode"] == "sim" for r in rows)
    # the second invocation runs nothing
    assert run_campaign(c, out, engine=engine)["ran"] == 0
    # a stop in the middle of writing a row: the partial row is dropped and its sample run again
    text = (out / "samples.csv").read_text()
    (out / "samples.csv").write_text(text[: len(text) - 40])
    again = run_campaign(c, out, engine=engine)
    assert again["ran"] == 1 and again["already"] == 7
    # more draws extend the campaign: only the new samples run, the old rows stay as they were
    c3 = dataclasses.replace(c, draws=3)
    assert run_campaign(c3, out, engine=engine)["ran"] == 4
    rows = {r["sample"]: r for r in read_rows(out / "samples.csv")}
    assert sorted(rows) == list(range(12))
    # a sample rerun alone in this process: the very numbers
    scen, gains = base_scenarios(c3), gain_dicts(c3)
    for k in (0, 5, 10):
        assert metrics_of(run_sample(make_job(c3, k, scen, gains))) == metrics_of(rows[k])
    # ... and `exhil run --sample CAMPAIGN:K`, over the embedded CAN bus in lockstep
    from exhil.cli import main
    for k in (3, 10):
        js = tmp_path / f"run{k}.json"
        assert main(["run", "--sample", f"{path}:{k}", "--json", str(js)]) == 0
        r = json.loads(js.read_text())
        assert r["controller"] == rows[k]["controller"]
        assert r["average"] == {"rmse_mm": rows[k]["rmse_mm"], "maxe_mm": rows[k]["maxe_mm"]}
        for j in ("boom", "arm", "bucket"):
            assert r["joints"][j] == {"rmse_mm": rows[k][f"{j}_rmse_mm"], "maxe_mm": rows[k][f"{j}_maxe_mm"]}
    # another campaign definition does not write into this table
    with pytest.raises(BadValue, match="another campaign"):
        run_campaign(dataclasses.replace(c, seed=99), out, engine=engine)


def test_failed_samples_are_rows_with_their_reason_not_a_failed_campaign(tmp_path, engine):
    bad_gains = tmp_path / "bad.toml"
    from exhil_lib.resources import find_resource
    text = find_resource("gain set", "fo-astsmc", "exhil_lib.gains").read_text()
    bad_gains.write_text("\n".join("lambda0 = -1.0" if line.startswith("lambda0 =") else line
                                   for line in text.splitlines()) + "\n")
    (tmp_path / "fail.toml").write_text(f"""
name = "fail"
seed = 1
draws = 2
scenarios = ["s1"]
controllers = ["pid", "fo-astsmc"]
horizon = 1.95
[gains]
fo-astsmc = "{bad_gains}"
[[parameter]]
path = "plant.valve_flow_scale.boom"
dist = "fixed"
value = 0.15
""")
    c = load_campaign(tmp_path / "fail.toml")
    s = run_campaign(c, tmp_path / "out", engine=engine)
    assert s["ran"] == 4 and s["failed"] == 4
    rows = {r["sample"]: r for r in read_rows(tmp_path / "out" / "samples.csv")}
    for k in (0, 2):     # pid on a boom valve of 15 % of its flow: it cannot follow
        assert rows[k]["status"] == "failed" and "on boom > 10 mm" in rows[k]["reason"]
        assert rows[k]["boom_maxe_mm"] > 10.0
    for k in (1, 3):     # gains the law refuses: the run raised
        assert rows[k]["status"] == "error" and "lambda0 must be positive" in rows[k]["reason"]
        assert math.isnan(rows[k]["rmse_mm"])
    from exhil.campaign.report import write_report
    rep = write_report(c, tmp_path / "out", command="exhil campaign fail")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| pid | s1 | 2 | 2 (100.0 %) |" in md and "lambda0 must be positive" in md
    assert "exhil run --sample fail:0" in md
    assert (tmp_path / "out" / "report.png").stat().st_size > 10_000
    assert rep["summary"]["groups"][0]["maxe"]["worst"] == max(rows[0]["maxe_mm"], rows[2]["maxe_mm"])


def test_over_the_bus_a_latched_fault_fails_the_sample_with_its_code(tmp_path):
    (tmp_path / "noisy.toml").write_text("""
name = "noisy"
draws = 1
scenarios = ["s1"]
controllers = ["pid"]
horizon = 1.95
[[parameter]]
path = "plant.sensor_noise"
dist = "fixed"
value = 0.02
""")
    c = load_campaign(tmp_path / "noisy.toml")
    row = run_sample(make_job(c, 0, base_scenarios(c), gain_dicts(c), over_bus=True))
    assert row["mode"] == "bus" and row["status"] == "failed"
    assert row["reason"].startswith("fault latched at t = ") and ": IMPLAUSIBLE_RATE: " in row["reason"]


def test_a_lost_sensor_frame_fails_a_bus_free_sample_as_it_fails_over_the_bus(tmp_path):
    def campaign(loss):
        (tmp_path / "lossy.toml").write_text(f"""
name = "lossy"
draws = 1
scenarios = ["s1"]
controllers = ["fo-astsmc"]
horizon = 1.0
[[parameter]]
path = "machine.sensors.frame_loss"
dist = "fixed"
value = {loss}
""")
        c = load_campaign(tmp_path / "lossy.toml")
        return c, base_scenarios(c), gain_dicts(c)

    c, sc, gains = campaign(0.0)
    clean = run_sample(make_job(c, 0, sc, gains))
    assert clean["status"] == "ok", clean["reason"]
    c, sc, gains = campaign(1.0e-2)
    sim = run_sample(make_job(c, 0, sc, gains))
    bus = run_sample(make_job(c, 0, sc, gains, over_bus=True))
    # the bus-free run has the gateway's own supervisor and counter check: the same fault, said the same way
    assert bus["status"] == "failed" and ": E2E_SEQUENCE: " in bus["reason"]
    assert (sim["status"], sim["reason"]) == (bus["status"], bus["reason"])


def test_a_worker_killed_mid_campaign_costs_no_sample_and_duplicates_none(tmp_path):
    # 12 samples of the whole cycles (0.15-0.3 s each, compiled): the other worker is mid-sample at the kill
    c = load_campaign(write_campaign(tmp_path, draws=3, horizon=30.0))
    out = tmp_path / "out"
    killed = {}

    def kill_a_busy_worker(row, engine):
        if killed:
            return
        pids = engine.worker_pids()
        busy = {addr: keys for addr, keys in engine.client.processing().items() if keys}
        finisher = int(row["worker"].rsplit(":", 1)[1])     # the other one is surely mid-sample
        victim = next((a for a in busy if pids[a] != finisher), next(iter(busy)))
        killed.update(pid=pids[victim], keys=list(busy[victim]))
        os.kill(pids[victim], signal.SIGKILL)

    with Engine(2) as engine:
        addresses = {pid: addr for addr, pid in engine.worker_pids().items()}
        s = run_campaign(c, out, engine=engine, on_row=kill_a_busy_worker)
    assert killed and s["lost"] == 0
    # the death is said: in the summary, in campaign.json's account of the run, and in the report
    lost = [w for w in s["workers_lost"] if w["worker"] == addresses[killed["pid"]]]
    assert len(lost) == 1 and not lost[0]["expected"]
    assert lost[0]["running"] == sorted(int(key.split("-")[-2]) for key in killed["keys"])
    run = json.loads((out / "campaign.json").read_text())["runs"][-1]
    assert run["workers_lost"][0]["worker"] == addresses[killed["pid"]] and run["ran"] == c.size
    from exhil.campaign.report import write_report
    write_report(c, out)
    md = (out / "report.md").read_text()
    assert f"worker {addresses[killed['pid']]} died" in md
    rows = read_rows(out / "samples.csv")
    assert sorted(r["sample"] for r in rows) == list(range(c.size))       # every sample, exactly once
    # what the dead worker was running was run again by another
    lost_samples = {int(key.split("-")[-2]) for key in killed["keys"]}
    assert any(r["worker"].rsplit(":", 1)[1] != str(killed["pid"]) for r in rows if r["sample"] in lost_samples)
    # with the numbers a rerun gives
    scen, gains = base_scenarios(c), gain_dicts(c)
    by = {r["sample"]: r for r in rows}
    for k in sorted(lost_samples | {0, c.size - 1}):
        assert metrics_of(run_sample(make_job(c, k, scen, gains))) == metrics_of(by[k])


def test_the_engine_keeps_order_when_asked_and_reports_a_job_that_raised(engine):
    xs = [float(x) for x in range(40)]
    assert list(engine.map_ordered(math.sqrt, xs)) == [math.sqrt(x) for x in xs]
    done = {d.name: d for d in engine.stream(math.sqrt, [4.0, -1.0, 9.0], ["a", "b", "c"])}
    assert done["a"].result == 2.0 and done["c"].result == 3.0 and not done["a"].lost
    assert isinstance(done["b"].error, ValueError) and not done["b"].lost      # the job's error, not a loss


def test_the_campaign_benchmark_prints_and_writes_speedup_and_overhead(tmp_path, capsys):
    # the command works and says what it measured; the figures themselves are for a quiet machine
    from exhil.cli import main
    out = tmp_path / "bench.json"
    assert main(["campaign", str(write_campaign(tmp_path)), "--benchmark", "--benchmark-samples", "4",
                 "--benchmark-repeats", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["samples"] == 4 and r["speedup"] > 0 and r["speedup"] == r["speedup_each"][0]
    assert r["overhead_fraction"] == r["overhead_each"][0] and math.isfinite(r["overhead_fraction"])
    assert r["machine_ceiling"] > 0 and len(r["other_cores_2_workers"]) == 1
    for profile in ("bench", "realistic"):         # a whole S1 sample against the plant kernel's share of it
        c = r["per_sample"][profile]
        assert c["scenario"] == "s1" and c["periods"] > 20000 and c["same_result"]
        assert c["kernel_replay_equals_sample"]       # the replay did the sample's own kernel work
        assert 0 < c["kernel_cpu_s"] < c["sample_cpu_s"]
    text = capsys.readouterr().out
    assert "speedup" in text and "engine overhead" in text and "the plant kernel's" in text


# ---------------------------------------------------------------------------- tune on the engine
def test_tune_gives_the_same_result_in_this_process_and_on_the_engine(engine):
    from exhil.studies.tune import tune
    kw = dict(budget=6, seed=4, scenario="s1", horizon=1.95, popsize=2, local_fraction=0.34, write=False)
    here = tune("fo-astsmc", workers=1, **kw)
    there = tune("fo-astsmc", workers=2, engine=engine, **kw)
    assert [h["objective"] for h in here.history] == [h["objective"] for h in there.history]
    assert here.values == there.values and here.objective == there.objective


# ---------------------------------------------------------------------------- issue 21: streams, versions, usability
LOSSY = """
name = "lossy"
seed = 3
draws = 2
scenarios = ["s1"]
controllers = ["pid", "fo-astsmc"]
horizon = 1.95
[[parameter]]
path = "machine.sensors.frame_loss"
dist = "fixed"
value = 1.0e-3
"""


def test_every_sample_has_random_streams_of_its_own_and_its_lost_frames_rerun_alone(tmp_path, engine):
    path = tmp_path / "lossy.toml"
    path.write_text(LOSSY)
    c = load_campaign(path)
    run_campaign(c, tmp_path / "out", engine=engine)
    rows = {r["sample"]: r for r in read_rows(tmp_path / "out" / "samples.csv")}
    # every machine loses frames (one in 1000), each sample its own: the faults are not one event counted 4 times
    assert all(": E2E_SEQUENCE: " in r["reason"] for r in rows.values())
    assert len({r["reason"] for r in rows.values()}) == c.size, [r["reason"] for r in rows.values()]
    # their figures are a part of the cycle: in the table, not in the report's statistics
    from exhil.campaign.report import write_report
    groups = write_report(c, tmp_path / "out")["summary"]["groups"]
    assert all(g["faults"] == g["n"] == 2 and g["whole"] == 0 and math.isnan(g["rmse"]["median"]) for g in groups)
    seeds = [c.sample(k).seed for k in range(c.size)]
    assert [rows[k]["seed"] for k in range(c.size)] == seeds and len(set(seeds)) == c.size
    assert seeds == [load_campaign(path).sample(k).seed for k in range(c.size)]     # seed and index alone
    assert seeds[:2] == [dataclasses.replace(c, draws=9).sample(k).seed for k in range(2)]
    assert parse_campaign({**_raw_text(LOSSY), "seed": 4}).sample(0).seed != seeds[0]
    assert c.sample(1).plant["machine"]["sensors"]["seed"] == seeds[1]
    # a lost-frame row reruns alone over the bus: the same fault at the same time, the same figures up to it
    from exhil.cli import main
    k = 3
    js = tmp_path / "run.json"
    assert main(["run", "--sample", f"{path}:{k}", "--json", str(js)]) == 1
    r = json.loads(js.read_text())
    f = r["fault"]
    assert rows[k]["reason"] == f"fault latched at t = {f['t']:.3f} s: {f['code']}: {f['reason']}"
    assert r["until_fault"]["average"] == {"rmse_mm": rows[k]["rmse_mm"], "maxe_mm": rows[k]["maxe_mm"]}
    # a campaign that draws the seed itself keeps its draws
    own = parse_campaign({**_raw_text(LOSSY), "parameter": [{"path": "machine.sensors.seed", "dist": "fixed",
                                                              "value": 11}]})
    assert own.sample(2).seed is None and own.sample(2).plant["machine"]["sensors"]["seed"] == 11


def _raw_text(text):
    import tomllib
    return tomllib.loads(text)


def test_a_table_computed_by_other_code_is_not_resumed(tmp_path, engine, monkeypatch):
    from exhil.campaign import version
    from exhil.campaign.report import write_report

    # comments, docstrings and layout are not the code; a statement is
    src = 'X = 1\n\n\ndef f(a):\n    """Doc."""\n    return a + X\n'
    same = '# a comment\nX = 1\ndef f(a):\n    """Another doc."""\n    return a + X  # why\n'
    assert version.source_digest(src) == version.source_digest(same)
    assert version.source_digest(src) != version.source_digest(src.replace("a + X", "a - X"))
    assert version.source_digest(src, ("X",)) == version.source_digest(src.replace("a + X", "a - X"), ("X",))
    c = load_campaign(write_campaign(tmp_path, draws=1, horizon=0.7))
    out = tmp_path / "out"
    assert run_campaign(c, out, engine=engine)["ran"] == c.size
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["definition"]["code"] == version.code_version() and meta["definition"]["data"]
    monkeypatch.setattr(version, "code_version", lambda: "0123456789abcdef")
    with pytest.raises(BadValue, match=r"computed by other code \(version .* there, 0123456789abcdef here"):
        run_campaign(c, out, engine=engine)
    # its report is still written, and says that its rows may not reproduce
    write_report(c, out)
    assert "its rows may not reproduce" in (out / "report.md").read_text()


def test_a_campaign_says_how_long_it_will_take_asks_before_a_long_one_and_states_its_rule(
        tmp_path, monkeypatch, capsys):
    from exhil.campaign import cli as campaign_cli
    from exhil.cli import main

    path = tmp_path / "quick.toml"
    path.write_text("\n".join(line for line in SMALL.format(draws=2, horizon=1.0).splitlines()
                              if not line.startswith("horizon")))          # the horizon comes from the command
    out = tmp_path / "out"
    monkeypatch.setattr(campaign_cli, "LONG_S", 0)                          # every campaign is long
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    assert main(["campaign", str(path), "--out", str(out), "--horizon", "0.7", "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "estimated time here: about" in text and "on 2 workers" in text and "not run further" in text
    first = len(read_rows(out / "samples.csv"))
    assert 1 <= first < 8 and not (out / "report.md").exists()
    assert json.loads((out / "campaign.json").read_text())["definition"]["horizon"] == 0.7
    # --yes: no question; it resumes from the table, with the estimate from the rows there before it starts
    assert main(["campaign", str(path), "--out", str(out), "--horizon", "0.7", "--workers", "2", "--yes"]) == 0
    text = capsys.readouterr().out
    flat = " ".join(text.split())
    assert f"the median of the {first} samples in the table" in flat
    assert "fail %: a sample fails when its run raises, when the gateway's supervisor latches a fault" in flat
    assert "largest single cylinder's MAXE exceeds 10 mm" in flat
    md = (out / "report.md").read_text()
    assert "over the bus only" not in md and "bus-free as over the bus" in md and "--horizon 0.7" in md
    # a sample's title names the sample, not a temporary file
    assert main(["run", "--sample", f"{path}:5", "--horizon", "0.7"]) == 0
    text = capsys.readouterr().out
    assert "sample 5 of small (S1, first 0.7 s) with fo-astsmc" in text and "/TMP/" not in text


@pytest.mark.slow
@pytest.mark.parametrize("name, folder", [("realistic-tolerances", "campaign-realistic"),
                                          ("tolerances", "campaign-tolerances")])
def test_the_committed_campaign_rows_reproduce(name, folder, tmp_path):
    # docs/campaign-*/ are regenerated with the command docs/results-*.md give; their rows (a lost-frame
    # one included) rerun alone to the same figures, bus-free and with `exhil run --sample` over the bus
    from pathlib import Path
    docs = Path(__file__).resolve().parents[1] / "docs" / folder
    rows = read_rows(docs / "samples.csv")
    c = dataclasses.replace(load_campaign(name), draws=max(r["draw"] for r in rows) + 1)
    meta = json.loads((docs / "campaign.json").read_text())
    assert {k: v for k, v in meta["definition"].items() if k not in ("code", "data")} == \
        {k: v for k, v in c.definition().items() if k not in ("code", "data")}
    assert len(rows) == c.size and sorted(r["sample"] for r in rows) == list(range(c.size))
    by = {r["sample"]: r for r in rows}
    faulted = [r for r in rows if r["reason"].startswith("fault latched")]
    over = [r for r in rows if r["status"] == "failed" and not r["reason"].startswith("fault latched")]
    picked = {0, max(rows, key=lambda r: r["maxe_mm"])["sample"]}
    picked |= {faulted[0]["sample"]} if faulted else set()
    picked |= {over[0]["sample"]} if over else set()
    scen, gains = base_scenarios(c), gain_dicts(c)
    for k in sorted(picked):
        again = run_sample(make_job(c, k, scen, gains))
        assert (again["status"], again["reason"], again["seed"]) == (by[k]["status"], by[k]["reason"], by[k]["seed"])
        assert metrics_of(again) == metrics_of(by[k]), k
    # over the bus, as the docs tell a reader to rerun it: a lost-frame row if there is one, else the worst
    from exhil.cli import main
    k = faulted[0]["sample"] if faulted else max(picked)
    js = tmp_path / "run.json"
    main(["run", "--sample", f"{name}:{k}", "--json", str(js)])
    r = json.loads(js.read_text())
    got = r["until_fault"] if faulted else r
    assert got["average"] == {"rmse_mm": by[k]["rmse_mm"], "maxe_mm": by[k]["maxe_mm"]}
    if faulted:
        f = r["fault"]
        assert by[k]["reason"] == f"fault latched at t = {f['t']:.3f} s: {f['code']}: {f['reason']}"


@pytest.mark.parametrize("name, folder", [("realistic-tolerances", "campaign-realistic"),
                                          ("tolerances", "campaign-tolerances")])
def test_the_committed_campaign_tables_were_computed_by_today_s_code_and_data(name, folder):
    """A committed table whose code or data version is not today's is one the docs' own command refuses to
    resume: its rows are another code's. A change to the code that decides a row's figures (the CODE list
    of exhil/campaign/version.py) regenerates docs/campaign-*/ in the same change (docs/results-*.md
    give the command)."""
    from pathlib import Path
    from exhil.campaign.version import code_version, data_version
    meta = json.loads((Path(__file__).resolve().parents[1] / "docs" / folder / "campaign.json").read_text())
    c = load_campaign(name)
    assert meta["definition"]["code"] == code_version(), \
        f"docs/{folder} was computed by other code: regenerate it with the command docs/results-*.md give"
    assert meta["definition"]["data"] == data_version(c), f"docs/{folder} was computed from other data"
