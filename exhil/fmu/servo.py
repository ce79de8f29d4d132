"""The servo FMU of docs/fmu.md's worked example and of the tests: a valve-cylinder servo (not the
built-in model; servo_model.h) as an FMI 2.0 co-simulation FMU (servo.c) or an FMI 3.0 one (servo3.c),
the same model code in both, compiled with this machine's C compiler against the FMI headers fmpy
ships, with its modelDescription.xml, zipped as an FMU. No downloaded binary.

    python -m exhil.fmu.servo --out servo.fmu [--profile servo.toml] [--fmi 3]    # the FMU, a profile for it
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

HERE = Path(__file__).parent
SOURCES = {2: HERE / "servo.c", 3: HERE / "servo3.c"}
MODEL_HEADER = HERE / "servo_model.h"
MODEL_IDENTIFIERS = {2: "servo", 3: "servo3"}
GUID = "{8c4e810f-3df3-4a00-8276-176fa3c5c1f1}"            # servo.c's
TOKEN = "{5e0c7b8a-2f7d-4c4b-9b0e-3a1f6c2d9e41}"           # servo3.c's instantiationToken
MODEL_IDENTIFIER = MODEL_IDENTIFIERS[2]
#: servo3.c's value references beyond the Float64 variables (unique across types in FMI 3.0)
VR3_FAIL_MODE, VR3_TIME = 33, 34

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
    for u in units:
        lines.append(f'    <Unit name="{u}"><BaseUnit {_BASE_UNITS[u]}/></Unit>')
    lines += ['  </UnitDefinitions>', '  <ModelVariables>']
    for name, vr, causality, variability, unit, start, description in vars_:
        attrs = f'name="{name}" valueReference="{vr}" causality="{causality}" variability="{variability}"'
        if causality == "parameter":
            attrs += ' initial="exact"'
        real = f'unit="{unit}"' + (f' start="{start!r}"' if start is not None else "")
        lines.append(f'    <ScalarVariable {attrs} description={quoteattr(description)}><Real {real}/></ScalarVariable>')
    lines.append('    <ScalarVariable name="fail_mode" valueReference="0" causality="parameter" variability="fixed" '
                 f'initial="exact" description="{_FAIL_MODES}"><Integer start="0"/></ScalarVariable>')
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


_FAIL_MODES = ("fault injection (tests): 0 none, 1 error, 2 discard, 3 fatal, 4 NaN, 5 segfault, "
               "6 initialisation fails, 7 infinite")
_FAIL_MODES_3 = _FAIL_MODES + ", 8 returns early, 9 asks to terminate, 10 asks for event handling"
_BASE_UNITS = {"m": 'm="1"', "mm": 'm="1" factor="0.001"', "m/s": 'm="1" s="-1"', "N": 'kg="1" m="1" s="-2"',
               "s": 's="1"', "1": ''}


def model_description_3(position_unit: str = "m", *, might_return_early: bool = True) -> str:
    """servo3.c's modelDescription.xml (FMI 3.0): the same variables as FMI 2.0's, typed Float64, the
    positions by a declared type whose unit is the position unit; fail_mode an Int32; a time variable."""
    vars_ = _variables(position_unit)
    units = sorted({v[4] for v in vars_})
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<fmiModelDescription fmiVersion="3.0" modelName="servo" instantiationToken="{TOKEN}" '
             'description="Valve-cylinder servo (excavator-hil test plant)" generationTool="excavator-hil" '
             'variableNamingConvention="flat">',
             f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIERS[3]}" canHandleVariableCommunicationStepSize="true" '
             f'mightReturnEarlyFromDoStep="{str(might_return_early).lower()}" hasEventMode="false"/>',
             '  <UnitDefinitions>']
    for u in units:
        lines.append(f'    <Unit name="{u}"><BaseUnit {_BASE_UNITS[u]}/></Unit>')
    lines += ['  </UnitDefinitions>', '  <TypeDefinitions>',
              f'    <Float64Type name="Position" quantity="Length" unit="{position_unit}"/>', '  </TypeDefinitions>',
              '  <LogCategories>']
    lines += [f'    <Category name="logStatus{k}"/>' for k in ("Warning", "Discard", "Error", "Fatal")]
    lines += ['  </LogCategories>', '  <ModelVariables>',
              f'    <Float64 name="time" valueReference="{VR3_TIME}" causality="independent" variability="continuous" '
              'description="simulation time" unit="s"/>']
    for name, vr, causality, variability, unit, start, description in vars_:
        attrs = f'name="{name}" valueReference="{vr}" causality="{causality}" variability="{variability}"'
        attrs += f' description={quoteattr(description)}'
        if unit == position_unit and name.startswith(("y_", "y0_")):
            attrs += ' declaredType="Position"'          # its unit from the type
        else:
            attrs += f' unit="{unit}"'
        if start is not None:
            attrs += f' start="{start!r}"'
        lines.append(f'    <Float64 {attrs}/>')
    lines.append(f'    <Int32 name="fail_mode" valueReference="{VR3_FAIL_MODE}" causality="parameter" variability="fixed" '
                 f'description="{_FAIL_MODES_3}" start="0"/>')
    lines += ['  </ModelVariables>', '  <ModelStructure>']
    outputs = [vr for _, vr, causality, *_ in vars_ if causality == "output"]
    lines += [f'    <Output valueReference="{vr}"/>' for vr in outputs]
    lines += [f'    <InitialUnknown valueReference="{vr}"/>' for vr in outputs]
    lines += ['  </ModelStructure>', '</fmiModelDescription>', '']
    return "\n".join(lines)


def compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BadValue("no C compiler (cc or gcc) on this machine: the servo FMU is built from its C source "
                       "(e.g. apt-get install gcc)")
    return cc


def build_servo_fmu(out, *, fmi_version: int = 2, position_unit: str = "m", defines: tuple = (), binary: bool = True,
                    might_return_early: bool = True) -> Path:
    """Compile the servo into `out` (a .fmu): fmi_version 2 (servo.c) or 3 (servo3.c). position_unit "mm":
    its positions in mm; defines: extra -D flags (FAIL_INSTANTIATE); binary False: an FMU without the
    platform's binary; might_return_early (FMI 3.0): what its modelDescription says of early returns."""
    import fmpy
    if fmi_version not in SOURCES:
        raise BadValue(f"the servo FMU is built for FMI 2 or 3, not {fmi_version}")
    out = Path(out)
    headers = Path(fmpy.__file__).parent / "c-code"
    source = SOURCES[fmi_version]
    with tempfile.TemporaryDirectory(prefix="exhil-servo-") as tmp:
        tmp = Path(tmp)
        md = (model_description(position_unit) if fmi_version == 2 else
              model_description_3(position_unit, might_return_early=might_return_early))
        (tmp / "modelDescription.xml").write_text(md)
        (tmp / "sources").mkdir()
        shutil.copy(source, tmp / "sources" / source.name)
        shutil.copy(MODEL_HEADER, tmp / "sources" / MODEL_HEADER.name)
        if binary:
            # FMI 2.0 names the platform folder linux64, FMI 3.0 by its tuple, x86_64-linux
            bindir = tmp / "binaries" / (fmpy.platform if fmi_version == 2 else fmpy.platform_tuple)
            bindir.mkdir(parents=True)
            flags = [f"-D{d}" for d in defines] + (["-DPOSITION_MM"] if position_unit == "mm" else [])
            cmd = [compiler(), "-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Werror", *flags,
                   f"-I{headers}", f"-I{HERE}", str(source),
                   "-o", str(bindir / f"{MODEL_IDENTIFIERS[fmi_version]}{fmpy.sharedLibraryExtension}"), "-lm"]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"compiling {source.name} failed: {' '.join(cmd)}\n{r.stderr}")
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
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    p.add_argument("--profile", help="also write a profile for it here (its fmu path relative to it)")
    a = p.parse_args(argv)
    out = build_servo_fmu(a.out, fmi_version=a.fmi)
    print(f"wrote {out}")
    if a.profile:
        prof = Path(a.profile)
        prof.write_text(servo_profile(os.path.relpath(out.resolve(), prof.resolve().parent), name=out.stem))
        print(f"wrote {prof}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
