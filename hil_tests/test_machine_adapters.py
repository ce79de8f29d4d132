"""The plant's machine adapters (plant_server/machine_adapter.py): found by the profile's `adapter` in the
`exhil.plant_adapters` entry points, an unknown name refused in one line, and no CANopen branch left in the
plant node or the run's composition. About 3 s (one `exhil run` that stops at its check)."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from dbc.codec import BusContract
from exhil.run import PLANT_READS, build_plant, open_node_bus
from exhil_lib.errors import NotFound
from exhil_lib.profile import load_profile
from plant_server.machine_adapter import ENTRY_POINT_GROUP, plant_adapter_class

ROOT = Path(__file__).resolve().parents[1]


def test_the_word_canopen_is_not_in_the_plant_node_nor_the_run():
    # issue 23: what differs for a CANopen machine is its adapters', not a branch in these files
    for path in ("plant_server/node.py", "exhil/run.py"):
        text = (ROOT / path).read_text().lower()
        assert "canopen" not in text, f"{path} line {text[:text.index('canopen')].count(chr(10)) + 1}"


def test_the_shipped_adapters_are_registered_in_the_entry_point_group():
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert {"can", "canopen"} <= set(eps)
    for name in ("can", "canopen"):
        assert plant_adapter_class(name) is eps[name].load()
        assert plant_adapter_class(name).name == name


@pytest.mark.parametrize("profile_name, adapter", [("bench", "can"), ("canopen", "canopen"),
                                                   ("foreign-j1939", "can")])
def test_a_profile_gets_the_adapter_its_entry_point_names(profile_name, adapter):
    profile = load_profile(profile_name).with_bus("virtual:adapters-" + profile_name)
    assert profile.adapter == adapter
    registered = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}[adapter].load()
    bus = open_node_bus(profile, PLANT_READS, BusContract.from_profile(profile))
    try:
        plant = build_plant(bus, profile, "s1")
        try:
            assert type(plant.adapter) is registered
            assert plant.report()["adapter"] == adapter
            # a CANopen machine's devices are its valves: the plant's status shows their states
            assert plant.status()["valves"] == plant.adapter.valve_states()
            assert (plant.report()["devices"] is None) == (adapter == "can")
        finally:
            plant.plant.close()
    finally:
        bus.shutdown()


def test_an_unknown_adapter_is_one_line_and_exit_2(tmp_path):
    profile = tmp_path / "odd.toml"
    profile.write_text('extends = "bench"\nname = "odd"\nadapter = "no-such-machine"\n')
    with pytest.raises(NotFound, match="unknown machine adapter 'no-such-machine'"):
        plant_adapter_class(load_profile(str(profile)).adapter)
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", str(profile)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown machine adapter 'no-such-machine'" in lines[0], r.stderr
    assert "can, canopen" in lines[0]                       # what it could have been
    assert "Traceback" not in r.stdout + r.stderr
