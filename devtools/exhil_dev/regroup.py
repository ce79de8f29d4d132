"""Group the shell's modules (exhil/) into capability folders (issue 23, item 5): `python -m exhil_dev.regroup`.

Re-runnable and idempotent: it moves (`git mv`) what is still at its old place, writes the new packages'
`__init__.py`, then rewrites every reference by pattern (never by line), so it can be run again on a newer
main where the moved files changed. Run it from the repository's top, on a clean tree; commit what it did.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

#: old module (under exhil.) -> new module (under exhil.)
MOVES = {
    # the command line: only parses and dispatches. Not cli/main.py: the package re-exports a function
    # `main`, and a submodule of the same name would shadow it (or be shadowed by it) on the package.
    "cli": "cli.commands",
    "cli_args": "cli.args",
    "cli_common": "cli.common",
    "canopen_cli": "cli.canopen",
    "node_commands": "cli.nodes",
    # running nodes
    "run": "running.run",
    "run_result": "running.run_result",
    "warm_up": "running.warm_up",
    "sim": "running.sim",
    "launch": "running.launch",
    "launch_warm": "running.launch_warm",
    "helper_process": "running.helper_process",
    "engine": "running.engine",
    "machine_paths": "running.machine_paths",
    "toml_writer": "running.toml_writer",
    # judging runs
    "judge": "judging.judge",
    "faults": "judging.faults",
    "faults_canopen": "judging.faults_canopen",
    "lifecycle": "judging.lifecycle",
    "replay": "judging.replay",
    "framelog": "judging.framelog",
    "framelog_writer": "judging.framelog_writer",
    "bus_recorder": "judging.bus_recorder",
    "soak": "judging.soak",
    # studies
    "tune": "studies.tune",
    "compare": "studies.compare",
    "compare_plots": "studies.compare_plots",
    "plant_accuracy": "studies.plant_accuracy",
    "plant_linearize": "studies.plant_linearize",
    "plant_study": "studies.plant_study",
    "plant_validation": "studies.plant_validation",
    # benchmarks: one name, not the hardware profile's ("bench")
    "bench": "benchmarks.loop",
    "bench_canopen": "benchmarks.canopen",
    "bench_estop": "benchmarks.estop",
    "bench_inbox": "benchmarks.inbox",
    "bench_udp_send": "benchmarks.udp_send",
    "profile_shares": "benchmarks.profile_shares",
    "telemetry.bench": "benchmarks.telemetry",
}

PACKAGES = {
    "cli": "The command line: parses and dispatches (`exhil ...`, `python -m exhil.cli ...`).",
    "running": "Running nodes: composition, the bus-free simulation, the launcher, the engine, results.",
    "judging": "Judging runs from their frames: the judge, the fault matrix, the lifecycle model, replay, recordings.",
    "studies": "Studies: tuning, the paper's comparison, the plant's linearisation, accuracy and validation.",
    "benchmarks": "Benchmarks (`exhil benchmark`, `python -m exhil.benchmarks.X`): figures printed, kept in the repo.",
}

CLI_INIT = '''"""The command line: parses and dispatches (`exhil ...`, `python -m exhil.cli ...`)."""


def main(argv=None) -> int:
    """`exhil`'s entry point; imports the whole CLI only when called (a node's forked child needs none of it)."""
    from exhil.cli.commands import main as commands_main
    return commands_main(argv)
'''

CLI_MAIN = '''"""`python -m exhil.cli ...`: the same as `exhil ...`."""

import sys

from exhil.cli import main

sys.exit(main())
'''

SUFFIXES = (".py", ".md", ".toml", ".json5", ".sh", ".cfg", ".txt", ".ini", ".yml", ".yaml", ".json")
EXTRA_FILES = ("hil_tests/run", ".ci/run")
SELF = "devtools/exhil_dev/regroup.py"
CLI_SUBMODULES = ("commands", "args", "common", "canopen", "nodes", "main", "__main__")


def git(*args: str) -> str:
    return subprocess.run(["git", *args], check=True, capture_output=True, text=True).stdout


def path_of(module: str) -> Path:
    return Path("exhil", *module.split(".")).with_suffix(".py")


def move_files() -> list[str]:
    done = []
    for pkg, doc in PACKAGES.items():
        Path("exhil", pkg).mkdir(exist_ok=True)
    for old, new in MOVES.items():
        src, dst = path_of(old), path_of(new)
        if old == "cli" and Path("exhil/cli/__init__.py").exists() and not src.exists():
            continue
        if src.is_file() and not dst.exists():
            git("mv", str(src), str(dst))
            done.append(f"{src} -> {dst}")
    for pkg, doc in PACKAGES.items():
        init = Path("exhil", pkg, "__init__.py")
        if not init.exists():
            init.write_text(CLI_INIT if pkg == "cli" else f'"""{doc}"""\n')
            git("add", str(init))
    main = Path("exhil/cli/__main__.py")
    if not main.exists():
        main.write_text(CLI_MAIN)
        git("add", str(main))
    for src, dst in FILE_MOVES.items():
        if Path(src).is_file() and not Path(dst).exists():
            git("mv", src, dst)
            done.append(f"{src} -> {dst}")
    return done


def _ordered() -> list[tuple[str, str]]:
    return sorted(MOVES.items(), key=lambda kv: -len(kv[0]))          # telemetry.bench before bench


def rewrite(text: str) -> str:
    # `from exhil import X` -> `from exhil.PKG import LEAF [as X]`
    def from_exhil(m: re.Match) -> str:
        name, alias = m.group(1), m.group(2)
        if name not in MOVES or "." in name:
            return m.group(0)
        pkg, leaf = MOVES[name].rsplit(".", 1)
        if name == "cli":                  # the package stays exhil.cli; what `cli.X` named is in commands
            return f"import exhil.cli.commands{alias or ' as cli'}"
        if alias:
            return f"from exhil.{pkg} import {leaf}{alias}"
        return f"from exhil.{pkg} import {leaf}" + (f" as {name}" if leaf != name else "")
    text = re.sub(r"\bfrom exhil import (\w+)( as \w+)?(?![\w,])", from_exhil, text)

    # the CLI package: `exhil.cli` stays the package (main, python -m); what else came from cli.py is now
    # exhil.cli.commands
    text = re.sub(r"\bfrom exhil\.cli import (?!main(?: as \w+)?[ \t]*(?:#.*)?$)", "from exhil.cli.commands import ",
                  text, flags=re.M)
    text = re.sub(r"(?<![\w.])exhil\.cli as\b", "exhil.cli.commands as", text)       # import [x, ]exhil.cli as c
    text = re.sub(r"(?<![\w.])exhil\.cli\.(?!(?:%s)\b)(?=[A-Za-z_])" % "|".join(CLI_SUBMODULES),
                  "exhil.cli.commands.", text)

    for old, new in _ordered():
        if old == "cli":
            continue
        # dotted names: imports, importlib strings, entry points, -m, mock targets
        text = re.sub(r"(?<![\w.])exhil\.%s(?!\w)" % re.escape(old), f"exhil.{new}", text)
    for old, new in _ordered():
        # module paths in docs and code: exhil/X.py, and ROOT / "exhil" / "X.py"
        text = re.sub(r"(?<![\w.])exhil/%s\.py\b" % re.escape(old.replace(".", "/")),
                      f"exhil/{new.replace('.', '/')}.py", text)
        parts = old.split(".")
        new_parts = new.split(".")
        old_join = r'"exhil"\s*/\s*' + r'\s*/\s*'.join(f'"{p}' + ('.py"' if i == len(parts) - 1 else '"')
                                                       for i, p in enumerate(parts))
        new_join = '"exhil" / ' + " / ".join(f'"{p}' + ('.py"' if i == len(new_parts) - 1 else '"')
                                             for i, p in enumerate(new_parts))
        text = re.sub(old_join, new_join, text)

    # the subcommand: `exhil bench` -> `exhil benchmark` (one meaning per word; "bench" is the profile)
    text = re.sub(r"\b(exhil(?:\.cli)? )bench\b(?!mark)", r"\1benchmark", text)
    text = re.sub(r'("-m", "exhil\.cli", )"bench"', r'\1"benchmark"', text)          # argv in tests
    text = re.sub(r'\(\["bench", "--', '(["benchmark", "--', text)                      # test_cli_errors' table
    return text


#: exact edits in one file each (idempotent: the old text is gone once done)
FIXUPS = {
    "exhil/cli/commands.py": [
        ("def cmd_bench(args) -> int:\n    from exhil.benchmarks.loop import main as bench_main\n    return bench_main(args)",
         "def cmd_benchmark(args) -> int:\n    from exhil.benchmarks.loop import main as benchmark_main\n"
         "    return benchmark_main(args)"),
        ('sub.add_parser("bench", help=', 'sub.add_parser("benchmark", help='),
        ("be.set_defaults(func=cmd_bench)", "be.set_defaults(func=cmd_benchmark)"),
        ("    exhil benchmark      compute time", "    exhil benchmark  compute time"),
    ],
    "exhil/campaign/version.py": [
        ('''    ("exhil.running.run", ("START_DELAY", "RunConfig", "resolve_profile", "build_cycle", "gain_set", "resolve_gains",
                   "build_control", "cycle_table")),''',
         '''    ("exhil.running.run", ("START_DELAY", "RunConfig", "resolve_profile", "build_cycle", "gain_set",
                           "resolve_gains", "build_control", "cycle_table")),'''),
    ],
}

FIXUPS["hil_tests/test_imports.py"] = [
    ("importlib.import_module('.run', package='exhil')", "importlib.import_module('.run', package='exhil.running')"),
]

FIXUPS["docs/telemetry.md"] = [
    ("`monitor.py`, `record.py`, `report.py`, `bench.py` (what it costs), `router.py` (a router without\nzenohd).",
     "`monitor.py`, `record.py`, `report.py`, `router.py` (a router without zenohd); what it costs:\n"
     "`exhil/benchmarks/telemetry.py`."),
]

FIXUPS["hil_tests/test_uml_runner.py"] = [       # an earlier regroup.py got `from exhil import cli` wrong
    ("from exhil.cli.commands import commands as cli", "import exhil.cli.commands as cli"),
]

#: other files moved with the names (tests named for what they test)
FILE_MOVES = {"hil_tests/test_bench.py": "hil_tests/test_benchmarks.py"}


def rewrite_pyproject(text: str) -> str:
    new = [f'"exhil.{p}"' for p in PACKAGES if f'"exhil.{p}"' not in text]
    if new:
        text = text.replace('"exhil", "exhil.telemetry"', '"exhil", ' + ", ".join(new) + ', "exhil.telemetry"', 1)
    return text


def files() -> list[Path]:
    out = []
    for name in git("ls-files").splitlines():
        if name == SELF:
            continue
        p = Path(name)
        if (p.suffix in SUFFIXES or name in EXTRA_FILES) and p.is_file():
            out.append(p)
    return out


def main() -> int:
    if not Path("exhil").is_dir() or not Path(".git").exists():
        print("run from the repository's top (exhil/ and .git here)", file=sys.stderr)
        return 2
    moved = move_files()
    changed = []
    for p in files():
        try:
            old = p.read_text()
        except UnicodeDecodeError:
            continue
        new = rewrite(old)
        if p.name == "pyproject.toml":
            new = rewrite_pyproject(new)
        for before, after in FIXUPS.get(str(p), []):
            new = new.replace(before, after)
        if new != old:
            p.write_text(new)
            changed.append(str(p))
    print(f"moved {len(moved)} modules, rewrote {len(changed)} files")
    for line in moved + changed:
        print("  " + line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
