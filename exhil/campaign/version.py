"""The versions a campaign's fingerprint carries: of the code that decides a row's figures, and of the
data it reads. A table computed by other code or data is not resumed (exhil/campaign/table.py): its rows
would not reproduce with `exhil run --sample`, and new rows beside them would mix two models.

- `code_version()`: a hash of the source of the bus-free run of a sample, the path every row's figures
  come from (CODE below: the simulation, the plant model and its sensors, the gateway's supervisor, tick
  and control laws, the bus contract's quantisation and E2E check, the trajectory and the machine and
  scenario readers, the campaign's draws and verdicts). Each module is hashed as its syntax tree without
  docstrings, so comments, docstrings and formatting do not count; a change to any statement does, even
  one that leaves the figures as they were (then the table is recomputed, or kept in another folder).
  The over-bus path (`--over-bus`: the nodes, the bus) is not in it: tests hold it equal to the bus-free
  run bit for bit (hil_tests/test_campaign.py, test_closed_loop.py).
- `data_version(campaign)`: a hash of what the campaign's samples read: its scenarios' content (cut to
  the horizon), its gain values, its profile (its DBC's text in place of the DBC's path) and its machine.

Pure but for reading those modules' source.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import importlib.util
import json
import pkgutil
from pathlib import Path

# (module, names) or (module, None: all of it); a name is top-level (a function, class or constant) or a
# class's method ("Campaign.sample"); a package name ending in ".*": its every module
CODE = (
    ("exhil.running.sim", None),
    ("exhil.running.sim_loop", None),
    ("exhil.running.run", ("START_DELAY", "RunConfig", "resolve_profile", "build_cycle", "gain_set",
                           "resolve_gains", "build_control", "cycle_table")),
    ("exhil.running.engine", ("shipped_scenario", "scenario_file")),
    ("exhil.running.toml_writer", None),
    ("exhil.running.machine_paths", None),
    ("exhil.campaign.spec", ("Distribution", "Parameter", "Sample", "STREAM_SEED", "SEED_PATHS", "STREAMS",
                             "Campaign.locate", "Campaign.draw_values", "Campaign.draws_own_seed",
                             "Campaign.sample_seed", "Campaign.sample", "Campaign.gain_set", "plant_table")),
    ("exhil.campaign.runner", None),
    ("plant_server.plant_model", None),
    ("plant_server.plant_factory", None),
    ("plant_server.fmu_plant", None),
    ("plant_server.fmu_description", None),
    ("plant_server.model", None),
    ("plant_server.hydraulics", None),
    ("plant_server.nonidealities", None),
    ("plant_server.sensor_model", None),
    ("plant_server.cycle_clock", None),
    ("gateway.assembly", None),
    ("gateway.records", None),
    ("gateway.core", None),
    ("gateway.drive", None),
    ("gateway.drive_state", None),
    ("gateway.feedforward", None),
    ("gateway.interlock", None),
    ("gateway.sequencer", None),
    ("gateway.supervisor", None),
    ("gateway.tick", None),
    ("gateway.outputs", None),
    ("gateway.controllers.*", None),
    ("exhil_lib.machine", None),
    ("exhil_lib.linkage", None),
    ("exhil_lib.trajectory", None),
    ("exhil_lib.scenario", None),
    ("exhil_lib.profile", None),
    ("exhil_lib.plant_spec", None),
    ("exhil_lib.layers", None),
    ("exhil_lib.metrics", None),
    ("exhil_lib.roles", None),
    ("dbc.codec", None),
    ("dbc.e2e", None),
    ("dbc.quantise", None),
    ("dbc.fastpath", None),
    ("dbc.canopen_map", None),
)


def _modules() -> list[tuple[str, tuple | None]]:
    out = []
    for name, names in CODE:
        if name.endswith(".*"):
            pkg = importlib.util.find_spec(name[:-2])
            subs = sorted(m.name for m in pkgutil.iter_modules(pkg.submodule_search_locations))
            out += [(name[:-2], None)] + [(f"{name[:-2]}.{m}", None) for m in subs]
        else:
            out.append((name, names))
    return out


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


def _top_level_name(node: ast.stmt) -> str | None:
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return node.name
    if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
        return node.targets[0].id
    if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
        return node.target.id
    return None


def _named(body: list, prefix: str = "") -> dict:
    """{name: node} of a module's top-level statements and of its classes' methods ("Class.method")."""
    out = {}
    for node in body:
        name = _top_level_name(node)
        if name is None:
            continue
        out[prefix + name] = node
        if isinstance(node, ast.ClassDef) and not prefix:
            out.update(_named(node.body, f"{name}."))
    return out


def source_digest(source: str, names: tuple | None = None) -> str:
    """A module's source as its syntax tree without docstrings (only `names`, if given)."""
    tree = _strip_docstrings(ast.parse(source))
    if names is not None:
        every = _named(tree.body)
        picked = {n: every[n] for n in names if n in every}
        missing = set(names) - set(picked)
        if missing:
            raise LookupError(f"exhil.campaign.version.CODE names {', '.join(sorted(missing))}, which the "
                              f"module no longer has: update the list")
        tree = ast.Module(body=[picked[n] for n in names], type_ignores=[])
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest()


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    h = hashlib.sha256()
    for name, names in _modules():
        origin = importlib.util.find_spec(name).origin
        h.update(f"{name}:{source_digest(Path(origin).read_text(), names)}\n".encode())
    return h.hexdigest()[:16]


def data_version(campaign) -> str:
    from exhil.campaign.runner import base_scenarios, gain_dicts
    from exhil_lib.machine import load_machine
    from exhil_lib.profile import load_profile

    profile = load_profile(campaign.profile)
    dbc = hashlib.sha256(Path(profile.dbc_path).read_bytes()).hexdigest()
    machine = load_machine(profile.machine)
    text = json.dumps({"scenarios": base_scenarios(campaign), "gains": gain_dicts(campaign),
                       "profile": repr(dataclasses.replace(profile, dbc_path=dbc, source="")),
                       "machine": repr(dataclasses.replace(machine, source=""))}, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
