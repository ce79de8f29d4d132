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

from exhil_lib.layers import read_layers
from exhil_lib.machine import JOINTS
from exhil_lib.resources import find_resource

DEFAULT_RISE_TIME = 0.1  # s


def _find(name: str) -> Path:
    return find_resource("scenario", name, "exhil_lib.scenarios")


def _check_loads(own: dict, path: Path) -> None:
    for entry in own.get("loads", []):
        _check_load(entry, path)


def load_scenario(name_or_path: str | Path) -> dict:
    """Read a scenario, resolve its `base` chain, check its loads (each in the file that gives it)."""
    path = _find(name_or_path).resolve()
    d = read_layers(path, "scenario", "base", _find, keep_key=True, check=_check_loads)
    d.setdefault("loads", [])
    d["source"] = str(path)
    return d


def _check_load(entry: dict, path) -> None:
    if entry.get("joint") not in JOINTS:
        raise ValueError(f"{path}: load joint must be one of {JOINTS}, got {entry.get('joint')!r}")
    start, end = float(entry["start"]), float(entry["end"])
    rise = float(entry.get("rise_time", DEFAULT_RISE_TIME))
    if not end > start:
        raise ValueError(f"{path}: load on {entry['joint']} ends ({end}) before it starts ({start})")
    if rise < 0.0 or 2.0 * rise > end - start:
        raise ValueError(f"{path}: load rise_time {rise} s must be >= 0 and fit twice in [{start}, {end}]")
    float(entry["force"])


class LoadSchedule:
    """The loads of a scenario, evaluated fast: `schedule(t)` -> (3,) N (a new array each call)."""

    def __init__(self, loads: list[dict]):
        self.entries = [(JOINTS.index(e["joint"]), float(e["start"]), float(e["end"]), float(e["force"]),
                         float(e.get("rise_time", DEFAULT_RISE_TIME))) for e in loads]

    @classmethod
    def from_scenario(cls, scenario: dict) -> "LoadSchedule":
        return cls(scenario.get("loads", []))

    def __call__(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        """The loads at t: a new array, or written into `out` (3,) (the plant's tick: no allocation)."""
        f = [0.0, 0.0, 0.0]
        for i, start, end, force, rise in self.entries:
            if t <= start or t >= end:
                continue
            edge = min(t - start, end - t)
            if edge >= rise:
                f[i] += force
            else:
                f[i] += force * 0.5 * (1.0 - math.cos(math.pi * edge / rise))
        if out is None:
            return np.array(f)
        out[0], out[1], out[2] = f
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
