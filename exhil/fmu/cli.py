"""`exhil fmu`: what the user sees of an FMU (docs/fmu.md).

    exhil fmu info FILE.fmu                       FMI version, interfaces, platforms, variables, a profile skeleton
    exhil fmu check --profile P [--scenario s1]   the mapping against the FMU, an open-loop step of each valve, the cost
    exhil fmu export --machine bench --out b.fmu  the built-in plant as an FMI 2.0 co-simulation FMU
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS
from exhil_lib.plant_spec import INPUT_ROLES, OUTPUT_ROLES, START_ROLES

# words a variable's name is split into that suggest a role (exhil fmu info's skeleton)
_HINTS = {
    "spool": ({"u", "spool", "cmd", "command", "valve", "uv", "i"}, "input"),
    "load": ({"f", "load", "force", "fext", "fl"}, "input"),
    "position": ({"y", "pos", "position", "s", "xp", "stroke"}, "output"),
    "velocity": ({"v", "vel", "velocity", "speed", "ydot", "dy"}, "output"),
    "spool_position": ({"x", "xv", "spool", "xs"}, "output"),
    "cap_pressure": ({"pa", "p1", "pcap", "cap"}, "output"),
    "rod_pressure": ({"pb", "p2", "prod", "rod"}, "output"),
    "joint_angle": ({"theta", "angle", "q", "phi"}, "output"),
    "start": ({"y0", "ystart", "pos0", "y_start", "start", "init", "yinit", "s0"}, "parameter"),
}
_SCALAR_HINTS = {"supply_pressure": {"ps", "psupply", "supply", "pp"}, "pump_flow": {"qp", "qpump", "pump"},
                 "relief_flow": {"qr", "qrelief", "relief"}}


def _words(name: str) -> list[str]:
    return [w for w in re.split(r"[^a-z0-9]+", name.lower()) if w]


def likely_mapping(md) -> dict:
    """{table: {role: variable}} guessed from the variables' names and causalities."""
    out = {"inputs": {}, "outputs": {}, "start": {}}
    used: set = set()
    for j in JOINTS:
        for kind, (hints, causality) in _HINTS.items():
            for v in md.modelVariables:
                if (v.causality != causality or v.name in used or v.type not in ("Real", "Float64")
                        or getattr(v, "dimensions", None)):
                    continue
                w = _words(v.name)
                if j in w and any(h in w for h in hints):
                    table = {"input": "inputs", "output": "outputs", "parameter": "start"}[causality]
                    role = f"{j}.position" if kind == "start" else f"{j}.{kind}"
                    if role not in out[table]:
                        out[table][role] = v.name
                        used.add(v.name)
                        break
    for role, hints in _SCALAR_HINTS.items():
        for v in md.modelVariables:
            if (v.causality == "output" and v.name not in used and v.type in ("Real", "Float64")
                    and not getattr(v, "dimensions", None) and any(h in _words(v.name) for h in hints)):
                out["outputs"][role] = v.name
                used.add(v.name)
                break
    return out


def _toml(s: str) -> str:
    return json.dumps(s)


def skeleton(path: Path, md) -> str:
    guess = likely_mapping(md)
    lines = ['extends = "bench"', f'name = {_toml(path.stem)}', "", "[plant]", f"fmu = {_toml(path.name)}"
             "            # relative to this profile file"]
    for table, roles in (("inputs", INPUT_ROLES), ("outputs", OUTPUT_ROLES), ("start", START_ROLES)):
        lines += ["", f"[plant.{table}]"]
        for role in roles:
            v = guess[table].get(role)
            required = (table == "inputs" and role.endswith(".spool")) or (table == "outputs" and role.endswith(".position"))
            if v is not None:
                lines.append(f'"{role}" = {_toml(v)}')
            elif required:
                lines.append(f'"{role}" = "?"            # required: no variable found, name it')
    lines += ["", "[plant.parameters]          # any other FMU parameter, by name"]
    return "\n".join(lines) + "\n"


def unit_definitions(md) -> list[str]:
    """Each unit the FMU defines, as its SI base units and factor: "mm = 0.001 m", "N = kg m s^-2"."""
    out = []
    for u in md.unitDefinitions:
        b = u.baseUnit
        if b is None:
            out.append(f"{u.name} (no base unit)")
            continue
        exps = [(k, getattr(b, k)) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad") if getattr(b, k)]
        base = " ".join(k if e == 1 else f"{k}^{e}" for k, e in exps) or "1"
        factor = "" if b.factor == 1.0 else f"{b.factor:g} "
        offset = f" + {b.offset:g}" if b.offset else ""
        out.append(f"{u.name} = {factor}{base}{offset}")
    return out


def cmd_info(args) -> int:
    from plant_server.fmu_description import describe_fmu, fmu_platforms, variable_unit
    import fmpy
    path = Path(args.fmu)
    md = describe_fmu(path, platform=False)
    platforms = fmu_platforms(path, md)
    here = fmpy.platform if md.fmiVersion == "2.0" else fmpy.platform_tuple
    print(f"FMU {path.name}: FMI {md.fmiVersion}, model {md.modelName!r}"
          + (f" ({md.description})" if md.description else ""))
    interfaces = (f"co-simulation {'yes' if md.coSimulation else 'no'}, model exchange "
                  f"{'yes' if md.modelExchange else 'no'}")
    if md.fmiVersion != "2.0":
        interfaces += f", scheduled execution {'yes' if md.scheduledExecution else 'no'}"
    print(f"interfaces: {interfaces}; generated by {md.generationTool or '?'}")
    if md.coSimulation is not None and md.fmiVersion != "2.0":
        cs = md.coSimulation
        print(f"co-simulation: variable step sizes {'yes' if cs.canHandleVariableCommunicationStepSize else 'no'}, "
              f"early return {'may' if cs.mightReturnEarlyFromDoStep else 'no'}, event mode "
              f"{'has (not used by the bench)' if cs.hasEventMode else 'no'}")
    print(f"platforms: {', '.join(platforms) or 'none'} (this machine: {here}"
          f"{'' if here in platforms else ', NOT among them'})")
    units = unit_definitions(md)
    if units:
        print(f"units: {'; '.join(units)}")
    print()
    print(f"{'variable':<22}{'causality':<13}{'variability':<13}{'type':<9}{'unit':<8}start")
    for v in md.modelVariables:
        kind = v.type + ("[]" if getattr(v, "dimensions", None) else "")
        print(f"{v.name:<22}{v.causality or '':<13}{v.variability or '':<13}{kind:<9}"
              f"{variable_unit(v) or '-':<8}{v.start if v.start is not None else ''}")
    print()
    print("# a profile for it, the likely mapping filled in (check it: exhil fmu check --profile FILE):")
    print(skeleton(path, md), end="")
    return 0


def _open_loop(model, start, period: float, joint: int, command: float, seconds: float = 0.2) -> np.ndarray:
    model.reset(start)
    u = np.zeros(3)
    u[joint] = command
    for _ in range(int(round(seconds / period))):
        state = model.step(period, u, np.zeros(3))
    return state.positions - np.asarray(start)


def cmd_check(args) -> int:
    from exhil.fmu.cost import replay_commands, step_costs
    from exhil.running.run import RunConfig, build_cycle, resolve_profile
    from exhil_lib.machine import load_machine
    from exhil_lib.scenario import load_scenario
    from fmpy.validation import validate_fmu
    from plant_server.fmu_description import variable_unit
    from plant_server.plant_factory import make_plant_model
    profile = resolve_profile(RunConfig(profile=args.profile))
    spec = profile.plant
    if spec is None:
        raise BadValue(f"profile {profile.name}: no [plant] FMU (its plant is the built-in model of {profile.machine})")
    machine = load_machine(profile.machine)
    scenario = load_scenario(args.scenario)
    period = profile.timing.period

    def make():
        return make_plant_model(profile, machine, scenario.get("plant"))

    model = make()                          # the mapping, the units, instantiation: each mistake one line
    ok = True
    try:
        print(f"FMU {spec.name} (FMI {model.md.fmiVersion}) as the plant of profile {profile.name} ({spec.fmu})")
        problems = validate_fmu(str(spec.fmu))
        for p in problems:
            print(f"  fmpy validation: {' '.join(str(p).split())}")
        if not problems:
            print("  fmpy validation: no problem")
        by_name = {v.name: v for v in model.md.modelVariables}
        for table, roles in (("inputs", INPUT_ROLES), ("outputs", {r: u for r, (u, _, _) in OUTPUT_ROLES.items()}),
                             ("start", START_ROLES)):
            for role, vname in getattr(spec, table).items():
                unit = variable_unit(by_name[vname])
                note = (f"{unit}" + (f" x {spec.scale[role]:g}" if role in spec.scale else "") if unit is not None
                        else f"no unit declared: taken as {roles[role]}")
                print(f"  {table[:-1] if table != 'start' else 'start'} {role:<22} <- {vname} ({note})")
        missing = [r for r in OUTPUT_ROLES if r not in spec.outputs]
        if missing:
            print(f"  not given by the model (NaN in telemetry and reports): {', '.join(missing)}")
        start = build_cycle(scenario, machine).cylinder_reference(0.0).position
        state = model.reset(start)
        off = state.positions - start
        print(f"  initialised at the start of {args.scenario}: positions {np.round(state.positions * 1e3, 3).tolist()} mm"
              + ("" if np.all(np.abs(off) < 1e-6) else
                 f" (the scenario starts at {np.round(start * 1e3, 3).tolist()} mm: map [plant.start])"))
        for i, j in enumerate(JOINTS):
            d_up = _open_loop(model, start, period, i, +0.2)
            d_down = _open_loop(model, start, period, i, -0.2)
            others = max(abs(d_up[k]) for k in range(3) if k != i)
            good = d_up[i] > 1e-5 and d_down[i] < -1e-5
            ok = ok and good
            print(f"  open loop {j}: +0.2 for 0.2 s moves it {d_up[i] * 1e3:+.2f} mm, -0.2 {d_down[i] * 1e3:+.2f} mm "
                  f"(the others at most {others * 1e3:.3f} mm)"
                  + ("" if good else ": WRONG, +1 must extend (a valve wired the other way: the profile's [valves] "
                                     "sign; or the mapping)"))
    finally:
        model.close()
    cmd, loads = replay_commands(args.steps)
    c = step_costs(make, cmd, loads, period, start)
    s, d, calls = c["step_us"], c["dostep_us"], c["calls"]
    print(f"  one step ({period * 1e3:g} ms): p50 {s['p50']:.1f} us, p99 {s['p99']:.1f} us; its {calls['dostep']} alone "
          f"p50 {d['p50']:.1f} us, p99 {d['p99']:.1f} us; the adapter adds {c['overhead_us']:.1f} us, "
          f"{c['set_get_us']['p50']:.1f} of them the FMU's own {calls['set']} and {calls['get']} ({args.steps} steps)")
    if s["p99"] > period * 1e6:
        print("  its p99 step is over the period: it cannot keep up with real time here")
    print("check: " + ("passed" if ok else "FAILED"))
    return 0 if ok else 1


def cmd_export(args) -> int:
    from exhil.fmu.export import export_fmu
    out, problems = export_fmu(args.machine, args.out)
    print(f"wrote {out}: the built-in plant of {args.machine} as an FMI 2.0 co-simulation FMU (pythonfmu; it runs "
          f"in a host Python with excavator-hil installed)")
    print("fmpy validation: " + ("no problem" if not problems else "; ".join(problems)))
    return 0 if not problems else 1


def cmd_probe(args) -> int:
    """Load, initialise at the scenario's start and step once (exhil.running.run.check_plant, in a child)."""
    import dataclasses
    from exhil.running.run import check_plant
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile)
    profile = dataclasses.replace(profile, timing=dataclasses.replace(profile.timing, period=args.period))
    check_plant(profile, args.scenario, own_process=False)
    return 0


def add_parser(sub) -> None:
    from exhil.cli.args import output_file, profile_arg, scenario_arg
    from exhil_lib.errors import number, positive
    f = sub.add_parser("fmu", help="FMUs as the plant: info, check a profile's mapping, export the built-in plant")
    fs = f.add_subparsers(dest="fmu_command", required=True, parser_class=type(f))
    i = fs.add_parser("info", help="FMI version, interfaces, platforms, variables, and a profile skeleton")
    i.add_argument("fmu", help="an .fmu file")
    i.set_defaults(func=cmd_info)
    c = fs.add_parser("check", help="a profile's [plant] FMU: its mapping, an open-loop step of every valve, its cost")
    c.add_argument("--profile", required=True, type=profile_arg)
    c.add_argument("--scenario", default="s1", type=scenario_arg, help="its start pose and [plant] values (default s1)")
    c.add_argument("--steps", type=number(int, 10, 10**6), default=2000, help="steps timed for the cost (default 2000)")
    c.set_defaults(func=cmd_check)
    e = fs.add_parser("export", help="the built-in plant of a machine as an FMI 2.0 co-simulation FMU")
    e.add_argument("--machine", default="mini_excavator", help="a machine (or a profile's machine) by name or path")
    e.add_argument("--out", required=True, type=output_file, help="the .fmu to write")
    e.set_defaults(func=cmd_export)
    p = fs.add_parser("probe")        # exhil.fmu.probe_in_child: before a run of separate processes
    p.add_argument("--profile", required=True, type=profile_arg)
    p.add_argument("--scenario", default="s1", type=scenario_arg)
    p.add_argument("--period", type=positive(float, 1.0), default=0.001)
    p.set_defaults(func=cmd_probe)


def main(argv=None) -> int:
    from exhil.cli.common import _Parser, run_command
    p = _Parser(prog="exhil", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", default="warning")
    add_parser(p.add_subparsers(dest="command", required=True, parser_class=_Parser))
    return run_command(p.parse_args(list(sys.argv[1:] if argv is None else argv)))


if __name__ == "__main__":
    sys.exit(main())
