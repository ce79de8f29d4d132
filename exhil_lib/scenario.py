"""Scenarios: the dig cycle and the external loads, as data (scenarios/*.toml, package exhil_lib.scenarios).

    scenario = load_scenario("s2")              # a name in scenarios/ or a path to a TOML file
    cycle = DigCycle.from_scenario(scenario, linkage)        # exhil_lib/trajectory.py
    f = external_forces(scenario, t)            # (3,) N on boom, arm, bucket; positive opposes extension

A scenario may name a `base` scenario: the scenario's own keys are laid over it (exhil_lib/layers.py):
tables merge key by key, everything else (numbers, strings, arrays such as [[phases]] or [[loads]])
replaces the base's value. The returned dict has `loads` (a list, empty when there are none) and
`source` (the file), and keeps `base` as the name it was built on.

Load entries ([[loads]]): joint ("boom" | "arm" | "bucket"), start, end (s), force (N, positive opposes
extension, the paper's F_ext), rise_time (s, default 0.1). The force is zero outside [start, end], rises
with a raised-cosine edge over rise_time from start, holds, and falls the same way to zero at end.
Loads on the same joint add up.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from exhil_lib.errors import BadValue
from exhil_lib.layers import read_layers
from exhil_lib.machine import JOINTS
from exhil_lib.resources import find_resource

DEFAULT_RISE_TIME = 0.1  # s


def _find(name: str) -> Path:
    return find_resource("scenario", name, "exhil_lib.scenarios")


def _check_layer(own: dict, path: Path) -> None:
    """Each file's own loads and [plant], checked in the file that gives them."""
    loads = own.get("loads", [])
    if not isinstance(loads, list):
        raise BadValue(f"{path}: loads must be an array of tables ([[loads]])")
    for entry in loads:
        _check_load(entry, path)
    if "plant" in own and not isinstance(own["plant"], dict):
        raise BadValue(f"{path}: [plant] must be a table")


def load_scenario(name_or_path: str | Path) -> dict:
    """Read a scenario, resolve its `base` chain, check its loads (each in the file that gives it) and
    its cycle."""
    path = _find(name_or_path).resolve()
    d = read_layers(path, "scenario", "base", _find, keep_key=True, check=_check_layer)
    d.setdefault("loads", [])
    d["source"] = str(path)
    _check_cycle(d, path)
    return d


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_pose(pose, where: str, path) -> None:
    if not isinstance(pose, dict):
        raise BadValue(f"{path}: {where} must be a table with t and joints_deg")
    angles = pose.get("joints_deg")
    if not (isinstance(angles, list) and len(angles) == 3 and all(_finite(a) for a in angles)):
        raise BadValue(f"{path}: {where}: joints_deg must be three finite angles (boom, arm, bucket), "
                       f"got {angles!r}")
    if "t" in pose and not _finite(pose["t"]):
        raise BadValue(f"{path}: {where}: t = {pose['t']!r} is not a finite time")


def _check_cycle(d: dict, path) -> None:
    """The dig cycle's shape (a file that is not a scenario, or half of one, is said here, not in the
    plant's first tick): a start pose, phases of waypoints at increasing times."""
    if "start" not in d or "phases" not in d:
        raise BadValue(f"{path}: not a scenario: it needs [start] and [[phases]] (see scenarios/s1.toml)")
    _check_pose(d["start"], "[start]", path)
    if not isinstance(d["phases"], list) or not d["phases"]:
        raise BadValue(f"{path}: [[phases]] must be a non-empty array of tables")
    last = float(d["start"].get("t", 0.0))
    for k, ph in enumerate(d["phases"]):
        if not isinstance(ph, dict) or not isinstance(ph.get("waypoints"), list) or not ph["waypoints"]:
            raise BadValue(f"{path}: phase {k + 1} needs a name and a non-empty waypoints array")
        for wp in ph["waypoints"]:
            _check_pose(wp, f"phase {ph.get('name', k + 1)!s} waypoint", path)
            if "t" not in wp or not float(wp["t"]) > last:
                raise BadValue(f"{path}: phase {ph.get('name', k + 1)!s}: waypoint times must increase "
                               f"(t = {wp.get('t')!r} after {last:g})")
            last = float(wp["t"])
    if d.get("via_velocities", "zero") not in ("zero", "smooth"):
        raise BadValue(f"{path}: via_velocities = {d['via_velocities']!r} must be \"zero\" or \"smooth\"")
    duration = d.get("duration")
    if duration is not None and (not _finite(duration) or abs(float(duration) - (last - float(d["start"].get("t", 0.0)))) > 1e-9):
        raise BadValue(f"{path}: duration = {duration!r} s but the last waypoint is at {last:g} s")


def _check_load(entry: dict, path) -> None:
    if not isinstance(entry, dict):
        raise BadValue(f"{path}: a [[loads]] entry must be a table, got {entry!r}")
    if entry.get("joint") not in JOINTS:
        raise BadValue(f"{path}: load joint must be one of {JOINTS}, got {entry.get('joint')!r}")
    for key in ("start", "end", "force"):
        if not _finite(entry.get(key)):
            raise BadValue(f"{path}: load on {entry['joint']}: {key} = {entry.get(key)!r} is not a finite number")
    start, end = float(entry["start"]), float(entry["end"])
    rise = entry.get("rise_time", DEFAULT_RISE_TIME)
    if not _finite(rise):
        raise BadValue(f"{path}: load rise_time = {rise!r} is not a finite number")
    rise = float(rise)
    if not end > start:
        raise BadValue(f"{path}: load on {entry['joint']} ends ({end}) before it starts ({start})")
    if rise < 0.0 or 2.0 * rise > end - start:
        raise BadValue(f"{path}: load rise_time {rise} s must be >= 0 and fit twice in [{start}, {end}]")


class LoadSchedule:
    """The loads of a scenario, evaluated fast: `schedule(t)` -> (3,) N (a new array each call). Its
    `table` (one row per load: joint index, start, end, force, rise time) is what `loads_at` reads: the
    plant node and the bus-free simulation's compiled loop evaluate it with that one function."""

    def __init__(self, loads: list[dict]):
        self.table = np.array([(JOINTS.index(e["joint"]), float(e["start"]), float(e["end"]), float(e["force"]),
                                float(e.get("rise_time", DEFAULT_RISE_TIME))) for e in loads],
                              dtype=np.float64).reshape(-1, 5)

    @classmethod
    def from_scenario(cls, scenario: dict) -> "LoadSchedule":
        return cls(scenario.get("loads", []))

    def __call__(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        """The loads at t: a new array, or written into `out` (3,) (the plant's tick: no allocation)."""
        if out is None:
            out = np.empty(3)
        loads_at(self.table, t, out)
        return out

    def tabulate(self, times) -> np.ndarray:
        """(n, 3) forces at the given times."""
        return np.array([self(float(t)) for t in times]).reshape(-1, 3)


_SCHEDULES: dict[int, tuple[list, LoadSchedule]] = {}


def external_forces(scenario: dict, t: float) -> np.ndarray:
    """External force on each cylinder at time t (N, (3,), positive opposes extension).

    The parsed schedule is cached per `loads` list (by identity), so calling this every plant tick is
    cheap; build a LoadSchedule yourself if you change the loads of a scenario dict in place.
    """
    loads = scenario.get("loads", [])
    hit = _SCHEDULES.get(id(loads))
    if hit is None or hit[0] is not loads:
        if len(_SCHEDULES) > 64:
            _SCHEDULES.clear()
        hit = (loads, LoadSchedule(loads))
        _SCHEDULES[id(loads)] = hit
    return hit[1](t)


@njit(cache=True, nogil=True)
def loads_at(table, t, out):
    """The external force on each cylinder at time t (N, + opposes extension), into out (3,): each load of
    `LoadSchedule.table` between its start and end, raised and lowered over its rise time by a cosine."""
    f0 = f1 = f2 = 0.0
    for r in range(table.shape[0]):
        start, end, force, rise = table[r, 1], table[r, 2], table[r, 3], table[r, 4]
        if t <= start or t >= end:
            continue
        edge = min(t - start, end - t)
        if edge >= rise:
            value = force
        else:
            value = force * 0.5 * (1.0 - math.cos(math.pi * edge / rise))
        i = int(table[r, 0])
        if i == 0:
            f0 += value
        elif i == 1:
            f1 += value
        else:
            f2 += value
    out[0], out[1], out[2] = f0, f1, f2
