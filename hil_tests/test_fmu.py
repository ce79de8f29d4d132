"""An FMU as the plant (docs/fmu.md): the servo FMU in C (exhil/fmu/servo.c, compiled here with the
machine's C compiler against fmpy's FMI headers, once per session) closing the loop over the bus, the
built-in plant exported as an FMU and run back, every bad input of an FMU plant as one line and exit
2, a failing or crashing FMU during a run, and a campaign over an FMU parameter. The FMI 3.0 servo
(the same model code, exhil/fmu/servo3.c) is test_fmu3.py's.

Costs (this 2-core VM, loaded): the fast tests here take about 40 s together (the FMU builds ~1 s,
each bad input ~0.1-3 s, the runs that fail after 1 s ~3 s each); the slow ones: the servo over
udp_multicast in lockstep with the replay ~70 s, in real time ~30 s, the round trip ~15 s, the segfault
and the DoStep error over udp_multicast ~25 and ~35 s, the campaign ~35 s: about 3.5 min.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import uuid
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from exhil.fmu.servo import build_servo_fmu, servo_profile

REPO = Path(__file__).resolve().parent.parent
S1_RMSE, S1_MAXE = 0.0913914412878075, 0.23266934731369648


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """The servo FMU and its broken variants, built once."""
    d = tmp_path_factory.mktemp("fmu")
    servo = build_servo_fmu(d / "servo.fmu")
    build_servo_fmu(d / "servo_mm.fmu", position_unit="mm")
    build_servo_fmu(d / "servo_noinst.fmu", defines=("FAIL_INSTANTIATE",))
    build_servo_fmu(d / "servo_nobin.fmu", binary=False)
    with zipfile.ZipFile(servo) as src, zipfile.ZipFile(d / "servo_me.fmu", "w") as dst:   # model exchange only
        for item in src.namelist():
            data = src.read(item)
            if item == "modelDescription.xml":
                data = data.replace(b"<CoSimulation ", b"<ModelExchange ")
            dst.writestr(item, data)
    (d / "text.fmu").write_text("not a zip archive\n")
    with zipfile.ZipFile(d / "empty.fmu", "w") as z:
        z.writestr("readme.txt", "a zip without a model description")
    return SimpleNamespace(dir=d, servo=servo)


def write_profile(fmus, name: str, *, fmu: str = "servo.fmu", extra: str = "", **kw) -> Path:
    path = fmus.dir / f"{name}-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(servo_profile(fmu, name=name, **kw) + extra)
    return path


def faulty(fmus, mode: int, at: float) -> Path:
    return write_profile(fmus, f"fail{mode}", extra=f"\n[plant.parameters]\nfail_mode = {mode}\nfail_time = {at}\n")


def children() -> list[int]:
    """This process's child processes (none may be left by a run)."""
    out = []
    for task in Path("/proc/self/task").iterdir():
        try:
            text = (task / "children").read_text().split()
        except FileNotFoundError:          # a thread that ended meanwhile has no children
            continue
        out += [int(p) for p in text]
    return out


def exhil(*args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exhil.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


# ---------------------------------------------------------------------------- the interface
def test_an_fmu_plant_steps_once_a_period_and_gives_nan_for_what_it_does_not_model(fmus):
    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile
    from plant_server.plant_factory import make_plant_model
    profile = load_profile(write_profile(fmus, "servo"))
    model = make_plant_model(profile, load_machine(profile.machine))
    try:
        start = np.array([0.3, 0.2, 0.1])
        s0 = model.reset(start)
        assert s0.time == 0.0 and s0.positions.tolist() == start.tolist()        # [plant.start] reached it
        s = None
        for _ in range(200):
            s = model.step(0.001, np.array([0.5, -0.5, 0.0]), np.zeros(3))
        assert s.time == pytest.approx(0.2, abs=1e-12)
        assert s.positions[0] > start[0] + 0.01 and s.positions[1] < start[1] - 0.01 and s.positions[2] == start[2]
        assert s.velocities[0] > 0 and s.spools[0] == pytest.approx(0.5, rel=1e-3)
        # what the servo does not model is NaN, never 0 (telemetry and reports say "not given by the model")
        for field in ("joint_angles", "cap_pressures", "rod_pressures"):
            assert np.all(np.isnan(getattr(s, field)))
        assert all(math.isnan(getattr(s, f)) for f in ("supply_pressure", "pump_flow", "relief_flow", "payload"))
        # a reset goes back to the start (fmi2Reset, initialised again)
        assert model.reset(start).positions.tolist() == start.tolist()
    finally:
        model.close()


def test_the_built_in_model_is_still_the_default_and_unchanged():
    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile
    from plant_server.model import ExcavatorPlant
    from plant_server.plant_factory import make_plant_model
    from plant_server.plant_model import PlantModel
    profile = load_profile("bench")
    assert profile.plant is None
    m = load_machine(profile.machine)
    a, b = make_plant_model(profile, m), ExcavatorPlant(m)
    assert isinstance(a, ExcavatorPlant) and isinstance(a, PlantModel)
    start = np.array([0.4, 0.3, 0.2])
    a.reset(start), b.reset(start)
    for k in range(50):
        u = np.array([0.3 * math.sin(k / 7), -0.2, 0.1])
        sa, sb = a.step(0.001, u, np.zeros(3)), b.step(0.001, u, np.zeros(3))
    assert sa.positions.tolist() == sb.positions.tolist() and sa.cap_pressures.tolist() == sb.cap_pressures.tolist()


# ---------------------------------------------------------------------------- what the user sees
def test_fmu_info_lists_every_variable_and_a_skeleton_that_is_a_working_profile(fmus, capsys):
    from exhil.cli import main
    assert main(["fmu", "info", str(fmus.servo)]) == 0
    out = capsys.readouterr().out
    assert "FMI 2.0" in out and "co-simulation yes, model exchange no" in out and "linux64" in out
    for line in ("y_boom                output       continuous   Real     m",
                 "Kv_ext_boom           parameter    fixed        Real     m/s     0.16",
                 "fail_mode             parameter    fixed        Integer  -       0"):
        assert line in out
    skeleton = out.split("# a profile for it, the likely mapping filled in (check it: exhil fmu check --profile FILE):\n")[1]
    path = fmus.dir / "from-skeleton.toml"
    path.write_text(skeleton)
    from exhil_lib.profile import load_profile
    spec = load_profile(path).plant
    assert spec.inputs == {f"{j}.{k}": f"{v}_{j}" for k, v in (("spool", "u"), ("load", "F")) for j in ("boom", "arm", "bucket")}
    assert spec.outputs == {f"{j}.{k}": f"{v}_{j}" for k, v in (("position", "y"), ("velocity", "v"), ("spool_position", "x"))
                            for j in ("boom", "arm", "bucket")}
    assert spec.start == {f"{j}.position": f"y0_{j}" for j in ("boom", "arm", "bucket")}


def test_fmu_check_reports_mapping_open_loop_steps_and_cost(fmus, capsys):
    from exhil.cli import main
    assert main(["fmu", "check", "--profile", str(write_profile(fmus, "servo")), "--steps", "300"]) == 0
    out = capsys.readouterr().out
    assert "fmpy validation: no problem" in out
    assert "output boom.position          <- y_boom (m)" in out
    assert "not given by the model (NaN in telemetry and reports): boom.joint_angle" in out
    for j in ("boom", "arm", "bucket"):
        assert f"open loop {j}: +0.2 for 0.2 s moves it +" in out
    assert "its fmi2DoStep alone p50" in out and "the adapter adds" in out and "check: passed" in out


def test_bench_reports_the_fmu_step_beside_the_built_in_models(fmus):
    from exhil.benchmarks.loop import plant_step_costs
    from exhil_lib.profile import load_profile
    c = plant_step_costs(load_profile(write_profile(fmus, "servo")), steps=300)
    assert set(c) == {"builtin", "fmu"}
    f = c["fmu"]
    assert f["steps"] == 300 and f["dostep_us"]["p50"] <= f["step_us"]["p50"]
    assert f["overhead_us"] == f["step_us"]["p50"] - f["dostep_us"]["p50"]


# ---------------------------------------------------------------------------- bad input: one line, exit 2
BAD = {
    "not a zip": (dict(fmu="text.fmu"), "FMU text.fmu: not an FMU (an FMU is a zip archive"),
    "no model description": (dict(fmu="empty.fmu"), "FMU empty.fmu: not an FMU (the zip archive has no modelDescription.xml)"),
    "model exchange only": (dict(fmu="servo_me.fmu"), "FMU servo_me.fmu: model exchange only"),
    "no binary": (dict(fmu="servo_nobin.fmu"), "FMU servo_nobin.fmu: no binary for this platform (linux64); it has c-code"),
    "no such variable": (dict(extra='\n[plant.parameters]\nKv_nope = 1.0\n'), "FMU servo.fmu: no variable 'Kv_nope' (parameter Kv_nope"),
    "unit mm for m": (dict(fmu="servo_mm.fmu"), "FMU servo_mm.fmu: output y_boom is in mm, role boom.position is in m: "
                                                "[plant.scale] \"boom.position\" = 0.001"),
    "a scale that is not the unit's": (dict(fmu="servo_mm.fmu", position_scale=1000.0),
                                       "[plant.scale] \"boom.position\" = 1000 does not turn mm (output y_boom) into m"),
    "instantiation fails": (dict(fmu="servo_noinst.fmu"), "FMU servo_noinst.fmu: fmi2Instantiate failed: Failed to instantiate "
                                                         "model (fmi2Error: servo: built to fail its instantiation"),
    "initialisation fails": (dict(extra="\n[plant.parameters]\nfail_mode = 6\n"),
                             "FMU servo.fmu: fmi2ExitInitializationMode returned fmi2Error (fmi2Error: servo: initialisation refused"),
    "a Real given a string": (dict(extra='\n[plant.parameters]\ntau_valve = "fast"\n'), "parameter tau_valve is a Real"),
    **{f"first DoStep {name}": (dict(extra=f"\n[plant.parameters]\nfail_mode = {mode}\nfail_time = 0.0\n"),
                                f"FMU servo.fmu: fmi2DoStep at t = 0.000000 s (simulated) returned {name} "
                                f"({name}: servo: fail_mode {mode} at t = 0.000000 s) (its first step, before the run)")
       for mode, name in ((1, "fmi2Error"), (2, "fmi2Discard"), (3, "fmi2Fatal"))},
    "first output NaN": (dict(extra="\n[plant.parameters]\nfail_mode = 4\nfail_time = 0.0\n"),
                         "FMU servo.fmu: output y_boom = nan, y_arm = nan, y_bucket = nan, not a finite number at t = 0.001000 s"),
    "first output infinite": (dict(extra="\n[plant.parameters]\nfail_mode = 7\nfail_time = 0.0\n"),
                              "FMU servo.fmu: output v_boom = inf, v_arm = inf, v_bucket = inf, not a finite number"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_fmu_is_one_line_and_exit_2_before_the_run(fmus, case, capfd):
    from exhil.cli import main
    kw, expected = BAD[case]
    before = children()
    rc = main(["run", "--profile", str(write_profile(fmus, "bad", **kw))])
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("exhil run: ") and expected in lines[0], lines
    assert "Traceback" not in err + out and "exhil run: scenario" not in out       # nothing started
    assert children() == before


@pytest.mark.parametrize("line, wrong, expected", [
    ('"boom.position" = "y_boom"', '"boom.position" = "y_nope"',
     "FMU servo.fmu: no variable 'y_nope' (output boom.position in the profile's [plant])"),
    ('"boom.spool" = "u_boom"', '"boom.spool" = "Kv_ext_boom"',
     "FMU servo.fmu: Kv_ext_boom has causality parameter; input boom.spool needs input"),
    ('"boom.position" = "y0_boom"', '"boom.position" = "v_boom"',
     "FMU servo.fmu: v_boom has causality output; start boom.position needs parameter"),
])
def test_a_mapped_variable_that_is_missing_or_of_the_wrong_causality_is_named(fmus, line, wrong, expected, capfd):
    from exhil.cli import main
    path = write_profile(fmus, "bad")
    path.write_text(path.read_text().replace('"boom.velocity" = "v_boom"\n', "").replace(line, wrong))
    assert main(["run", "--profile", str(path)]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


def test_profile_and_scenario_mistakes_of_an_fmu_plant_are_one_line(fmus, capfd):
    from exhil.cli import main as cli_main

    def main(argv):                  # a profile is checked while the command line is parsed: exit 2 there too
        try:
            return cli_main(argv)
        except SystemExit as exc:
            return exc.code
    path = fmus.dir / "missing-role.toml"
    path.write_text('extends = "bench"\n[plant]\nfmu = "servo.fmu"\n[plant.inputs]\n"boom.spool" = "u_boom"\n'
                    '[plant.outputs]\n"boom.position" = "y_boom"\n')
    assert main(["run", "--profile", str(path)]) == 2
    assert "[plant.inputs] needs arm.spool, bucket.spool (each joint's)" in capfd.readouterr().err
    path.write_text('extends = "bench"\n[plant]\nfmu = "nowhere.fmu"\n')
    assert main(["run", "--profile", str(path)]) == 2
    assert "[plant] fmu" in (e := capfd.readouterr().err) and "nowhere.fmu not found" in e
    # S3 changes the built-in model's valve gains: on an FMU plant that would change nothing, so it is said
    assert main(["run", "--profile", str(write_profile(fmus, "servo")), "--scenario", "s3"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sets valve_flow_scale.boom, a parameter of the built-in model; the plant is FMU servo.fmu" in err[0]


def test_with_the_plant_in_its_own_process_a_bad_fmu_is_found_by_a_probe_process_first(fmus):
    """Before a run of separate processes the FMU is loaded and stepped once in a child: its mistake is one
    line, exit 2, and no node was started."""
    r = exhil("run", "--profile", str(faulty(fmus, 1, 0.0)), "--bus", f"udp_multicast:239.74.171.{os.getpid() % 200 + 20}")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("exhil run: FMU servo.fmu: fmi2DoStep at t = 0.000000 s (simulated) returned fmi2Error")
    assert "Traceback" not in r.stderr and "exhil run: scenario" not in r.stdout


# ---------------------------------------------------------------------------- faults during a run
@pytest.mark.parametrize("mode, what", [(1, "fmi2DoStep at t = 1.000000 s (simulated) returned fmi2Error"),
                                        (4, "output y_boom = nan, y_arm = nan, y_bucket = nan, not a finite number at "
                                            "t = 1.001000 s (simulated)")])
def test_an_fmu_that_fails_during_a_run_stops_the_sensors_and_the_valves_go_neutral(fmus, mode, what, capfd, tmp_path):
    from exhil.cli import main
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    from exhil.running.sim import simulate
    profile_path = faulty(fmus, mode, 1.0)
    js = tmp_path / "r.json"
    assert main(["run", "--profile", str(profile_path), "--json", str(js)]) == 1
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert "Traceback" not in "\n".join(err)
    ends = [ln for ln in err if ln.startswith("exhil run: no result")]        # (the log's lines beside it)
    assert len(ends) == 1 and ends[0].startswith(f"exhil run: no result: plant model failed: FMU servo.fmu: {what}"), err
    assert "the gateway: the dig cycle was aborted: SENSOR_TIMEOUT" in ends[0] and ends[0].endswith("(valves neutral)")
    assert what in json.loads(js.read_text())["plant_failure"]
    cfg = RunConfig(profile=str(profile_path))
    gateway, _, _, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    sup = gateway.supervisor
    assert sup.fault.name == "SENSOR_TIMEOUT" and 1.0 < sup.fault_time < 1.2
    assert gateway.command.command.tolist() == [0.0, 0.0, 0.0]                    # valves neutral
    assert what in nodes["plant"].model_failure
    # the bus-free simulation fails the same way at the same tick
    r = simulate(cfg)
    assert r.fault["fault"] == "SENSOR_TIMEOUT" and r.fault["t"] == sup.fault_time and what in r.plant_failure


def test_a_segfaulting_fmu_in_the_one_process_run_was_said_to_be_unprotected(fmus):
    r = exhil("run", "--profile", str(faulty(fmus, 5, 0.5)))
    assert r.returncode == -11, (r.returncode, r.stderr)
    assert ("the plant's FMU servo.fmu runs in this one process with the gateway and the ECU: a crash in its library "
            "ends the whole run (it cannot protect them)") in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_segfaulting_fmu_takes_down_only_the_plant_process(fmus):
    """~25 s: the plant process dies of SIGSEGV at t = 1 s; the gateway (this run's process) says so in one
    line and stops; the ECU is ended; nothing is left running."""
    profile = faulty(fmus, 5, 1.0)
    r = exhil("run", "--profile", str(profile), "--bus", f"udp_multicast:239.74.172.{os.getpid() % 200 + 20}")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("exhil run: the plant process exited with code -11"), lines
    assert "Traceback" not in r.stderr
    left = [p for p in Path("/proc").iterdir() if p.name.isdigit() and str(profile).encode() in
            _cmdline(p)]
    assert left == []


@pytest.mark.slow
def test_an_fmu_failing_in_the_plant_process_is_named_by_the_run(fmus):
    """~35 s: over udp_multicast, the plant process's FMU returns fmi2Error at t = 1 s: its sensors stop,
    the gateway (this run's process) times them out and goes neutral, and the run's one line names the
    FMU's status and simulated time, read from the plant's log."""
    r = exhil("run", "--profile", str(faulty(fmus, 1, 1.0)), "--bus", f"udp_multicast:239.74.177.{os.getpid() % 200 + 20}")
    ends = [ln for ln in r.stderr.splitlines() if ln.startswith("exhil run: no result")]
    assert r.returncode == 1 and len(ends) == 1, r.stderr
    assert ends[0].startswith("exhil run: no result: plant model failed: FMU servo.fmu: fmi2DoStep at t = 1.000000 s "
                              "(simulated) returned fmi2Error"), ends
    assert "SENSOR_TIMEOUT" in ends[0] and ends[0].endswith("(valves neutral)") and "Traceback" not in r.stderr


def _cmdline(p: Path) -> bytes:
    try:
        return (p / "cmdline").read_bytes()
    except OSError:
        return b""


# ---------------------------------------------------------------------------- closing the loop
def _replay_with_fmpy(fmu: Path, log: Path, profile_path: Path):
    """The gateway's logged valve commands into the FMU offline, with fmpy's own FMU2Slave (not the
    bench's adapter): the positions it gives at each tick, and those the gateway logged, quantised."""
    from dbc.codec import BusContract
    from exhil.judging.framelog import read_log
    from exhil_lib import roles
    from exhil_lib.profile import load_profile
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    profile = load_profile(profile_path)
    contract = BusContract.from_profile(profile)
    frames, meta = read_log(log)
    period = profile.timing.period
    t0, first_t = frames[0].timestamp, meta.get("first_t") or 0.0
    commands: dict[int, list] = {}
    logged: dict[int, list] = {}
    for msg in frames:
        k = int(round((msg.timestamp - t0 + first_t) / period))
        f = contract.decode(msg)
        if f is None or not f.valid:
            continue
        v = f.values
        if not msg.is_rx and roles.VALVE_COMMAND[0] in v and k not in commands:
            commands[k] = [v[r] * v.get(e, 1) for r, e in zip(roles.VALVE_COMMAND, roles.VALVE_ENABLE)]
        for i, r in enumerate(roles.POSITION):
            if msg.is_rx and r in v:
                logged.setdefault(k, [None] * 3)[i] = v[r]
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu)), modelIdentifier=md.coSimulation.modelIdentifier)
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    from exhil.running.run import build_cycle
    from exhil_lib.machine import load_machine
    from exhil_lib.scenario import load_scenario
    start = build_cycle(load_scenario("s1"), load_machine(profile.machine)).cylinder_reference(0.0).position.tolist()
    slave.setReal([vr[f"y0_{j}"] for j in ("boom", "arm", "bucket")], start)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    q = contract.quantiser(roles.POSITION[0])
    replayed, seen = {}, {}
    last = max(logged)
    for k in range(last + 1):
        y = slave.getReal([vr["y_boom"], vr["y_arm"], vr["y_bucket"]])
        if k in logged and None not in logged[k]:
            replayed[k] = [q(p) for p in y]
            seen[k] = logged[k]
        u = commands.get(k - 1, [0.0, 0.0, 0.0])        # the command of tick k-1 acts over [t_k, t_k+1]
        slave.setReal([vr["u_boom"], vr["u_arm"], vr["u_bucket"]], u)
        slave.doStep(k * period, period)
    slave.terminate()
    slave.freeInstance()
    return replayed, seen


@pytest.mark.slow
def test_the_servo_fmu_closes_the_loop_in_lockstep_over_udp_multicast_and_replays_offline(fmus, tmp_path):
    """~70 s: S1 on the servo FMU bus-free, on the embedded bus and over udp_multicast with the nodes in
    their own processes: the same figures to the last digit; the positions the gateway logged are what
    the FMU gives when fmpy replays the logged valve commands into it offline, to the sensor's 5 um."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    from exhil.running.sim import simulate
    profile = write_profile(fmus, "servo")
    cfg = RunConfig(profile=str(profile))
    sim = simulate(cfg).metrics
    gateway, _, _, _ = run_embedded_lockstep(cfg, resolve_profile(cfg))
    embedded = gateway.metrics()
    assert embedded == sim and embedded["average"]["rmse_mm"] < 1.0
    js, log = tmp_path / "multi.json", tmp_path / "gw.log"
    r = exhil("run", "--profile", str(profile), "--bus", f"udp_multicast:239.74.173.{os.getpid() % 200 + 20}",
              "--json", str(js), "--log", str(log))
    assert r.returncode == 0, r.stderr
    multi = json.loads(js.read_text())
    assert multi["processes"] == "multi"
    assert multi["average"] == embedded["average"] and multi["joints"] == embedded["joints"]
    replayed, logged = _replay_with_fmpy(fmus.servo, log, profile)
    assert len(logged) > 22000
    assert replayed == logged


@pytest.mark.slow
def test_the_servo_fmu_closes_the_loop_in_real_time(fmus):
    """~30 s: S1 in real time on the servo FMU (the three nodes on the wall clock, embedded bus), judged as
    the built-in plant's real-time run is (test_closed_loop.py): the whole cycle, no drift, no fault, the
    plant kept up, tracking near the lockstep figure (0.185 mm). Over udp_multicast with the plant in its
    own process it runs too (docs/fmu.md); its figures there are this shared VM's load, not the FMU's."""
    from exhil.running.run import RunConfig, run
    from exhil.running.sim import simulate
    profile = str(write_profile(fmus, "servo"))
    lockstep = simulate(RunConfig(profile=profile)).metrics["average"]["rmse_mm"]
    r = run(RunConfig(profile=profile, mode="realtime"))
    loop = r["loop"]
    assert r["completed"] and loop["faults"]["latched"] == "NONE", r.get("why")
    assert r["samples"] + loop["skipped_deadlines"] >= 22001 and r["samples"] >= 0.75 * 22001, loop
    assert 21.0 < r["wall_time_s"] < 26.0 and abs(loop["deadline_period_us"] - 1000.0) < 1.0, loop
    assert (r["plant"]["ticks"] + r["plant"]["caught_up_periods"]) * 0.001 >= r["cycle_duration_s"], r["plant"]
    assert r["average"]["rmse_mm"] <= max(2.0, 1.5 * lockstep), r["average"]


@pytest.mark.slow
def test_the_exported_bench_plant_round_trips_to_the_built_in_figures(tmp_path, capsys):
    """~15 s: exhil fmu export, fmpy's validation finds nothing, and S1 in lockstep over the bus with the
    exported FMU as the plant gives the built-in plant's figures bit for bit."""
    from exhil.cli import main
    fmu = tmp_path / "b.fmu"
    assert main(["fmu", "export", "--machine", "bench", "--out", str(fmu)]) == 0
    assert "fmpy validation: no problem" in capsys.readouterr().out
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(fmu)) == []
    names = [f"{k}_{j}" for k in ("u", "F") for j in ("boom", "arm", "bucket")]
    assert all(n in zipfile.ZipFile(fmu).read("modelDescription.xml").decode() for n in names)
    profile = tmp_path / "bench-fmu.toml"
    profile.write_text(servo_profile("b.fmu", name="bench-fmu"))
    js = tmp_path / "r.json"
    assert main(["run", "--profile", str(profile), "--json", str(js)]) == 0
    r = json.loads(js.read_text())
    assert (r["average"]["rmse_mm"], r["average"]["maxe_mm"]) == (S1_RMSE, S1_MAXE)


# ---------------------------------------------------------------------------- a campaign
@pytest.mark.slow
def test_a_campaign_over_an_fmu_parameter_runs_on_dask_and_resumes(fmus, tmp_path):
    """~35 s: two draws of the servo's boom valve gain (fmu.Kv_ext_boom, relative) on the Dask engine: the
    boom's figures move with it, the others do not; a second call runs nothing; a cut row runs again;
    a sample run alone gives its row's numbers."""
    from exhil.campaign.driver import run_campaign
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job, run_sample
    from exhil.campaign.spec import load_campaign
    from exhil.campaign.table import read_rows
    from exhil.running.engine import Engine
    path = tmp_path / "servo-kv.toml"
    path.write_text(f'name = "servo-kv"\nseed = 3\ndraws = 2\nscenarios = ["s1"]\ncontrollers = ["fo-astsmc"]\n'
                    f'horizon = 1.95\nprofile = "{write_profile(fmus, "servo")}"\n\n[[parameter]]\n'
                    'path = "fmu.Kv_ext_boom"\ndist = "uniform"\nlow = 0.7\nhigh = 1.3\nrelative = true\n')
    c = load_campaign(path)
    assert c.parameters[0].nominal == 0.16
    out = tmp_path / "out"
    with Engine(2) as engine:
        first = run_campaign(c, out, engine=engine)
        assert first["ran"] == 2 and first["failed"] == 0
        rows = sorted(read_rows(out / "samples.csv"), key=lambda r: r["sample"])
        assert all(r["status"] == "ok" for r in rows)
        assert rows[0]["fmu.Kv_ext_boom"] != rows[1]["fmu.Kv_ext_boom"]
        assert 0.7 * 0.16 <= rows[0]["fmu.Kv_ext_boom"] <= 1.3 * 0.16
        assert rows[0]["boom_rmse_mm"] != rows[1]["boom_rmse_mm"] and rows[0]["arm_rmse_mm"] == rows[1]["arm_rmse_mm"]
        assert run_campaign(c, out, engine=engine)["ran"] == 0
        text = (out / "samples.csv").read_text()
        (out / "samples.csv").write_text(text[: len(text) - 40])
        again = run_campaign(c, out, engine=engine)
        assert again["ran"] == 1 and again["already"] == 1
    job = make_job(c, 1, base_scenarios(c), gain_dicts(c))
    assert run_sample(job)["rmse_mm"] == rows[1]["rmse_mm"]


def test_a_campaign_names_an_fmu_parameter_that_exists(fmus, tmp_path):
    from exhil.campaign.spec import load_campaign
    from exhil_lib.errors import BadValue
    base = ('name = "x"\ndraws = 1\nscenarios = ["s1"]\ncontrollers = ["pid"]\nprofile = "{p}"\n[[parameter]]\n'
            'path = "fmu.{n}"\ndist = "uniform"\nlow = 0.1\nhigh = 0.2\n')
    path = tmp_path / "c.toml"
    path.write_text(base.format(p=write_profile(fmus, "servo"), n="Kv_nope"))
    with pytest.raises(BadValue, match="FMU servo.fmu has no parameter 'Kv_nope'"):
        load_campaign(path)
    path.write_text(base.format(p="bench", n="Kv_ext_boom"))
    with pytest.raises(BadValue, match="needs a profile whose \\[plant\\] is an FMU"):
        load_campaign(path)


# ---------------------------------------------------------------------------- the studies on an FMU plant
def _exhil(*argv, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exhil.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, PYTHONWARNINGS="ignore", EXHIL_TELEMETRY="0"))


@pytest.mark.slow
def test_tune_and_compare_run_on_an_fmu_profile(fmus, tmp_path):
    """~40 s: `exhil tune --profile` and `exhil compare --profile` on the servo FMU's profile, as on the
    built-in machine: tune's runs (in Dask workers, each loading the FMU) write a gain file, and compare's
    S1 figure for FO-ASTSMC is the one `exhil run` gives on that profile, to the last digit (the FMU's,
    not the built-in machine's)."""
    profile = str(write_profile(fmus, "servo"))
    gains = tmp_path / "pid.toml"
    tuned = _exhil("tune", "--controller", "pid", "--profile", profile, "--budget", "4", "--workers", "2",
                   "--horizon", "1.0", "--output", str(gains))
    assert tuned.returncode == 0, tuned.stdout[-1500:] + tuned.stderr[-1500:]
    assert gains.exists() and "[" in gains.read_text(), tuned.stdout[-1500:]
    out, ran = tmp_path / "compare.json", tmp_path / "run.json"
    compared = _exhil("compare", "--profile", profile, "--controllers", "fo-astsmc", "--workers", "2",
                      "--json", str(out))
    assert compared.returncode == 0, compared.stdout[-1500:] + compared.stderr[-1500:]
    single = _exhil("run", "--profile", profile, "--json", str(ran))
    assert single.returncode == 0, single.stdout[-1500:] + single.stderr[-1500:]
    by_run = json.loads(ran.read_text())["average"]
    by_compare = json.loads(out.read_text())["results"]["s1"]["fo-astsmc"]["average"]
    assert by_compare == by_run, (by_compare, by_run)
    assert by_run["rmse_mm"] != S1_RMSE, "the built-in machine's figure: the FMU was not the plant"
