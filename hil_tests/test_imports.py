"""The import graph of the project's packages, read from the source (ast: every import, also those inside
functions, which run as surely as the ones at the top; relative imports resolved against the importer's
package; `importlib.import_module(...)` and `__import__(...)` with a literal name): no import loops, and
the three layers (docs/architecture.md): the shell imports anything; a node imports the contract and the
library, never the shell nor another node; the contract imports the library; the library imports only
itself. The development tools (devtools/exhil_dev, a distribution of their own) may import anything, and
no runtime package imports them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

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


def imports_of(source: str, module: str = "", is_package: bool = False, filename: str = "<source>") -> set[str]:
    """Every module name one source file imports, absolute and dotted. `module`: the importer's name (its
    package resolves relative imports); is_package: it is an __init__.py."""
    package = module if is_package else module.rpartition(".")[0]
    targets = set()
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            targets.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _relative(package, node.level, node.module) if node.level else node.module
            targets.update(f"{base}.{a.name}" if base else a.name for a in node.names)
        elif isinstance(node, ast.Call):
            name = _dynamic_import(node, module, package)
            if name:
                targets.add(name)
    return targets


def _relative(package: str, level: int, name: str | None) -> str:
    """`from .name import x` (level dots) in `package`: the absolute module name, as Python resolves it
    ("<beyond the top level>" where it goes past the top-level package, an ImportError at run time)."""
    parts = package.split(".") if package else []
    if level - 1 >= len(parts):
        return "<beyond the top level>"
    base = ".".join(parts[:len(parts) - (level - 1)])
    return f"{base}.{name}" if name else base


def _dynamic_import(call: ast.Call, module: str, package: str) -> str | None:
    """The module an `importlib.import_module(...)` / `import_module(...)` / `__import__(...)` call with a
    literal name imports (a relative import_module resolved against its `package=`), else None."""
    f = call.func
    fname = f.id if isinstance(f, ast.Name) else (f.attr if isinstance(f, ast.Attribute) else None)
    if fname not in ("import_module", "__import__") or not call.args:
        return None
    arg = call.args[0]
    if not (isinstance(arg, ast.Constant) and isinstance(arg.value, str)):
        return None                            # a computed name: not known before it runs
    name = arg.value
    if fname == "import_module" and name.startswith("."):
        anchor = next((k.value for k in call.keywords if k.arg == "package"), call.args[1] if len(call.args) > 1 else None)
        if isinstance(anchor, ast.Constant) and isinstance(anchor.value, str):
            base = anchor.value
        elif isinstance(anchor, ast.Name) and anchor.id in ("__package__", "__name__"):
            base = package if anchor.id == "__package__" else module
        else:
            return None
        level = len(name) - len(name.lstrip("."))
        return _relative(base, level, name[level:] or None)
    return name


def graph_of(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """The import graph of modules given as name -> (source, is_package)."""
    def resolve(name: str) -> str | None:
        while name and name not in sources:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in sources}
    for m, (source, is_package) in sources.items():
        for t in imports_of(source, m, is_package, m):
            r = resolve(t)
            if r is not None and r != m:
                graph[m].add(r)
    return graph


def import_graph() -> dict[str, set[str]]:
    return graph_of({m: (f.read_text(), f.name == "__init__.py") for m, f in project_modules().items()})


def beyond_the_top_level(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """Relative imports that climb past their top-level package (Python refuses them when they run)."""
    bad = []
    for m, (source, is_package) in sources.items():
        package = m if is_package else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(source, m)):
            if isinstance(node, ast.ImportFrom) and node.level and \
                    _relative(package, node.level, node.module).startswith("<beyond"):
                bad.append(f"{m}: {ast.unparse(node)}: beyond the top-level package (an ImportError when it runs)")
    return bad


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


# synthetic modules: what each way of importing resolves to, and that the rules see it
_SYNTHETIC = {
    "exhil.running.run": ("", False), "exhil.tools": ("", True), "exhil.tools.x": ("", False),
    "gateway": ("", True), "gateway.node": ("", False), "gateway.supervisor": ("", False),
    "gateway.controllers": ("", True), "gateway.controllers.base": ("", False),
    "plant_server.model": ("", False), "exhil_lib.clock": ("", False), "dbc.codec": ("", False),
}


def _violations(name: str, source: str, is_package: bool = False) -> list[str]:
    return layering_violations(graph_of({**_SYNTHETIC, name: (source, is_package)}))


# Python refuses a relative import past its top-level package, so a relative import stays inside one;
# where the rules look inside a package (the laws), a relative import can break them
@pytest.mark.parametrize("name,is_package,source,bad", [
    # a law is pure math: the rest of the gateway, reached relatively, is against the rules
    ("gateway.controllers.law", False, "from ..node import GatewayNode", ["gateway.controllers.law -> gateway.node"]),
    ("gateway.controllers.law", False, "def f():\n    from .. import supervisor",
     ["gateway.controllers.law -> gateway.supervisor"]),
    ("gateway.controllers", True, "from ..supervisor import Supervisor", ["gateway.controllers -> gateway.supervisor"]),
    ("gateway.controllers.law", False, "from .base import Controller\nfrom . import base", []),
    ("gateway.node", False, "from . import supervisor\nfrom .controllers.base import Controller", []),
    ("exhil.tools.y", False, "from .. import run\nfrom . import x", []),              # the shell: anything
])
def test_a_relative_import_is_read_against_the_importer_s_package(name, is_package, source, bad):
    assert _violations(name, source, is_package) == bad


def test_a_relative_import_resolves_as_python_resolves_it():
    assert imports_of("from . import y", "gateway.sub.x") == {"gateway.sub.y"}
    assert imports_of("from .. import supervisor", "gateway.sub", is_package=True) == {"gateway.supervisor"}
    assert imports_of("from .. import y", "gateway.node") == {"<beyond the top level>.y"}    # ImportError
    assert beyond_the_top_level({"gateway.node": ("from ..exhil import run", False)}) == [
        "gateway.node: from ..exhil import run: beyond the top-level package (an ImportError when it runs)"]


@pytest.mark.parametrize("source,bad", [
    ("import importlib\nimportlib.import_module('exhil.running.run')", ["gateway.node -> exhil.running.run"]),
    ("from importlib import import_module\nm = import_module('plant_server.model')",
     ["gateway.node -> plant_server.model"]),
    ("run = __import__('exhil.running.run', fromlist=['main'])", ["gateway.node -> exhil.running.run"]),
    ("import builtins\nbuiltins.__import__('exhil.tools.x')", ["gateway.node -> exhil.tools.x"]),
    ("import importlib\nimportlib.import_module('.run', package='exhil.running')", ["gateway.node -> exhil.running.run"]),
    ("import importlib\nimportlib.import_module('.supervisor', package=__package__)", []),
    ("import importlib\nimportlib.import_module('exhil_lib.clock')", []),
    ("import importlib\nname = 'exhil.running.run'\nimportlib.import_module(name)", []),   # computed: not known
])
def test_an_import_through_importlib_with_a_literal_name_is_read(source, bad):
    assert _violations("gateway.node", source) == bad


def test_an_importlib_import_of_a_bus_library_in_the_contract_is_caught():
    assert library_violations({"dbc.x": "import importlib\nbus = importlib.import_module('can')"}) == ["dbc.x imports can"]


def test_the_new_ways_of_importing_close_a_loop_too():
    assert import_loops(graph_of({"a.x": ("from . import y", False), "a.y": ("__import__('a.x')", False)})) == [
        {"a.x", "a.y"}]


def test_no_relative_import_goes_beyond_its_top_level_package():
    bad = beyond_the_top_level({m: (f.read_text(), f.name == "__init__.py") for m, f in project_modules().items()})
    assert not bad, "\n".join(bad)


def test_no_import_loops():
    loops = import_loops(import_graph())
    assert not loops, f"import loops: {[sorted(loop) for loop in loops]}"


LAWS = "gateway.controllers"       # the control laws: pure math, they import each other and the library only


def may_import(importer: str, imported: str) -> bool:
    """The layering rule for one import, by top-level package (and the laws' own)."""
    if importer == LAWS or importer.startswith(LAWS + "."):
        return imported == LAWS or imported.startswith(LAWS + ".") or imported.split(".")[0] in LIBRARY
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
    assert may_import("exhil.running.run", "gateway.node") and may_import("gateway.node", "exhil_lib.clock")
    assert may_import("gateway.node", "dbc.codec") and may_import("dbc.codec", "exhil_lib.errors")
    assert not may_import("gateway.node", "exhil.running.run")            # a node never imports the shell
    assert not may_import("gateway.node", "plant_server.model")   # nor another node
    assert not may_import("exhil_lib.profile", "dbc.codec")       # the library imports only itself
    assert not may_import("exhil_lib.machine", "exhil.running.run")
    assert may_import("exhil_dev.uml", "exhil.running.run") and not may_import("exhil.cli", "exhil_dev.uml")
    assert may_import("gateway.controllers.pid", "gateway.controllers.base")
    assert may_import("gateway.controllers.pid", "exhil_lib.machine") and may_import("gateway.node", "gateway.controllers.pid")
    assert not may_import("gateway.controllers.pid", "gateway.node")   # a law is pure math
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
        bad += [f"{m} imports {t}" for t in sorted(imports_of(source, m)) if t.split(".")[0] in forbidden]
    return bad


def test_the_contract_imports_no_bus_library():
    assert library_violations({"dbc.x": "import cantools\ndef f():\n    import can.interfaces.virtual\n"}) == [
        "dbc.x imports can.interfaces.virtual"]
    assert library_violations({"gateway.x": "import can"}) == []
    bad = library_violations({m: f.read_text() for m, f in project_modules().items()})
    assert not bad, "the contract (dbc/) imports a bus library:\n" + "\n".join(bad)


MOST_MODULES_SIDE_BY_SIDE = 15    # issue 23: the shell's folders read as its capabilities, none a heap


def crowded_folders(top: Path, most: int = MOST_MODULES_SIDE_BY_SIDE) -> dict[str, int]:
    """Folders under `top` holding more than `most` modules side by side (`__init__.py` not counted)."""
    counts = {}
    for folder in [top, *(d for d in top.rglob("*") if d.is_dir() and d.name != "__pycache__")]:
        n = sum(1 for f in folder.glob("*.py") if f.name != "__init__.py")
        if n > most:
            counts[str(folder.relative_to(top.parent))] = n
    return counts


def test_no_folder_of_the_shell_holds_more_than_15_modules_side_by_side(tmp_path):
    heap = tmp_path / "shell" / "heap"
    heap.mkdir(parents=True)
    for i in range(MOST_MODULES_SIDE_BY_SIDE + 1):
        (heap / f"m{i}.py").write_text("")
    (heap / "__init__.py").write_text("")
    assert crowded_folders(tmp_path / "shell") == {"shell/heap": 16}          # the check finds a heap
    assert crowded_folders(tmp_path / "shell", most=16) == {}
    assert not crowded_folders(ROOT / "exhil"), crowded_folders(ROOT / "exhil")
