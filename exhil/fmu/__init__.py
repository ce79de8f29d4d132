"""FMUs on the bench (docs/fmu.md): `exhil fmu info / check / export` (cli.py), the built-in plant
exported (export.py, excavator_slave.py), the servo test FMU in C (servo_model.h, as FMI 2.0 in servo.c
and as FMI 3.0 in servo3.c; servo.py builds them), what a step costs (cost.py). The adapter itself is
the plant's: plant_server/fmu_plant.py."""

from __future__ import annotations

import signal
import subprocess
import sys

from exhil_lib.errors import BadValue


def probe_in_child(profile, scenario: str, timeout: float = 120.0) -> None:
    """The profile's FMU plant loaded, initialised at the scenario's start and stepped once, in a child
    process: before a run whose plant runs in its own process, a mistake is said in one line (BadValue)
    and an FMU that crashes its process takes down only that child."""
    cmd = [sys.executable, "-m", "exhil.fmu.cli", "fmu", "probe", "--profile", str(profile.source), "--scenario",
           str(scenario), "--period", repr(profile.timing.period)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise BadValue(f"FMU {profile.plant.name}: loading and stepping it once took over {timeout:g} s") from None
    if r.returncode == 0:
        return
    lines = [ln.strip() for ln in (r.stderr or "").splitlines() if ln.strip()]
    if r.returncode < 0:
        try:
            sig = signal.Signals(-r.returncode).name
        except ValueError:
            sig = f"signal {-r.returncode}"
        raise BadValue(f"FMU {profile.plant.name}: loading it and stepping it once crashed the process that "
                       f"did it ({sig}): its library is broken; nothing was started")
    last = lines[-1] if lines else f"exit code {r.returncode}"
    raise BadValue(last.removeprefix("exhil fmu: "))
