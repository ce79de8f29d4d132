"""An FMI 3.0 co-simulation FMU as the plant (docs/fmu.md): the servo of exhil/fmu/servo_model.h as an
FMI 3.0 FMU (exhil/fmu/servo3.c, compiled here with the machine's C compiler against fmpy's FMI 3.0
headers, once per session) closing the loop with the FMI 2.0 servo's figures, its fmi3DoStep flags
(early return, terminateSimulation, eventHandlingNeeded), and the bad inputs of an FMI 3.0 plant as
one line and exit 2. test_fmu.py has the FMI 2.0 side, the exported plant and the faults that do not
depend on the FMI version.

Costs (this 2-core VM, loaded): the FMUs build in ~3 s; the fast tests take about 40 s together (the
two S1 runs on the embedded bus ~15 s, the run that fails after 1 s ~4 s, each bad input 0.1-2 s);
the slow one, S1 over udp_multicast with the plant in its own process and the offline replay, ~60 s.
"""

from __future__ import annotations

import json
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
#: S1 FO-ASTSMC on the servo, FMI 2.0 (docs/fmu.md; test_fmu.py's slow test runs it over the bus)
SERVO_RMSE, SERVO_MAXE = 0.18536792146272899, 0.4894852564699496


def _patched(src: Path, dst: Path, *replacements: tuple[bytes, bytes], rename: dict | None = None) -> Path:
    """A copy of the FMU `src` with its modelDescription.xml's text replaced, and entries renamed."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for item in a.namelist():
            data = a.read(item)
            if item == "modelDescription.xml":
                for old, new in replacements:
                    assert old in data, old
                    data = data.replace(old, new)
            b.writestr((rename or {}).get(item, item), data)
    return dst


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """The FMI 3.0 servo, its broken variants and the FMI 2.0 servo, built once."""
    d = tmp_path_factory.mktemp("fmu3")
    servo3 = build_servo_fmu(d / "servo3.fmu", fmi_version=3)
    build_servo_fmu(d / "servo2.fmu", fmi_version=2)
    build_servo_fmu(d / "servo3_mm.fmu", fmi_version=3, position_unit="mm")
    build_servo_fmu(d / "servo3_noearly.fmu", fmi_version=3, might_return_early=False)
    build_servo_fmu(d / "servo3_noinst.fmu", fmi_version=3, defines=("FAIL_INSTANTIATE",))
    build_servo_fmu(d / "servo3_nobin.fmu", fmi_version=3, binary=False)
    # a unit by a name the bench does not know: only its <BaseUnit> says it is a millimetre
    _patched(d / "servo3_mm.fmu", d / "servo3_millimetre.fmu", (b'name="mm"', b'name="millimetre"'),
             (b'unit="mm"', b'unit="millimetre"'))
    _patched(servo3, d / "servo3_me.fmu", (b"<CoSimulation ", b"<ModelExchange "))
    _patched(servo3, d / "servo3_se.fmu", (b"<CoSimulation ", b"<ScheduledExecution "))
    # an FMI 3.0 FMU whose Linux binary is in FMI 2.0's folder name, where FMI 3.0 does not look
    _patched(servo3, d / "servo3_linux64.fmu", rename={"binaries/x86_64-linux/servo3.so": "binaries/linux64/servo3.so"})
    _patched(d / "servo2.fmu", d / "servo1.fmu", (b'fmiVersion="2.0"', b'fmiVersion="1.0"'))
    return SimpleNamespace(dir=d, servo3=servo3, servo2=d / "servo2.fmu")


def write_profile(fmus, name: str, *, fmu: str = "servo3.fmu", extra: str = "", **kw) -> Path:
    path = fmus.dir / f"{name}-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(servo_profile(fmu, name=name, **kw) + extra)
    return path


def faulty(fmus, mode: int, at: float, fmu: str = "servo3.fmu") -> Path:
    return write_profile(fmus, f"fail{mode}", fmu=fmu,
                         extra=f"\n[plant.parameters]\nfail_mode = {mode}\nfail_time = {at}\n")


def model(path: Path):
    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile
    from plant_server.plant_factory import make_plant_model
    profile = load_profile(path)
    return make_plant_model(profile, load_machine(profile.machine))


COMMANDS = np.stack([0.5 * np.sin(np.arange(2000) / 300.0), np.full(2000, -0.3), np.full(2000, 0.2)], axis=1)
LOADS = np.array([2000.0, -500.0, 0.0])
START = np.array([0.3, 0.2, 0.1])


def positions(plant, commands=COMMANDS) -> np.ndarray:
    plant.reset(START)
    return np.array([plant.step(0.001, u, LOADS).positions for u in commands])


# ---------------------------------------------------------------------------- the adapter
def test_an_fmi3_plant_steps_as_fmpys_own_fmu3slave_and_as_the_fmi2_servo(fmus):
    """Fmi3Plant's fmi3SetFloat64 / fmi3DoStep / fmi3GetFloat64 on its buffers give, bit for bit, what fmpy's
    own FMU3Slave gives on the same inputs, and what the FMI 2.0 servo (the same model code) gives."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave
    from plant_server.fmu_plant import Fmi2Plant, Fmi3Plant
    p3, p2 = model(write_profile(fmus, "s3")), model(write_profile(fmus, "s2", fmu="servo2.fmu"))
    try:
        assert isinstance(p3, Fmi3Plant) and isinstance(p2, Fmi2Plant)
        y3 = positions(p3)
        assert np.array_equal(y3, positions(p2))
        assert p3.reset(START).positions.tolist() == START.tolist()          # fmi3Reset, initialised again
    finally:
        p3.close(), p2.close()
    md = read_model_description(str(fmus.servo3))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmus.servo3)), modelIdentifier=md.coSimulation.modelIdentifier)
    slave.instantiate()
    slave.setFloat64([vr[f"y0_{j}"] for j in ("boom", "arm", "bucket")], START.tolist())
    slave.enterInitializationMode(startTime=0.0)
    slave.exitInitializationMode()
    joints = ("boom", "arm", "bucket")
    ys = []
    for k, u in enumerate(COMMANDS):
        slave.setFloat64([vr[f"u_{j}"] for j in joints] + [vr[f"F_{j}"] for j in joints], [*u.tolist(), *LOADS.tolist()])
        event, terminate, early, _ = slave.doStep(k * 0.001, 0.001)
        assert not (event or terminate or early)
        ys.append(slave.getFloat64([vr[f"y_{j}"] for j in joints]))
    slave.terminate()
    slave.freeInstance()
    assert np.array_equal(y3, np.array(ys))


def test_an_fmi3_fmu_that_returns_early_is_stepped_to_the_end_of_the_period(fmus):
    """fail_mode 8: from t = 1 s each fmi3DoStep returns after one internal step (earlyReturn,
    lastSuccessfulTime). Its modelDescription says mightReturnEarlyFromDoStep: the bench finishes each
    period from where it stopped, and the positions are the uninterrupted FMU's to rounding."""
    plain = model(write_profile(fmus, "plain"))
    early = model(faulty(fmus, 8, 1.0))
    try:
        a, b = positions(plain), positions(early)
        assert early.early_return_allowed and early.early_returns == 1000 * 9     # 10 internal steps a period
        assert np.array_equal(a[:1000], b[:1000]) and np.abs(a - b).max() < 1e-12
        assert not np.array_equal(a[1000:], b[1000:])            # a step split in ten is not the same sum
    finally:
        plain.close(), early.close()


@pytest.mark.parametrize("fmu, mode, what", [
    ("servo3_noearly.fmu", 8, "fmi3DoStep at t = 1.000000 s (simulated) returned early, at t = 1.000100 s, which the "
                              "bench did not allow (its modelDescription does not say mightReturnEarlyFromDoStep)"),
    ("servo3.fmu", 9, "fmi3DoStep at t = 1.000000 s (simulated) asked to stop the simulation (terminateSimulation) "
                      "(fmi3Warning: servo: fail_mode 9 at t = 1.000000 s)"),
    ("servo3.fmu", 10, "fmi3DoStep at t = 1.000000 s (simulated) asked for event handling (eventHandlingNeeded), "
                       "which it must not without Event Mode"),
])
def test_an_fmi3_step_that_asks_to_stop_or_for_events_or_returns_early_unasked_fails(fmus, fmu, mode, what):
    from plant_server.plant_model import PlantModelFailed
    plant = model(faulty(fmus, mode, 1.0, fmu))
    try:
        with pytest.raises(PlantModelFailed) as exc:
            positions(plant)
        assert str(exc.value).startswith(f"FMU {fmu}: {what}") and exc.value.time == 1.0
        assert plant.time == pytest.approx(1.0)                  # no step counted past it
    finally:
        plant.close()


def test_units_come_from_the_fmi3_unit_definitions(fmus):
    """servo3_mm gives its positions in mm through a declared type (Float64Type Position, unit mm);
    with [plant.scale] it is the metre servo to rounding. servo3_millimetre names that unit
    "millimetre", which the bench does not know by name: its <BaseUnit m="1" factor="0.001"> says it."""
    from exhil_lib.errors import BadValue
    for name in ("servo3_mm.fmu", "servo3_millimetre.fmu"):
        with pytest.raises(BadValue, match=f"FMU {name}: output y_boom is in m.*, role boom.position is in m: "
                                           f"\\[plant.scale\\] \"boom.position\" = 0.001 in the profile says so"):
            model(write_profile(fmus, "mm", fmu=name))
    scaled = model(write_profile(fmus, "mm", fmu="servo3_millimetre.fmu", position_scale=0.001))
    metre = model(write_profile(fmus, "m"))
    try:
        assert np.abs(positions(scaled) - positions(metre)).max() < 1e-12
    finally:
        scaled.close(), metre.close()


# ---------------------------------------------------------------------------- what the user sees
def test_fmu_info_on_an_fmi3_fmu(fmus, capsys):
    from exhil.cli import main
    from exhil_lib.profile import load_profile
    assert main(["fmu", "info", str(fmus.servo3)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("FMU servo3.fmu: FMI 3.0, model 'servo'")
    assert "interfaces: co-simulation yes, model exchange no, scheduled execution no" in out
    assert "co-simulation: variable step sizes yes, early return may, event mode no" in out
    assert "platforms: x86_64-linux, c-code (this machine: x86_64-linux)" in out
    assert "units: 1 = 1; N = kg m s^-2; m = m; m/s = m s^-1; s = s" in out
    for line in ("time                  independent  continuous   Float64  s",
                 "y_boom                output       continuous   Float64  m",         # its declared type's unit
                 "Kv_ext_boom           parameter    fixed        Float64  m/s     0.16",
                 "fail_mode             parameter    fixed        Int32    -       0"):
        assert line in out
    path = fmus.dir / "from-skeleton3.toml"
    path.write_text(out.split("--profile FILE):\n")[1])
    spec = load_profile(path).plant
    joints = ("boom", "arm", "bucket")
    assert spec.inputs == {f"{j}.{k}": f"{v}_{j}" for k, v in (("spool", "u"), ("load", "F")) for j in joints}
    assert spec.start == {f"{j}.position": f"y0_{j}" for j in joints}
    assert main(["fmu", "info", str(fmus.dir / "servo3_mm.fmu")]) == 0
    assert "units: 1 = 1; N = kg m s^-2; m = m; m/s = m s^-1; mm = 0.001 m; s = s" in capsys.readouterr().out


def test_fmu_check_and_bench_on_an_fmi3_fmu_name_its_calls(fmus, capsys):
    from exhil.benchmarks.loop import plant_step_costs
    from exhil.cli import main
    from exhil_lib.profile import load_profile
    profile = write_profile(fmus, "servo3")
    assert main(["fmu", "check", "--profile", str(profile), "--steps", "300"]) == 0
    out = capsys.readouterr().out
    assert "FMU servo3.fmu (FMI 3.0) as the plant of profile servo3" in out and "fmpy validation: no problem" in out
    for j in ("boom", "arm", "bucket"):
        assert f"open loop {j}: +0.2 for 0.2 s moves it +" in out
    assert "its fmi3DoStep alone p50" in out and "the FMU's own fmi3SetFloat64 and fmi3GetFloat64" in out
    assert "check: passed" in out
    c = plant_step_costs(load_profile(profile), steps=300)["fmu"]
    assert c["calls"]["dostep"] == "fmi3DoStep" and c["dostep_us"]["p50"] <= c["step_us"]["p50"]


def test_a_campaign_draws_an_fmi3_parameter_from_its_start(fmus, tmp_path):
    from exhil.campaign.spec import load_campaign
    path = tmp_path / "c.toml"
    path.write_text(f'name = "x"\ndraws = 1\nscenarios = ["s1"]\ncontrollers = ["pid"]\n'
                    f'profile = "{write_profile(fmus, "servo3")}"\n[[parameter]]\npath = "fmu.Kv_ext_boom"\n'
                    'dist = "uniform"\nlow = 0.7\nhigh = 1.3\nrelative = true\n')
    assert load_campaign(path).parameters[0].nominal == 0.16


# ---------------------------------------------------------------------------- bad input: one line, exit 2
BAD = {
    "FMI 1.0": (dict(fmu="servo1.fmu"), "FMU servo1.fmu: FMI 1.0; the bench steps FMI 2.0 and 3.0 co-simulation FMUs"),
    "model exchange only": (dict(fmu="servo3_me.fmu"), "FMU servo3_me.fmu: model exchange only; the bench needs a "
                                                       "co-simulation FMU"),
    "scheduled execution only": (dict(fmu="servo3_se.fmu"), "FMU servo3_se.fmu: scheduled execution only; the bench "
                                                            "needs a co-simulation FMU"),
    "no binary": (dict(fmu="servo3_nobin.fmu"), "FMU servo3_nobin.fmu: no binary for this platform (x86_64-linux); "
                                                "it has c-code"),
    "a binary in FMI 2.0's folder": (dict(fmu="servo3_linux64.fmu"),
                                     "FMU servo3_linux64.fmu: no binary for this platform (x86_64-linux); it has "
                                     "linux64, c-code"),
    "a unit by its definition": (dict(fmu="servo3_millimetre.fmu", position_scale=1000.0),
                                 "[plant.scale] \"boom.position\" = 1000 does not turn millimetre (output y_boom) "
                                 "into m (that is 0.001)"),
    "instantiation fails": (dict(fmu="servo3_noinst.fmu"),
                            "FMU servo3_noinst.fmu: fmi3InstantiateCoSimulation failed: Failed to instantiate FMU "
                            "(fmi3Error: servo: built to fail its instantiation (FAIL_INSTANTIATE))"),
    "initialisation fails": (dict(extra="\n[plant.parameters]\nfail_mode = 6\n"),
                             "FMU servo3.fmu: fmi3ExitInitializationMode returned fmi3Error (fmi3Error: servo: "
                             "initialisation refused (fail_mode 6))"),
    "a Float64 given a string": (dict(extra='\n[plant.parameters]\ntau_valve = "fast"\n'),
                                 "FMU servo3.fmu: parameter tau_valve is a Float64; 'fast' is not a finite number"),
    "an Int32 given a fraction": (dict(extra="\n[plant.parameters]\nfail_mode = 1.5\n"),
                                  "FMU servo3.fmu: parameter fail_mode is an Int32; 1.5 is not a whole number"),
    **{f"first fmi3DoStep {name}": (dict(extra=f"\n[plant.parameters]\nfail_mode = {mode}\nfail_time = 0.0\n"),
                                    f"FMU servo3.fmu: fmi3DoStep at t = 0.000000 s (simulated) returned {name} "
                                    f"({name}: servo: fail_mode {mode} at t = 0.000000 s) (its first step, before the run)")
       for mode, name in ((1, "fmi3Error"), (2, "fmi3Discard"), (3, "fmi3Fatal"))},
    "first step asks to stop": (dict(extra="\n[plant.parameters]\nfail_mode = 9\nfail_time = 0.0\n"),
                                "FMU servo3.fmu: fmi3DoStep at t = 0.000000 s (simulated) asked to stop the simulation "
                                "(terminateSimulation)"),
    "first output NaN": (dict(extra="\n[plant.parameters]\nfail_mode = 4\nfail_time = 0.0\n"),
                         "FMU servo3.fmu: output y_boom = nan, y_arm = nan, y_bucket = nan, not a finite number at "
                         "t = 0.001000 s (simulated) (its first step, before the run)"),
    "first output infinite": (dict(extra="\n[plant.parameters]\nfail_mode = 7\nfail_time = 0.0\n"),
                              "FMU servo3.fmu: output v_boom = inf, v_arm = inf, v_bucket = inf, not a finite number"),
}


def children() -> list[int]:
    """This process's child processes (none may be left by a run)."""
    out = []
    for task in Path("/proc/self/task").iterdir():
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except FileNotFoundError:          # a thread that ended meanwhile has no children
            continue
    return out


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_fmi3_fmu_is_one_line_and_exit_2_before_the_run(fmus, case, capfd):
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
    ('"boom.spool" = "u_boom"', '"boom.spool" = "time"',
     "FMU servo3.fmu: time has causality independent; input boom.spool needs input"),
    ('"boom.position" = "y0_boom"', '"boom.position" = "fail_mode"',
     "FMU servo3.fmu: fail_mode is an Int32; start boom.position needs a Float64"),
])
def test_an_fmi3_variable_of_the_wrong_causality_or_type_is_named(fmus, line, wrong, expected, capfd):
    from exhil.cli import main
    path = write_profile(fmus, "bad")
    path.write_text(path.read_text().replace(line, wrong))
    assert main(["run", "--profile", str(path)]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


# ---------------------------------------------------------------------------- closing the loop
def test_the_fmi3_servo_closes_the_loop_with_the_fmi2_servos_figures(fmus):
    """~15 s: S1 in lockstep over the embedded bus on the FMI 3.0 servo and on the FMI 2.0 one (the same
    model code): the positions the gateway measured and the commands it sent are the same at every tick,
    and so are the figures, docs/fmu.md's."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    runs = {}
    for name, fmu in (("fmi3", "servo3.fmu"), ("fmi2", "servo2.fmu")):
        cfg = RunConfig(profile=str(write_profile(fmus, f"servo-{name}", fmu=fmu)))
        gateway, _, _, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
        assert type(nodes["plant"].plant).__name__ == ("Fmi3Plant" if name == "fmi3" else "Fmi2Plant")
        assert gateway.supervisor.fault.name == "NONE"
        runs[name] = (gateway.metrics(), gateway.recording())
    (m3, r3), (m2, r2) = runs["fmi3"], runs["fmi2"]
    assert len(r3["position"]) > 22000
    assert np.array_equal(r3["position"], r2["position"]) and np.array_equal(r3["command"], r2["command"])
    assert m3 == m2 and (m3["average"]["rmse_mm"], m3["average"]["maxe_mm"]) == (SERVO_RMSE, SERVO_MAXE)


def test_an_fmi3_fmu_that_asks_to_stop_during_a_run_stops_the_sensors_and_the_valves_go_neutral(fmus, capfd):
    """~4 s: terminateSimulation at t = 1 s: the plant stops its sensors, the gateway times them out and
    goes neutral, and the run's one line names the request and the simulated time."""
    from exhil.cli import main
    assert main(["run", "--profile", str(faulty(fmus, 9, 1.0))]) == 1
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    ends = [ln for ln in err if ln.startswith("exhil run: no result")]
    assert "Traceback" not in "\n".join(err) and len(ends) == 1, err
    assert ends[0].startswith("exhil run: no result: plant model failed: FMU servo3.fmu: fmi3DoStep at t = 1.000000 s "
                              "(simulated) asked to stop the simulation (terminateSimulation)"), ends
    assert "SENSOR_TIMEOUT" in ends[0] and ends[0].endswith("(valves neutral)")


@pytest.mark.slow
def test_the_fmi3_servo_closes_the_loop_over_udp_multicast_in_its_own_process(fmus, tmp_path):
    """~60 s: S1 with the FMI 3.0 servo over udp_multicast, the plant (and the probe before it) in
    processes of their own: the figures of the embedded bus to the last digit, and the positions the
    gateway logged are what fmpy's own FMU3Slave gives when the logged valve commands are replayed into
    it offline, to the sensor's 5 um."""
    from dbc.codec import BusContract
    from exhil.judging.framelog import read_log
    from exhil_lib import roles
    from exhil_lib.profile import load_profile
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave
    profile_path = write_profile(fmus, "servo3")
    js, log = tmp_path / "multi.json", tmp_path / "gw.log"
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", str(profile_path), "--bus",
                        f"udp_multicast:239.74.174.{os.getpid() % 200 + 20}", "--json", str(js), "--log", str(log)],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr
    multi = json.loads(js.read_text())
    assert multi["processes"] == "multi"
    assert (multi["average"]["rmse_mm"], multi["average"]["maxe_mm"]) == (SERVO_RMSE, SERVO_MAXE)
    # the replay: the command of tick k acts over [t_k+1, t_k+2] (test_fmu.py's, with FMU3Slave)
    profile = load_profile(profile_path)
    contract = BusContract.from_profile(profile)
    frames, meta = read_log(log)
    period, t0, first_t = profile.timing.period, frames[0].timestamp, meta.get("first_t") or 0.0
    commands, logged = {}, {}
    for msg in frames:
        k = int(round((msg.timestamp - t0 + first_t) / period))
        f = contract.decode(msg)
        if f is None or not f.valid:
            continue
        v = f.values
        if not msg.is_rx and roles.VALVE_COMMAND[0] in v and k not in commands:
            commands[k] = [v[c] * v.get(e, 1) for c, e in zip(roles.VALVE_COMMAND, roles.VALVE_ENABLE)]
        for i, role in enumerate(roles.POSITION):
            if msg.is_rx and role in v:
                logged.setdefault(k, [None] * 3)[i] = v[role]
    md = read_model_description(str(fmus.servo3))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    joints = ("boom", "arm", "bucket")
    slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmus.servo3)), modelIdentifier=md.coSimulation.modelIdentifier)
    slave.instantiate()
    from exhil.running.run import build_cycle
    from exhil_lib.machine import load_machine
    from exhil_lib.scenario import load_scenario
    start = build_cycle(load_scenario("s1"), load_machine(profile.machine)).cylinder_reference(0.0).position.tolist()
    slave.setFloat64([vr[f"y0_{j}"] for j in joints], start)
    slave.enterInitializationMode(startTime=0.0)
    slave.exitInitializationMode()
    q = contract.quantiser(roles.POSITION[0])
    replayed, seen = {}, {}
    for k in range(max(logged) + 1):
        y = slave.getFloat64([vr[f"y_{j}"] for j in joints])
        if k in logged and None not in logged[k]:
            replayed[k], seen[k] = [q(p) for p in y], logged[k]
        slave.setFloat64([vr[f"u_{j}"] for j in joints], commands.get(k - 1, [0.0, 0.0, 0.0]))
        slave.doStep(k * period, period)
    slave.terminate()
    slave.freeInstance()
    assert len(seen) > 22000 and replayed == seen
