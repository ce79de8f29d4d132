"""A control law from a package of its own, outside this repository: installed with pip, found through the
`exhil.controllers` entry points, run on S1 with `exhil run --controller NAME` and its own gain file,
then uninstalled (docs/controllers.md, "A law from your own package").

It builds and installs a real package (pyproject.toml, one module, one gain file) into the environment
the tests run in, with the setuptools the test extra installs and no network (--no-build-isolation,
--no-index). The law's name is unique to the run, so a test session beside this one never meets it.
About 15 s: the install, one S1 run in its own process, the uninstall."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAW = '''
"""A proportional-integral law: u = kp e + u_i, u_i <- clip(u_i + T ki e, -1, 1)."""

import numpy as np

from gateway.controllers.base import Controller, per_joint


class ProportionalIntegral(Controller):
    gain_file = __file__.rsplit("/", 1)[0] + "/gains.toml"

    def __init__(self, gains, period):
        super().__init__(gains, period)
        g = per_joint(gains, {"kp": None, "ki": 0.0})
        self._kp = [float(v) for v in g["kp"]]
        self._ki_T = [period * float(v) for v in g["ki"]]
        self.integral = [0.0, 0.0, 0.0]
        self._out = np.zeros(3)

    def reset(self, error0):
        self.integral = [0.0, 0.0, 0.0]
        self._out[:] = 0.0
        self.diagnostics.clear(sliding=np.nan)

    def update(self, error):
        out, integral = self._out, self.integral
        for i in range(3):
            e = float(error[i])
            out[i] = self._kp[i] * e + integral[i]
            integral[i] = min(1.0, max(-1.0, integral[i] + self._ki_T[i] * e))
        return out
'''

GAINS = '''
controller = "{name}"
description = "a law from a package of its own (hil_tests/test_controller_plugin.py)"
[common]
kp = 30.0
ki = 1000.0
'''

PYPROJECT = '''
[build-system]
requires = ["setuptools>=70.1"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "0.1.0"
description = "A control law for excavator-hil from outside its repository"

[project.entry-points."exhil.controllers"]
{name} = "{module}:ProportionalIntegral"

[tool.setuptools]
packages = ["{module}"]

[tool.setuptools.package-data]
{module} = ["gains.toml"]
'''


def pip(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture
def installed_law(tmp_path):
    """(law name, its gain file as installed): a package built here and installed, uninstalled after."""
    tag = uuid.uuid4().hex[:8]
    name, module, dist = f"test-pi-{tag}", f"exhil_test_law_{tag}", f"exhil-test-law-{tag}"
    src = tmp_path / "src"
    (src / module).mkdir(parents=True)
    (src / "pyproject.toml").write_text(textwrap.dedent(PYPROJECT.format(name=name, module=module, dist=dist)))
    (src / module / "__init__.py").write_text(LAW)
    (src / module / "gains.toml").write_text(GAINS.format(name=name))
    r = pip("install", "--no-build-isolation", "--no-index", "--no-deps", "-q", str(src), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    try:
        where = subprocess.run([sys.executable, "-c", f"import {module}; print({module}.__file__)"],
                               cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert where.returncode == 0, where.stderr
        installed = Path(where.stdout.strip()).parent
        assert src not in installed.parents              # the installed copy, not the source folder
        yield name, installed / "gains.toml"
    finally:
        r = pip("uninstall", "-y", "-q", dist, cwd=tmp_path)
        assert r.returncode == 0, r.stdout + r.stderr


def exhil(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exhil.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_a_law_from_an_installed_package_runs_s1_by_name(installed_law, tmp_path):
    name, gain_file = installed_law
    out = tmp_path / "run.json"
    r = exhil("run", "--controller", name, "--json", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())
    assert result["controller"] == name and result["completed"]
    assert Path(result["gains"]) == gain_file               # its own gain file, as installed
    rmse = result["average"]["rmse_mm"]
    assert 0.0 < rmse < 1.0, rmse                           # a PI on the shared feedforward tracks S1
    assert f"S1 with {name}" in r.stdout


def test_an_uninstalled_law_is_one_line_and_exit_2(tmp_path):
    r = exhil("run", "--controller", "no-such-law", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "unknown controller 'no-such-law'; known: afsmc, fo-astsmc" in r.stderr


def test_the_shipped_laws_are_registered_as_entry_points_under_their_own_names():
    """Every law in gateway/controllers/ is in pyproject.toml's `exhil.controllers` group, under the name
    its class is registered as, and the installed metadata says the same (a stale install would not)."""
    import ast
    import tomllib
    from importlib.metadata import entry_points

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["exhil.controllers"]
    in_modules = {}
    for f in (ROOT / "gateway" / "controllers").glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ClassDef):
                for d in node.decorator_list:
                    if isinstance(d, ast.Call) and getattr(d.func, "id", None) == "register":
                        in_modules[d.args[0].value] = f"gateway.controllers.{f.stem}:{node.name}"
    assert declared == in_modules
    installed = {ep.name: ep.value for ep in entry_points(group="exhil.controllers") if ep.name in declared}
    assert installed == declared, "the installed entry points are stale: pip install -e ."
