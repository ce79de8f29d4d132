"""The project uses python-can's buses through their public interface (ast scan of every project module,
the tests and the development tools): outside a bus class (a subclass of BusABC, where python-can's hooks
are defined) no code touches `_recv_internal` (recv() calls it), reads a bus's non-public attribute
(`bus._multicast`, `bus._filters`) or its `pending` queue, or sets an attribute on a bus object (what
the project knows of a bus it keeps beside it: exhil_lib/busio.py `bus_traits`). A bus object is a name
bound to what opens one (can.Bus, open_bus, open_node_bus, EmbeddedBus...) in the same module, a name
called bus (`bus`, `self.bus`, `gw_bus`), or a parameter annotated BusABC. Costs well under a second."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from hil_tests.test_imports import ROOT, project_modules

OPENERS = {"Bus", "ThreadSafeBus", "open_bus", "open_node_bus", "EmbeddedBus", "UdpMulticastBus",
           "SocketcanBus", "VirtualBus"}
BUS_NAME = re.compile(r"^(bus|\w+_bus)$")
# a test that instruments a bus it owns to record the order of its calls: not the project using a bus
ALLOWED = {("hil_tests/test_requests.py", "client.bus.send"), ("hil_tests/test_requests.py", "client.bus.recv")}


def _callee(node: ast.AST) -> str | None:
    if isinstance(node, ast.Call):
        f = node.func
        return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
    return None


def _opens_bus(node: ast.AST) -> bool:
    if isinstance(node, ast.BoolOp):                 # bus or open_bus(...)
        return any(_opens_bus(v) for v in node.values)
    return _callee(node) in OPENERS


def _target_names(target: ast.AST) -> list[str]:
    if isinstance(target, ast.Name):
        return [target.id]
    if isinstance(target, ast.Attribute):
        return [target.attr]
    return []


def bus_names(tree: ast.AST) -> set[str]:
    """Identifiers that hold a bus somewhere in this module."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            value = node.value
            for t in targets:
                if isinstance(t, ast.Tuple) and isinstance(value, ast.Tuple):
                    for tt, vv in zip(t.elts, value.elts):
                        if _opens_bus(vv):
                            names.update(_target_names(tt))
                elif value is not None and _opens_bus(value):
                    names.update(_target_names(t))
        elif isinstance(node, ast.withitem) and node.optional_vars is not None and _opens_bus(node.context_expr):
            names.update(_target_names(node.optional_vars))
        elif isinstance(node, ast.arg) and node.annotation is not None and "BusABC" in ast.unparse(node.annotation):
            names.add(node.arg)
    return names


def _is_bus(node: ast.AST, names: set[str]) -> bool:
    ident = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
    return ident is not None and (ident in names or bool(BUS_NAME.match(ident)))


def _private(attr: str) -> bool:
    return attr.startswith("_") and not (attr.startswith("__") and attr.endswith("__"))


def violations(source: str, filename: str = "<source>") -> list[str]:
    tree = ast.parse(source, filename)
    names = bus_names(tree)
    out: list[str] = []

    def visit(node: ast.AST, in_bus_class: bool) -> None:
        if isinstance(node, ast.ClassDef):
            in_bus_class = any("BusABC" in ast.unparse(b) for b in node.bases)
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Attribute):
            if node.attr == "_recv_internal" and isinstance(node.ctx, ast.Load) and not in_bus_class:
                out.append(f"{where}: {ast.unparse(node)}: python-can's hook behind recv(), called from outside a bus class")
            elif _is_bus(node.value, names) and not (in_bus_class and isinstance(node.value, ast.Name)
                                                     and node.value.id == "self"):
                if isinstance(node.ctx, (ast.Store, ast.Del)):
                    out.append(f"{where}: {ast.unparse(node)}: an attribute set on a bus object")
                elif _private(node.attr) or node.attr == "pending":
                    out.append(f"{where}: {ast.unparse(node)}: a bus's non-public attribute")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id in ("getattr", "setattr", "hasattr", "delattr") and len(node.args) >= 2
              and _is_bus(node.args[0], names) and not in_bus_class):
            attr = node.args[1].value if isinstance(node.args[1], ast.Constant) else None
            if node.func.id in ("setattr", "delattr"):
                out.append(f"{where}: {ast.unparse(node)}: an attribute set on a bus object")
            elif isinstance(attr, str) and (_private(attr) or attr == "pending" or attr.startswith("exhil")):
                out.append(f"{where}: {ast.unparse(node)}: a bus attribute python-can does not offer")
        for child in ast.iter_child_nodes(node):
            visit(child, in_bus_class)

    visit(tree, False)
    return out


def project_files(root: Path = ROOT) -> list[Path]:
    files = [root / p.relative_to(ROOT) for p in project_modules().values()]
    files += sorted((root / "hil_tests").glob("*.py"))
    return [f for f in files if f.exists()]


def test_no_bus_internals_outside_bus_classes():
    found = []
    for f in project_files():
        rel = str(f.relative_to(ROOT))
        found += [v for v in violations(f.read_text(), rel) if (rel, v.split(": ")[1]) not in ALLOWED]
    assert not found, "python-can buses used past their public interface:\n" + "\n".join(found)


def test_the_scan_finds_each_kind_of_use():
    """The scan itself, on the forms the project once had (exhil_lib/busio.py, embedded_bus.py and
    bench_canopen.py before issue 23): each is found, and a bus class's own hooks are not."""
    src = '''
import can
class Inbox:
    def __init__(self, bus):
        self.accept = getattr(bus, "exhil_accept", None)
        self._recv_internal = bus._recv_internal
        self._pending = getattr(bus, "pending", None)
def open_bus(spec):
    bus = can.Bus(interface=spec.interface)
    bus.exhil_accept = None
    setattr(bus, "x", 1)
    return bus
def grow(bus):
    return bus._multicast._socket
class Bench:
    def __init__(self):
        self.peer = can.Bus(interface="embedded")
    def drain(self):
        self.peer.pending.clear()
class MyBus(can.BusABC):
    def __init__(self):
        self._queue = []
        self.pending = self._queue
    def _recv_internal(self, timeout):
        return self._queue.pop(), True
'''
    found = violations(src)
    lines = sorted(int(v.split(":")[1]) for v in found)
    assert lines == [5, 6, 7, 10, 11, 14, 19], found
