"""The import graph of the project's packages, read from the source (ast: every import, also those inside
functions, which run as surely as the ones at the top): no import loops, and the three layers
(docs/architecture.md): the shell imports anything; a node imports the contract and the library, never
the shell nor another node; the contract imports the library; the library imports only itself. The
development tools (devtools/exhil_dev, a distribution of their own) may import anything, and no runtime
package imports them."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHELL = ("exhil",)
NODES = ("gateway", "plant_server", "ecu_sim")
CONTRACT = ("dbc",)
LIBRARY = ("exhil_lib",)
DEV_TOOLS = ("exhil_dev",)
PACKAGES = DEV_TOOLS + SHELL + NODES + CONTRACT + LIBRARY
FOLDERS = {"exhil_dev": ROOT / "devtools" / "exhil_dev"}        # the others: ROOT / <package>


def project_modules() -> dict[str, Path]:
    modules = {}
    for pkg in PACKAGES:
        folder = FOLDERS.get(pkg, ROOT / pkg)
        for f in folder.rglob("*.py"):
            name = ".".join(f.relative_to(folder.parent).with_suffix("").parts).removesuffix(".__init__")
            modules[name] = f
    return modules


def imports_of(source: str, filename: str = "<source>") -> set[str]:
    """Every module name one source file imports (dotted, as written)."""
    targets = set()
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            targets.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            targets.update(f"{node.module}.{a.name}" for a in node.names)
    return targets


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in modules}
    for m, f in modules.items():
        for t in imports_of(f.read_text(), str(f)):
            r = resolve(t)
            if r is not None and r != m:
                graph[m].add(r)
    return graph


def import_loops(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    loops: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                loops.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return loops


def test_the_graph_is_read_from_the_source():
    graph = import_graph()
    assert "dbc.codec" in graph["gateway.node"] and "exhil_lib.node_runtime" in graph["gateway.node"]
    assert import_loops({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_loops():
    loops = import_loops(import_graph())
    assert not loops, f"import loops: {[sorted(loop) for loop in loops]}"


def may_import(importer: str, imported: str) -> bool:
    """The layering rule for one import, by top-level package."""
    a, b = importer.split(".")[0], imported.split(".")[0]
    if a == b or a in DEV_TOOLS:
        return True
    if b in DEV_TOOLS:                           # development tools are never a runtime dependency
        return False
    if a in SHELL:
        return True
    if a in NODES:
        return b in CONTRACT + LIBRARY
    if a in CONTRACT:
        return b in LIBRARY
    return False                                 # the library: only itself


def layering_violations(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} -> {d}" for m, deps in graph.items() for d in deps if not may_import(m, d))


def test_the_layering_rule_says_what_docs_architecture_says():
    assert may_import("exhil.run", "gateway.node") and may_import("gateway.node", "exhil_lib.clock")
    assert may_import("gateway.node", "dbc.codec") and may_import("dbc.codec", "exhil_lib.errors")
    assert not may_import("gateway.node", "exhil.run")            # a node never imports the shell
    assert not may_import("gateway.node", "plant_server.model")   # nor another node
    assert not may_import("exhil_lib.profile", "dbc.codec")       # the library imports only itself
    assert not may_import("exhil_lib.machine", "exhil.run")
    assert may_import("exhil_dev.uml", "exhil.run") and not may_import("exhil.cli", "exhil_dev.uml")
    assert layering_violations({"exhil_lib.a": {"gateway.b"}, "gateway.b": {"exhil_lib.a"}}) == [
        "exhil_lib.a -> gateway.b"]


def test_every_package_keeps_to_its_layer():
    graph = import_graph()
    assert any(m.startswith("exhil_lib.") for m in graph) and "exhil_lib.node_runtime" in graph["gateway.node"]
    assert "exhil_dev.uml" in graph and not any(m.startswith("exhil.uml") for m in graph)
    bad = layering_violations(graph)
    assert not bad, "imports across the layers' rule (docs/architecture.md):\n" + "\n".join(bad)


# libraries a layer may not use: the contract is bytes in, bytes out, as cantools is; which bus library
# carries its frames is the nodes' choice (exhil_lib/frames.py)
FORBIDDEN_LIBRARIES = {"dbc": {"can"}}


def library_violations(modules: dict[str, str]) -> list[str]:
    """modules: name -> source."""
    bad = []
    for m, source in modules.items():
        forbidden = FORBIDDEN_LIBRARIES.get(m.split(".")[0], set())
        bad += [f"{m} imports {t}" for t in sorted(imports_of(source)) if t.split(".")[0] in forbidden]
    return bad


def test_the_contract_imports_no_bus_library():
    assert library_violations({"dbc.x": "import cantools\ndef f():\n    import can.interfaces.virtual\n"}) == [
        "dbc.x imports can.interfaces.virtual"]
    assert library_violations({"gateway.x": "import can"}) == []
    bad = library_violations({m: f.read_text() for m, f in project_modules().items()})
    assert not bad, "the contract (dbc/) imports a bus library:\n" + "\n".join(bad)
