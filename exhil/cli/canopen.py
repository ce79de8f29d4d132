"""`exhil canopen ...`: bring-up tools for a CANopen machine.

    exhil canopen scan [--read-identity]   the profile's nodes on the bus: NMT state, what they send, identity
    exhil canopen bringup [--hold S]       bring the devices up (report), hold S s at neutral, shut them down
    exhil canopen dbc [-o FILE] [--check]  the DBC of a profile's [canopen] table and EDS files
    exhil canopen devices                  the emulated devices of a profile alone on a bus (their own process)

`exhil preflight` on a CANopen profile runs the scan first (`preflight_lines`).
"""

from __future__ import annotations

import json
import time


def add_parser(sub) -> None:
    from exhil.cli.args import output_file, profile_arg
    from exhil_lib.errors import number, positive
    c = sub.add_parser("canopen", help="CANopen machine: scan, bring-up, DBC, emulated devices")
    cs = c.add_subparsers(dest="canopen_command", required=True)
    s = cs.add_parser("scan", help="the profile's nodes on the bus (listens only; --read-identity adds SDO uploads)")
    _common(s)
    s.add_argument("--duration", type=positive(float, 600.0), default=1.0, help="how long to listen, s")
    s.add_argument("--read-identity", action="store_true",
                   help="read 1000h and 1018h of each node over SDO (uploads only: nothing is written or started)")
    s.set_defaults(func=_scan)
    b = cs.add_parser("bringup", help="bring the devices up, hold them at neutral, shut them down")
    _common(b)
    b.add_argument("--hold", type=number(float, 0.0, 3600.0), default=1.0,
                   help="s at neutral set points (with SYNC) before the shutdown")
    b.add_argument("--json", type=output_file, help="write the bring-up report here")
    b.set_defaults(func=_bringup)
    d = cs.add_parser("dbc", help="the DBC of the profile's [canopen] table and EDS files")
    d.add_argument("--profile", default="canopen", type=profile_arg)
    d.add_argument("-o", "--output", type=output_file, help="write the DBC here (default: stdout)")
    d.add_argument("--check", action="store_true", help="exit 1 if the profile's DBC file differs from what "
                                                        "its [canopen] table and EDS files give")
    d.set_defaults(func=_dbc)
    add_device_arguments(cs.add_parser("devices", help="the emulated devices of a profile alone on a bus"))


def _common(p) -> None:
    from exhil.cli.args import bus_arg, profile_arg
    p.add_argument("--profile", default="canopen", type=profile_arg)
    p.add_argument("--bus", type=bus_arg, help="INTERFACE:CHANNEL (default: the profile's)")


def _setup(args, listen_only: bool):
    from exhil.cli.common import refuse_in_process_bus
    profile, cfg = _canopen_profile(args)
    refuse_in_process_bus(profile, f"canopen {args.canopen_command}")
    from exhil_lib.busio import open_bus
    return profile, cfg, open_bus(profile.bus, listen_only=listen_only)


def _canopen_profile(args):
    from dbc.canopen_map import canopen_config
    from exhil_lib.errors import BadValue
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile).with_bus(args.bus)
    cfg = canopen_config(profile)
    if cfg is None:
        raise BadValue(f"profile {profile.name} has no [canopen] table")
    return profile, cfg


def _dbc(args) -> int:
    """The DBC a profile's [canopen] table and EDS files give (dbc/canopen_dbc.py): to stdout, to a file,
    or held against the profile's DBC file (--check: exit 1 if it differs)."""
    import sys
    from pathlib import Path

    from dbc.canopen_dbc import dbc_text
    from dbc.canopen_map import canopen_config
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile)
    cfg = canopen_config(profile)
    if cfg is None:
        print(f"profile {profile.name} has no [canopen] table", file=sys.stderr)
        return 2
    text = dbc_text(cfg, profile.timing)
    if args.check:
        same = Path(profile.dbc_path).read_text() == text
        print(f"{profile.dbc_path}: " + ("up to date" if same else
              f"differs from its profile and EDS files: exhil canopen dbc --profile {args.profile} "
              f"-o {profile.dbc_path}"))
        return 0 if same else 1
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def _scan(args) -> int:
    from gateway.canopen_master import scan
    from gateway.preflight import passed
    profile, cfg, bus = _setup(args, listen_only=not args.read_identity)
    try:
        checks = scan(bus, cfg, args.duration, read_identity=args.read_identity)
    finally:
        bus.shutdown()
    print("\n".join(str(c) for c in checks))
    return 0 if passed(checks) else 1


def _bringup(args) -> int:
    from dbc.codec import BusContract
    from gateway.canopen_loop import CanopenAdapter
    profile, cfg, bus = _setup(args, listen_only=False)
    try:
        gw = CanopenAdapter(cfg, BusContract.from_profile(profile))
        report = gw.bring_up(bus)
        print("\n".join(report.lines()))
        print(f"bring-up: {len(report.nodes)} nodes operational in {report.seconds:.2f} s")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report.as_dict(), f, indent=1)
        from gateway.canopen_master import neutral_frames
        end = time.monotonic() + args.hold
        frames = neutral_frames(gw.contract, cfg)
        while time.monotonic() < end:          # neutral set points (and SYNC) at the loop's rate
            for msg in frames:
                bus.send(msg, timeout=0.01)
            time.sleep(profile.timing.period)
        gw.shutdown(bus)
        print("shutdown: set points neutral, nodes pre-operational")
    finally:
        bus.shutdown()
    return 0


def preflight_lines(bus, profile, duration: float) -> list | None:
    """`exhil preflight` on a CANopen profile: the per-node scan (listen-only), then the usual bus and ECU
    checks (its sensor and valve checks need PDOs, which a device sends only once a master started it).
    None for a profile without [canopen]."""
    from dbc.canopen_map import canopen_config
    from gateway.canopen_master import scan
    from gateway.preflight import preflight
    cfg = canopen_config(profile)
    if cfg is None:
        return None
    checks = scan(bus, cfg, duration)
    return checks + [c for c in preflight(bus, profile, duration=duration) if c.name in ("bus", "ECU")]


# ------------------------------------------------------------------ the emulated devices as a process
def inject_arg(text: str):
    """--inject NODE:ACTION[:KEY=VALUE,...], e.g. arm_valve:wrong_identity:product=0x409"""
    from exhil_lib.errors import BadValue
    parts = text.split(":", 2)
    if len(parts) < 2:
        raise BadValue(f"--inject {text!r}: NODE:ACTION[:KEY=VALUE,...]")
    kw = {}
    for item in (parts[2].split(",") if len(parts) == 3 and parts[2] else []):
        k, _, v = item.partition("=")
        try:
            kw[k] = v if k == "to" else int(v, 0)
        except ValueError:
            raise BadValue(f"--inject {text!r}: {k}={v!r} is not an integer") from None
    return parts[0], parts[1], kw


def _positions(text: str) -> list[float]:
    import argparse
    import math
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: three positions in m, e.g. 0.3,0.4,0.2") from None
    if len(values) != 3 or not all(math.isfinite(v) and 0.0 <= v <= 10.0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: three finite positions within 0 .. 10 m (boom,arm,bucket)")
    return values


_positions.hostile = [("0.3,0.4", "two positions"), ("a,b,c", "not numbers"), ("nan,0.4,0.2", "NaN"),
                      ("100,0.4,0.2", "beyond 10 m"), ("-1,0.4,0.2", "negative")]


def add_device_arguments(d) -> None:
    """The options of `exhil canopen devices`."""
    from exhil.cli.args import bus_arg, profile_arg
    from exhil_lib.errors import positive
    d.add_argument("--profile", default="canopen", type=profile_arg)
    d.add_argument("--bus", type=bus_arg, help="INTERFACE:CHANNEL (default: the profile's)")
    d.add_argument("--duration", type=positive(float, 1e6), help="stop after this long, s (default: until interrupted)")
    d.add_argument("--positions", default="0.3,0.4,0.2", type=_positions,
                   help="cylinder positions the sensors report, m (boom,arm,bucket)")
    d.add_argument("--inject", action="append", default=[],
                   help="a fault before starting: NODE:ACTION[:KEY=VALUE,...] (e.g. arm_valve:wrong_identity:product=0x409)")
    d.set_defaults(func=run_devices)


def run_devices(args) -> int:
    """The emulated devices of a CANopen profile (plant_server/canopen_devices.py) alone on a bus: a machine
    to try a master against, or the devices in their own process."""
    from exhil_lib.busio import open_bus
    from exhil_lib.errors import BadValue
    from plant_server.canopen_devices import CanopenDevices
    from exhil.cli.common import refuse_in_process_bus
    profile, cfg = _canopen_profile(args)
    refuse_in_process_bus(profile, "canopen devices")
    positions = args.positions
    devices = CanopenDevices(cfg)
    for node, action, kw in map(inject_arg, args.inject):
        if node not in devices.devices or not callable(getattr(devices[node], action, None)):
            raise BadValue(f"--inject {node}:{action}: no such node or action (nodes: {', '.join(devices.devices)})")
        devices.inject(node, action, **kw)
    bus = open_bus(profile.bus)
    end = None if args.duration is None else time.monotonic() + args.duration
    print(f"CANopen devices of {profile.name} on {profile.bus}: " +
          ", ".join(f"{d.name} 0x{d.node_id:02X}" for d in devices.devices.values()), flush=True)
    try:
        devices.serve(bus, lambda: (positions, devices.spool_commands),
                      until=None if end is None else (lambda: time.monotonic() >= end))
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 0
