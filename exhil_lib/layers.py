"""TOML files that layer over others: a machine or a profile (`extends = "..."`), a scenario (`base = "..."`).

    d = read_layers(path, "profile", "extends", find=lambda name: find_resource("profile", name, ...))

The file's `key` names the file below it, which may name another. The layers merge from the bottom up:
a table merges key by key (recursively), anything else (a number, a string, an array such as [[loads]])
replaces the value below. The name is a path when it ends in .toml (relative to the folder of the file
that names it, or absolute), else a name: `<name>.toml` beside that file first, then `find(name)` (the
kind's data package). A chain that comes back to a file, a name that finds nothing and a malformed
file are each one line naming the file (exhil_lib.errors).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from exhil_lib.errors import BadValue, NotFound
from exhil_lib.resources import read_toml


def merge_tables(base: dict, over: dict) -> dict:
    """`over` laid on `base`: tables merged key by key, any other value of `over` replacing `base`'s."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_layers(path: Path, kind: str, key: str, find: Callable[[str], Path], *, not_inherited=(),
                keep_key: bool = False, check: Callable[[dict, Path], None] | None = None,
                prepare: Callable[[dict, Path], dict] | None = None) -> dict:
    """The file at `path` laid over the chain of files its `key` names.

    not_inherited: top-level keys a layer does not take from below it (a profile's name and description);
    keep_key: the result keeps the top file's `key` (a scenario says what it was built on);
    check(table, path): called on each file's own table, before the merge, so that an error names the
    file that holds the value;
    prepare(table, path): each file's own table as the merge takes it (a path in it made relative to
    that file's folder)."""
    chain: list[Path] = []
    tables: list[dict] = []
    names: list = []                      # what each file's `key` says
    here = Path(path).resolve()
    while True:
        if here in chain:
            raise BadValue(f"{kind} {key} cycle: {' -> '.join(str(p) for p in chain + [here])}")
        own = read_toml(here)
        below = own.pop(key, None)
        if prepare is not None:
            own = prepare(own, here)
        if check is not None:
            check(own, here)
        chain.append(here)
        tables.append(own)
        names.append(below)
        if below is None or below == "":
            break
        here = _below(here, kind, key, below, find)
    merged = tables[-1]
    for own in reversed(tables[:-1]):
        for k in not_inherited:
            merged.pop(k, None)
        merged = merge_tables(merged, own)
    if keep_key and names[0]:
        merged[key] = names[0]
    return merged


def _below(path: Path, kind: str, key: str, name, find: Callable[[str], Path]) -> Path:
    if not isinstance(name, str):
        raise BadValue(f"{path}: {key} = {name!r}: the name of a {kind} or a path to its .toml file")
    if name.endswith(".toml"):
        target = (path.parent / name).resolve()
        if not target.is_file():
            raise NotFound(f"{path}: {key} = {name!r}: no file {target}")
        return target
    beside = path.parent / f"{name}.toml"
    if beside.is_file():
        return beside.resolve()
    try:
        return Path(find(name)).resolve()
    except NotFound as exc:
        raise NotFound(f"{path}: {key} = {name!r}: {exc}") from None
