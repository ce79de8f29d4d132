"""The gateway is assembled in one place (gateway/assembly.py) that the node and the bus-free simulation
both call, its parts meet through records and never through the node, and what differs between kinds of
machine is a machine adapter found by the profile's name in the entry-point group exhil.gateway_adapters
(gateway/machine_adapter.py). A few seconds in all: nothing here runs a cycle."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
import types
import uuid
from importlib.metadata import entry_points
from pathlib import Path

import can
import pytest

from exhil.running.run import RunConfig, build_gateway, resolve_profile
from exhil_lib.errors import NotFound
from gateway.canopen_loop import CanopenAdapter
from gateway.machine_adapter import ENTRY_POINT_GROUP, MachineAdapter, adapter_class, gateway_adapter
from gateway.node import GatewayNode

ROOT = Path(__file__).resolve().parent.parent


def _gateway(profile_name: str) -> GatewayNode:
    bus = can.Bus(interface="embedded", channel=f"assembly-{uuid.uuid4().hex[:8]}")
    return build_gateway(bus, resolve_profile(RunConfig(profile=profile_name)), RunConfig(profile=profile_name))


def test_the_simulation_builds_no_gateway_part_itself():
    """exhil/running/sim.py takes the gateway's parts from the assembly: from the gateway package it imports the
    builder alone, and it constructs none of the parts' classes."""
    tree = ast.parse((ROOT / "exhil" / "running" / "sim.py").read_text())
    from_gateway = {(n.module, a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                    and (n.module or "").split(".")[0] == "gateway" for a in n.names}
    plain = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names if a.name.startswith("gateway")]
    assert from_gateway == {("gateway.assembly", "build_parts")} and not plain
    parts = {"Supervisor", "Sequencer", "StartInterlock", "Drive", "ControlCore", "ValveOutputStage",
             "SequenceChecker", "GatewayInputs", "GatewayOutputs", "Limits", "Measurements"}
    called = {n.func.id if isinstance(n.func, ast.Name) else getattr(n.func, "attr", None)
              for n in ast.walk(tree) if isinstance(n, ast.Call)}
    assert not called & parts


def _held(obj, seen: set, depth: int = 0):
    """Every object `obj` holds: attributes (__dict__, __slots__), items of lists, tuples, dicts, the
    closures and `self` of the functions it holds, to a depth of 6."""
    if id(obj) in seen or depth > 6 or isinstance(obj, (str, bytes, int, float, bool, type(None), type)):
        return
    seen.add(id(obj))
    yield obj
    children = []
    if isinstance(obj, dict):
        children = list(obj.values())
    elif isinstance(obj, (list, tuple, set, frozenset)):
        children = list(obj)
    elif isinstance(obj, types.MethodType):
        children = [obj.__self__, obj.__func__]
    elif isinstance(obj, types.FunctionType):
        children = [c.cell_contents for c in (obj.__closure__ or ()) if c.cell_contents is not None]
    elif type(obj).__module__.split(".")[0] in ("gateway", "dbc", "exhil_lib"):
        children = list(getattr(obj, "__dict__", {}).values())
        for cls in type(obj).__mro__:
            for name in getattr(cls, "__slots__", ()):
                if hasattr(obj, name):
                    children.append(getattr(obj, name))
    for child in children:
        yield from _held(child, seen, depth + 1)


@pytest.mark.parametrize("profile_name", ["bench", "canopen"])
def test_no_gateway_part_holds_the_node(profile_name):
    """Nothing the assembly built reaches the node: not as an attribute, not through a callback it was
    given (the outputs once held the node to send; the inputs, to reset)."""
    gw = _gateway(profile_name)
    try:
        reached = [o for o in _held(gw.parts, set()) if o is gw]
        assert reached == []
        assert gw.parts.inputs is not None and gw.parts.outputs is not None     # the walk saw them
        assert any(o is gw.measurements for o in _held(gw.parts.inputs, set()))
    finally:
        gw.bus.shutdown()


def test_the_word_canopen_is_not_in_the_node_its_inputs_or_the_simulation():
    for rel in ("gateway/node.py", "gateway/inputs.py", "exhil/running/sim.py"):
        assert "canopen" not in (ROOT / rel).read_text().lower(), rel


def test_the_shipped_adapters_are_entry_points_and_the_profile_chooses():
    eps = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert eps["can"] == "gateway.machine_adapter:MachineAdapter"
    assert eps["canopen"] == "gateway.canopen_loop:CanopenAdapter"
    assert adapter_class("can") is MachineAdapter and adapter_class("canopen") is CanopenAdapter
    bench, canopen = _gateway("bench"), _gateway("canopen")
    try:
        assert type(bench.adapter) is MachineAdapter and bench.adapter.name == "can"
        assert bench.adapter.peers_before_bring_up() == set() and bench.adapter.start_waits_for_positions
        assert type(canopen.adapter) is CanopenAdapter and canopen.adapter.name == "canopen"
        assert not canopen.adapter.start_waits_for_positions and canopen.adapter.no_positions_before_tick == 1
        # its nodes' heartbeats (0x700 + node id) are what must be heard before the bring-up
        ids = {0x700 + n.node_id for n in canopen.adapter.cfg.nodes}
        assert canopen.adapter.peers_before_bring_up() == ids and len(ids) == 6
    finally:
        bench.bus.shutdown()
        canopen.bus.shutdown()


def test_an_unknown_adapter_is_one_clear_error(tmp_path):
    profile = dataclasses.replace(resolve_profile(RunConfig()), adapter="isobus")
    with pytest.raises(NotFound, match="unknown machine adapter 'isobus'.*known: can, canopen"):
        gateway_adapter(profile, None)
    # on the command line: one line, exit 2
    path = tmp_path / "isobus.toml"
    path.write_text('extends = "bench"\nname = "isobus"\nadapter = "isobus"\n')
    r = subprocess.run([sys.executable, "-m", "exhil.cli", "run", "--profile", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown machine adapter 'isobus'" in lines[0], r.stderr
