"""The plant's machine adapters (plant_server/machine_adapter.py): found by the profile's `adapter` in the
`exhil.plant_adapters` entry points, an unknown name refused in one line, and no CANopen branch left in the
plant node or the run's composition; a package of its own adds one. About 20 s (one `exhil run` that stops
at its check, a package installed and one embedded S1 through its adapter)."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from dbc.codec import BusContract
from exhil.running.run import PLANT_READS, build_plant, open_node_bus
from exhil_lib.errors import NotFound
from exhil_lib.profile import load_profile
from plant_server.machine_adapter import ENTRY_POINT_GROUP, plant_adapter_class

ROOT = Path(__file__).resolve().parents[1]


def test_the_word_canopen_is_not_in_the_plant_node_nor_the_run():
    # issue 23: what differs for a CANopen machine is its adapters', not a branch in these files
    for path in ("plant_server/node.py", "exhil/running/run.py"):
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


ADAPTER = '''
"""The bench's nodes, counting the ticks they send sensor frames on (a plug-in of its own)."""

from plant_server.can_adapter import CanPlantAdapter


class CountingCan(CanPlantAdapter):
    name = "{name}"

    def __init__(self, profile, contract):
        super().__init__(profile, contract)
        self.sensor_ticks = 0

    def send_sensors(self, t):
        self.sensor_ticks += 1
        super().send_sensors(t)

    def describe(self):
        return {{"sensor_ticks": self.sensor_ticks}}
'''

PYPROJECT = '''
[build-system]
requires = ["setuptools>=70.1"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "0.1.0"

[project.entry-points."exhil.plant_adapters"]
{name} = "{module}:CountingCan"

# a machine protocol has two sides: its gateway side here is the plain CAN one, as the bench's
[project.entry-points."exhil.gateway_adapters"]
{name} = "gateway.machine_adapter:MachineAdapter"

[tool.setuptools]
packages = ["{module}"]
'''


def test_an_adapter_from_an_installed_package_is_the_one_its_profile_names(tmp_path):
    """A package of its own registers a plant adapter in the entry point group; a profile that names it
    runs S1 through it (the same frames as the bench's, so the same figures to the last digit). About
    10 s: the install without network, one embedded S1, the uninstall."""
    import importlib
    import textwrap
    import uuid
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    tag = uuid.uuid4().hex[:8]
    name, module, dist = f"counting-can-{tag}", f"exhil_test_adapter_{tag}", f"exhil-test-adapter-{tag}"
    src = tmp_path / "src"
    (src / module).mkdir(parents=True)
    (src / "pyproject.toml").write_text(textwrap.dedent(PYPROJECT.format(name=name, module=module, dist=dist)))
    (src / module / "__init__.py").write_text(ADAPTER.format(name=name))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    r = subprocess.run([*pip, "install", "--no-build-isolation", "--no-index", "--no-deps", "-q", str(src)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    try:
        importlib.invalidate_caches()
        profile_file = tmp_path / "counting.toml"
        profile_file.write_text(f'extends = "bench"\nname = "counting"\nadapter = "{name}"\n')
        cfg = RunConfig(profile=str(profile_file))
        gateway, _, _, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
        plant = nodes["plant"]
        try:
            assert type(plant.adapter).__module__ == module and plant.report()["adapter"] == name
            assert type(gateway.adapter).__name__ == "MachineAdapter"
            assert plant.report()["devices"] == {"sensor_ticks": plant.ticks} and plant.ticks > 20000
            assert gateway.metrics()["average"]["rmse_mm"] == 0.0913914412878075     # the bench's S1
        finally:
            plant.plant.close()
    finally:
        r = subprocess.run([*pip, "uninstall", "-y", "-q", dist], cwd=tmp_path, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
