"""The servo FMU of docs/fmu.md's worked example and of the tests: `servo.c` (a valve-cylinder servo,
FMI 2.0 co-simulation, not the built-in model) compiled with this machine's C compiler against the
FMI headers fmpy ships, with its modelDescription.xml, zipped as an FMU. No downloaded binary.

    python -m exhil.fmu.servo --out servo.fmu [--profile servo.toml]    # the FMU, and a profile for it
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS

SOURCE = Path(__file__).with_name("servo.c")
MODEL_IDENTIFIER = "servo"
GUID = "{8c4e810f-3df3-4a00-8276-176fa3c5c1f1}"

# (name, value reference, causality, variability, unit, start, description); the layout of servo.c
def _variables(position_unit: str) -> list[tuple]:
    scale = 1000.0 if position_unit == "mm" else 1.0
    kext, kret = (0.16, 0.25, 0.24), (0.14, 0.21, 0.20)
    stall, stroke = (75000.0, 50000.0, 45000.0), (0.59, 0.67, 0.62)
    v = []
    for i, j in enumerate(JOINTS):
        v.append((f"u_{j}", i, "input", "continuous", "1", 0.0, f"{j} valve command, -1..1 (+1 extends)"))
    for i, j in enumerate(JOINTS):
        v.append((f"F_{j}", 3 + i, "input", "continuous", "N", 0.0, f"{j} rod load, N (+ opposes extension)"))
    for i, j in enumerate(JOINTS):
        v.append((f"y_{j}", 6 + i, "output", "continuous", position_unit, None, f"{j} cylinder position (0 = retracted)"))
    for i, j in enumerate(JOINTS):
        v.append((f"v_{j}", 9 + i, "output", "continuous", "m/s", None, f"{j} cylinder velocity"))
    for i, j in enumerate(JOINTS):
        v.append((f"x_{j}", 12 + i, "output", "continuous", "1", None, f"{j} spool position, -1..1"))
    for i, j in enumerate(JOINTS):
        v.append((f"Kv_ext_{j}", 15 + i, "parameter", "fixed", "m/s", kext[i], f"{j}: velocity at full command, extending"))
    for i, j in enumerate(JOINTS):
        v.append((f"Kv_ret_{j}", 18 + i, "parameter", "fixed", "m/s", kret[i], f"{j}: velocity at full command, retracting"))
    for i, j in enumerate(JOINTS):
        v.append((f"F_stall_{j}", 21 + i, "parameter", "fixed", "N", stall[i], f"{j}: load that stalls the cylinder"))
    v.append(("tau_valve", 24, "parameter", "fixed", "s", 0.004, "spool time constant"))
    v.append(("tau_cyl", 25, "parameter", "fixed", "s", 0.006, "velocity time constant"))
    for i, j in enumerate(JOINTS):
        v.append((f"stroke_{j}", 26 + i, "parameter", "fixed", "m", stroke[i], f"{j} stroke"))
    for i, j in enumerate(JOINTS):
        v.append((f"y0_{j}", 29 + i, "parameter", "fixed", position_unit, 0.5 * stroke[i] * scale, f"{j} start position"))
    v.append(("fail_time", 32, "parameter", "fixed", "s", 1e30, "fault injection (tests): from this time on"))
    return v


def model_description(position_unit: str = "m") -> str:
    vars_ = _variables(position_unit)
    units = sorted({v[4] for v in vars_})
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<fmiModelDescription fmiVersion="2.0" modelName="servo" guid="{GUID}" '
             'description="Valve-cylinder servo (excavator-hil test plant)" generationTool="excavator-hil" '
             'variableNamingConvention="flat" numberOfEventIndicators="0">',
             f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true" '
             'canNotUseMemoryManagementFunctions="true"/>',
             '  <UnitDefinitions>']
    base = {"m": 'm="1"', "mm": 'm="1" factor="0.001"', "m/s": 'm="1" s="-1"', "N": 'kg="1" m="1" s="-2"',
            "s": 's="1"', "1": ''}
    for u in units:
        lines.append(f'    <Unit name="{u}"><BaseUnit {base[u]}/></Unit>')
    lines += ['  </UnitDefinitions>', '  <ModelVariables>']
    for name, vr, causality, variability, unit, start, description in vars_:
        attrs = f'name="{name}" valueReference="{vr}" causality="{causality}" variability="{variability}"'
        if causality == "parameter":
            attrs += ' initial="exact"'
        real = f'unit="{unit}"' + (f' start="{start!r}"' if start is not None else "")
        lines.append(f'    <ScalarVariable {attrs} description={quoteattr(description)}><Real {real}/></ScalarVariable>')
    lines.append('    <ScalarVariable name="fail_mode" valueReference="0" causality="parameter" variability="fixed" '
                 'initial="exact" description="fault injection (tests): 0 none, 1 error, 2 discard, 3 fatal, '
                 '4 NaN, 5 segfault, 6 initialisation fails, 7 infinite"><Integer start="0"/></ScalarVariable>')
    lines += ['  </ModelVariables>', '  <ModelStructure>', '    <Outputs>']
    for k, (_, _, causality, *_rest) in enumerate(vars_):
        if causality == "output":
            lines.append(f'      <Unknown index="{k + 1}"/>')
    lines += ['    </Outputs>', '    <InitialUnknowns>']
    for k, (_, _, causality, *_rest) in enumerate(vars_):
        if causality == "output":
            lines.append(f'      <Unknown index="{k + 1}"/>')
    lines += ['    </InitialUnknowns>', '  </ModelStructure>', '</fmiModelDescription>', '']
    return "\n".join(lines)


def compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BadValue("no C compiler (cc or gcc) on this machine: the servo FMU is built from its C source "
                       "(e.g. apt-get install gcc)")
    return cc


def build_servo_fmu(out, *, position_unit: str = "m", defines: tuple = (), binary: bool = True) -> Path:
    """Compile servo.c into `out` (a .fmu). position_unit "mm": its positions in mm; defines: extra
    -D flags (FAIL_INSTANTIATE); binary False: an FMU without the platform's binary."""
    import fmpy
    out = Path(out)
    headers = Path(fmpy.__file__).parent / "c-code"
    with tempfile.TemporaryDirectory(prefix="exhil-servo-") as tmp:
        tmp = Path(tmp)
        (tmp / "modelDescription.xml").write_text(model_description(position_unit))
        (tmp / "sources").mkdir()
        shutil.copy(SOURCE, tmp / "sources" / "servo.c")
        if binary:
            bindir = tmp / "binaries" / fmpy.platform
            bindir.mkdir(parents=True)
            flags = [f"-D{d}" for d in defines] + (["-DPOSITION_MM"] if position_unit == "mm" else [])
            cmd = [compiler(), "-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Werror", *flags,
                   f"-I{headers}", str(SOURCE), "-o", str(bindir / f"{MODEL_IDENTIFIER}.so"), "-lm"]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"compiling servo.c failed: {' '.join(cmd)}\n{r.stderr}")
        out.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
            for f in sorted(tmp.rglob("*")):
                if f.is_file():
                    zf.write(f, f.relative_to(tmp).as_posix())
    return out


def servo_profile(fmu_path: str, *, name: str = "servo", extends: str = "bench", loads: bool = True,
                  position_scale: float | None = None, extra: str = "") -> str:
    """A profile whose plant is the servo FMU (the mapping docs/fmu.md explains)."""
    lines = [f'extends = "{extends}"', f'name = "{name}"',
             'description = "The bench with the valve-cylinder servo FMU as the plant (docs/fmu.md)"', "",
             "[plant]", f"fmu = {json.dumps(fmu_path)}", "", "[plant.inputs]"]
    lines += [f'"{j}.spool" = "u_{j}"' for j in JOINTS]
    if loads:
        lines += [f'"{j}.load" = "F_{j}"' for j in JOINTS]
    lines += ["", "[plant.outputs]"]
    lines += [f'"{j}.position" = "y_{j}"' for j in JOINTS]
    lines += [f'"{j}.velocity" = "v_{j}"' for j in JOINTS]
    lines += [f'"{j}.spool_position" = "x_{j}"' for j in JOINTS]
    lines += ["", "[plant.start]"]
    lines += [f'"{j}.position" = "y0_{j}"' for j in JOINTS]
    if position_scale is not None:
        lines += ["", "[plant.scale]"]
        lines += [f'"{j}.position" = {position_scale!r}' for j in JOINTS]
    return "\n".join(lines) + "\n" + extra


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m exhil.fmu.servo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="servo.fmu")
    p.add_argument("--profile", help="also write a profile for it here (its fmu path relative to it)")
    a = p.parse_args(argv)
    out = build_servo_fmu(a.out)
    print(f"wrote {out}")
    if a.profile:
        prof = Path(a.profile)
        prof.write_text(servo_profile(os.path.relpath(out.resolve(), prof.resolve().parent)))
        print(f"wrote {prof}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
