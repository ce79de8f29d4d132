"""The supervisor's limits are the profile's ([supervision], profiles/README.md), not the code's:
a limit set there is the one the gateway applies, and a mistake in the table is one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from exhil_lib.errors import BadValue
from exhil_lib.profile import load_profile
from exhil.running.run import RunConfig, check_config, resolve_profile, run_embedded_lockstep
from gateway.supervisor import Fault, Limits


def _profile(tmp_path: Path, table: str) -> str:
    path = tmp_path / "limited.toml"
    path.write_text(f'extends = "bench"\nname = "limited"\n\n[supervision]\n{table}\n')
    return str(path)


def test_the_shipped_profiles_take_the_default_limits():
    for name in ("bench", "foreign-j1939", "realistic"):
        assert Limits.from_profile(load_profile(name)) == Limits()


def test_a_speed_limit_set_in_the_profile_is_the_one_the_gateway_applies(tmp_path):
    # S1's cylinders move at several cm/s: a limit of 0.02 m/s (+ 0.01 mm a frame) takes that for a
    # broken sensor
    cfg = RunConfig(scenario="s1", profile=_profile(tmp_path, "max_speed = 0.02\nrate_allowance = 0.00001"))
    profile = resolve_profile(cfg)
    assert Limits.from_profile(profile).max_speed == 0.02
    gateway, *_ = run_embedded_lockstep(cfg, profile, max_time=6.0)
    assert gateway.supervisor.limits.max_speed == 0.02
    assert gateway.supervisor.fault is Fault.IMPLAUSIBLE_RATE and gateway.sequencer.cycle_aborted
    default = RunConfig(scenario="s1")
    gateway, *_ = run_embedded_lockstep(default, resolve_profile(default), max_time=6.0)
    assert gateway.supervisor.fault is Fault.NONE        # the same 6 s under the default 1 m/s


@pytest.mark.parametrize("table, said", [
    ("max_sped = 0.5", "'max_sped' is not a supervisor limit"),
    ("max_speed = -1.0", "max_speed = -1.0: a positive number"),
    ("noise_window = 2.5", "noise_window = 2.5: a positive integer"),
])
def test_a_mistake_in_the_table_is_one_line(tmp_path, table, said):
    cfg = RunConfig(profile=_profile(tmp_path, table))
    with pytest.raises(BadValue, match=said.replace("(", r"\(")):
        check_config(cfg)
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", cfg.profile],
                       capture_output=True, text=True, timeout=120)
    out = (r.stdout + r.stderr).strip().splitlines()
    assert r.returncode != 0 and len(out) == 1 and said in out[0], out
