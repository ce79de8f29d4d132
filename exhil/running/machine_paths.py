"""Reading the machine description by dotted path, e.g. "valves.dead_zone",
"cylinders.boom.coulomb_friction", "supply.pump_speed", "bulk_modulus": what a campaign checks its
machine.<path> parameters against and takes their nominal values from (exhil/campaign/spec.py).

A path walks the `Machine` dataclass tree (exhil_lib/machine.py): dataclass fields by name, dict entries
(cylinders, links) by key, NamedTuple fields by name. Whatever field a later version adds to the machine
description is reachable the same way, with no code.

Setting a value is exhil_lib.machine.set_parameter's (one setter: it also takes the machine file's own
terms, fluid.bulk_modulus, boom.mass, and refuses the linkage geometry). A scenario's [plant] table
reaches it directly (valves.overlap = 0.12) or through its `machine` sub-table, which is what a
campaign's samples set (exhil_lib.machine.with_plant_overrides):

    [plant.machine.valves]
    dead_zone = 0.06

Pure: no I/O, no clock.
"""

from __future__ import annotations

import dataclasses

from exhil_lib.errors import BadValue


def nest(flat: dict) -> dict:
    """{"a.b": 1, "a.c": 2} -> {"a": {"b": 1, "c": 2}}."""
    out: dict = {}
    for path, value in flat.items():
        keys = path.split(".")
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise BadValue(f"{path}: {k} is both a value and a table")
        node[keys[-1]] = value
    return out


def _children(obj) -> dict | None:
    """The named parts of a node of the machine tree, or None for a leaf value."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return obj
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return obj._asdict()
    return None


def is_table(value) -> bool:
    """True for a part of the machine tree that has named parts (a dataclass, dict or NamedTuple)."""
    return _children(value) is not None


def _no_such(where: str, key: str, parts: dict) -> BadValue:
    here = where or "the machine description"
    return BadValue(f"machine.{where + '.' if where else ''}{key}: {here} has no parameter {key!r} "
                    f"(it has: {', '.join(parts)})")


def get_value(machine, path: str):
    """The value at `path` ("valves.dead_zone") in the machine description."""
    node, where = machine, ""
    for key in path.split("."):
        parts = _children(node)
        if parts is None:
            raise BadValue(f"machine.{path}: machine.{where} is a value, not a table")
        if key not in parts:
            raise _no_such(where, key, parts)
        node, where = parts[key], f"{where}.{key}" if where else key
    return node
