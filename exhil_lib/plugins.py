"""Plug-ins by entry point (control laws, gateway and plant machine adapters): one lookup, read once per
process (importlib's scan of every installed distribution costs ~5 ms, which a campaign sample paid three
times), and one loader that says in one line what is wrong with another package's plug-in.

    eps = entry_points_by_name("exhil.controllers")          # {name: [EntryPoint, ...]}, not loaded
    cls = load_plugin("exhil.controllers", "pid", what="controller", base=Controller)
"""

from __future__ import annotations

import functools

from exhil_lib.errors import BadValue, NotFound


@functools.lru_cache(maxsize=None)
def _scan(group: str) -> tuple:
    from importlib.metadata import entry_points
    return tuple(entry_points(group=group))


def entry_points_by_name(group: str) -> dict[str, list]:
    """The installed packages' entry points of `group` by name (not loaded; one package that lists one
    twice counts once). Read at the first call of the process; `load_plugin` reads again for a name not
found (a package installed meanwhile)."""
    found: dict[str, list] = {}
    for ep in _scan(group):
        if ep not in found.setdefault(ep.name, []):
            found[ep.name].append(ep)
    return found


def _dist(ep) -> str:
    return ep.dist.name if getattr(ep, "dist", None) is not None else "an installed package"


def load_plugin(group: str, name: str, *, what: str, base: type | None = None, check=None, known=None,
                unknown_note: str = ""):
    """The object registered as `name` in `group`, its module loaded now. Unknown, registered by two
    packages, not loadable, not a subclass of `base`, or failing `check(obj)` (which returns what is
    wrong, or None): one line (NotFound, BadValue). `known`: the names to list when it is unknown
    (default: the group's); `unknown_note`: said after the name (where it came from)."""
    eps = entry_points_by_name(group).get(name)
    if not eps:                        # installed since the first look (a test, a notebook): look again
        _scan.cache_clear()
        eps = entry_points_by_name(group).get(name)
    if not eps:
        names = sorted(entry_points_by_name(group)) if known is None else known
        hint = "" if names else (f" (no package registers one in the {group!r} entry points: is excavator-hil "
                                 f"installed? pip install -e .)")
        raise NotFound(f"unknown {what} {name!r}{unknown_note}; known: {', '.join(names) or '(none)'}{hint}")
    if len({ep.value for ep in eps}) > 1:
        raise BadValue(f"{what} {name!r} is registered by more than one installed package: "
                       + ", ".join(f"{_dist(ep)} ({ep.value})" for ep in eps))
    ep = eps[0]
    try:
        obj = ep.load()
    except Exception as exc:  # noqa: BLE001 - another package's code: say which and why, in one line
        raise BadValue(f"{what} {name!r} ({ep.value}, from {_dist(ep)}) cannot be loaded: "
                       f"{type(exc).__name__}: {exc}") from exc
    if base is not None and not (isinstance(obj, type) and issubclass(obj, base)):
        raise BadValue(f"{what} {name!r}: {ep.value} (from {_dist(ep)}) is not a subclass of "
                       f"{base.__module__}.{base.__qualname__}")
    problem = check(obj) if check is not None else None
    if problem:
        raise BadValue(f"{what} {name!r}: {ep.value} {problem}")
    return obj
