"""`exhil fmu export`: the built-in plant of a machine as an FMI 2.0 co-simulation FMU, with pythonfmu.

    export_fmu("bench", "b.fmu")          # a machine by name or path; the profile name bench -> its machine

The FMU holds excavator_slave.py (the slave class), the machine file (and the files it extends) as
resources/, and pythonfmu's export library, which runs the slave in the host's Python: the host needs a
Python 3 with this package installed (docs/fmu.md). fmpy's validation is run on what was written.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.resources import read_toml

SLAVE = Path(__file__).with_name("excavator_slave.py")


def machine_files(name_or_path: str) -> list[Path]:
    """The machine file and those it extends, top first."""
    from exhil_lib.machine import _machine_file
    try:
        path = _machine_file(name_or_path)
    except NotFound:
        from exhil_lib.profile import load_profile       # a profile's name: its machine
        try:
            path = _machine_file(load_profile(name_or_path).machine)
        except NotFound:
            raise NotFound(f"no machine or profile {name_or_path!r} (machines/, profiles/, or a path)") from None
    files = [path]
    while True:
        base = read_toml(files[-1]).get("extends")
        if not base:
            return files
        local = files[-1].parent / f"{base}.toml"
        files.append(local if local.is_file() else _machine_file(base))


def export_fmu(machine: str, out, *, validate: bool = True) -> tuple[Path, list[str]]:
    """Write the FMU; returns its path and fmpy's validation problems (none expected)."""
    from pythonfmu import FmuBuilder
    out = Path(out)
    if out.suffix != ".fmu":
        raise BadValue(f"--out {out}: an FMU file ends in .fmu")
    files = machine_files(machine)
    from exhil_lib.machine import load_machine
    load_machine(files[0])                       # a machine file that does not parse is said now
    with tempfile.TemporaryDirectory(prefix="exhil-export-") as tmp:
        tmp = Path(tmp)
        script = tmp / "excavator_slave.py"
        shutil.copy(SLAVE, script)
        shutil.copy(files[0], tmp / "machine.toml")
        project = [tmp / "machine.toml"]
        for f in files[1:]:
            shutil.copy(f, tmp / f.name)
            project.append(tmp / f.name)
        out.parent.mkdir(parents=True, exist_ok=True)
        built = Path(FmuBuilder.build_FMU(script, dest=out, project_files=project))
    if built.resolve() != out.resolve():
        shutil.move(str(built), out)
    problems = []
    if validate:
        from fmpy.validation import validate_fmu
        problems = validate_fmu(str(out))
    with zipfile.ZipFile(out) as zf:             # what it carries (for the report)
        zf.testzip()
    return out, problems
