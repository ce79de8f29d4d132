"""The controller interface, the registry of control laws, and the gain files.

Every control law is pure math: no I/O, no clock. It is built from a gain dictionary and the control
period, reset with the error at start, then called once a period with the tracking error (m, per
cylinder, e = y_ref - y) and returns the feedback command (normalised valve command, +1 extends the
cylinder; the gateway adds the shared feedforward and saturates the sum to -1 .. 1).

    ctrl = make_controller("fo-astsmc", load_gains("fo-astsmc"), period=0.001)
    ctrl.reset(error0)            # (3,) error at start: pre-fills histories, zeroes integrators
    u = ctrl.update(error)        # (3,) -> (3,) feedback command
    ctrl.diagnostics              # ControllerDiagnostics: error_rate, error_accel, sliding, gain

A law may also give its rule as compiled functions, which the gateway's drive and the compiled simulation
call directly, with no Python per tick (every shipped law does):

    ctrl.kernel_state             # ONE tuple of numpy arrays, made once in __init__, written in place:
                                  #   all the law's state, its per-joint constants, its output array, the
                                  #   arrays its diagnostics are views of
    type(ctrl).kernel_update      # @njit(cache=True, nogil=True) (state, error f8[3], out f8[3]) -> None
    type(ctrl).kernel_reset       # @njit(cache=True, nogil=True) (state, error0 f8[3]) -> None

`update` and `reset` are then thin wrappers that call them (update writes the law's own output array and
returns it). `kernel_update = None` (the default, a plain Python law such as one from another package)
means "no kernels": the drive calls the Python `update` / `reset`, as before.

The laws are found by name through the `exhil.controllers` entry point group, as python-can finds its
interfaces: the shipped ones are registered there in pyproject.toml, and a law from another installed
package is registered in its own (docs/controllers.md, "A law from your own package"). An entry point is
loaded when its law is first asked for; `@register("name")` names a class and makes it available in the
process that defined it (a script, a test) without an entry point.

Gain files (`gains/<name>.toml`, installed as package `exhil_lib.gains`) hold a `[common]` table and
optional `[boom]`, `[arm]`, `[bucket]` tables; a per-joint value overrides the common one. Top-level
keys other than these tables (e.g. `controller = "fo-astsmc"`, `description`) are metadata.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exhil_lib.machine import JOINTS
from exhil_lib.plugins import entry_points_by_name, load_plugin
from exhil_lib.resources import find_resource, read_toml

ENTRY_POINT_GROUP = "exhil.controllers"


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


@dataclass
class ControllerDiagnostics:
    """Internal signals after the last update, (3,) each, boom/arm/bucket; NaN where a law has none.

    error_rate: estimated e' (m/s); error_accel: estimated e'' (m/s^2); sliding: the sliding variable s
    (its unit depends on the law); gain: the adaptive switching gain (NaN for fixed-gain laws).
    The arrays are overwritten in place by every update(): copy them to keep a value.
    """

    error_rate: np.ndarray = field(default_factory=_nan3)
    error_accel: np.ndarray = field(default_factory=_nan3)
    sliding: np.ndarray = field(default_factory=_nan3)
    gain: np.ndarray = field(default_factory=_nan3)

    def clear(self, sliding=0.0, gain=np.nan) -> None:
        """At reset: no rate, no acceleration yet; the law's sliding variable and gain as it starts."""
        self.error_rate[:] = 0.0
        self.error_accel[:] = 0.0
        self.sliding[:] = sliding
        self.gain[:] = gain

    def show(self, rate, accel, sliding=None, gain=None) -> None:
        """After an update: the estimates and the law's internal signals (None: the law has none)."""
        self.error_rate[:] = rate
        self.error_accel[:] = accel
        if sliding is not None:
            self.sliding[:] = sliding
        if gain is not None:
            self.gain[:] = gain


_FLOAT64 = np.dtype(np.float64)


def error_array(error) -> np.ndarray:
    """The error as the float64 C-contiguous array the kernels are compiled for (itself if it is one)."""
    if error.__class__ is not np.ndarray or error.dtype is not _FLOAT64 or not error.flags.c_contiguous:
        error = np.ascontiguousarray(error, dtype=np.float64)
    return error


def error_list(error) -> list[float]:
    """The error (3,) as Python floats: a law's scalar loop runs faster on a list than on numpy."""
    return error.tolist() if isinstance(error, np.ndarray) else [float(x) for x in error]


def joint_array(value) -> np.ndarray:
    """A scalar or (3,) value as a (3,) float array (read-only view: copy it to keep it)."""
    return np.broadcast_to(np.asarray(value, dtype=float), (3,))


class Controller(ABC):
    """Base class of the control laws (see the module docstring for the contract)."""

    name: str = "?"
    # a law from another package: its own default gain file (a path), used where gains/ has none
    gain_file: str | Path | None = None
    # the compiled rule (module docstring): None for a law without kernels, whose update/reset the drive calls
    kernel_update = None
    kernel_reset = None
    kernel_state: tuple = ()

    def __init__(self, gains: dict, period: float):
        if not period > 0.0:
            raise ValueError(f"control period must be positive, got {period}")
        self.period = float(period)
        self.gains = gains
        self.diagnostics = ControllerDiagnostics()

    @abstractmethod
    def reset(self, error0) -> None:
        """Start from the error (3,) at t = 0: histories pre-filled with it, integrators zeroed."""

    @abstractmethod
    def update(self, error) -> np.ndarray:
        """One period: error (3,) in m -> feedback command (3,), normalised. May reuse its array."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} T={self.period}>"

    def _warm_kernels(self) -> None:
        """numba loads a compiled rule from its cache (or compiles it) at its first call: make those calls
        here, on copies of the state, so that they are not the first tick's (a deadline missed)."""
        state = tuple(a.copy() for a in self.kernel_state)
        type(self).kernel_reset(state, np.zeros(3))
        type(self).kernel_update(state, np.zeros(3), np.zeros(3))

    # a Python law's helpers, for one with a HOSM differentiator (`self._diff`), an integral and an output
    # array (the example of docs/controllers.md, "Adding a law")
    def _restart(self, error0) -> np.ndarray:
        """reset's common part: the differentiator from the error, the integral and the output zeroed."""
        e0 = joint_array(error0)
        self._diff.reset(e0)
        self.integral = [0.0, 0.0, 0.0]
        self._out[:] = 0.0
        return e0

    def _differentiate(self, error) -> list[float]:
        """update's common start: the error as floats, the differentiator advanced on it."""
        e = error_list(error)
        self._diff.update(e)
        return e


# ---------------------------------------------------------------- registry
_REGISTRY: dict[str, type[Controller]] = {}


def register(name: str):
    """Class decorator: make a control law available to make_controller under `name`."""

    def deco(cls):
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"controller {name!r} registered twice")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def list_controllers() -> list[str]:
    """Every law by name: the installed packages' (entry points, not loaded) and this process's."""
    return sorted(set(entry_points_by_name(ENTRY_POINT_GROUP)) | set(_REGISTRY))


def controller_class(name: str) -> type[Controller]:
    """The control law registered as `name` (its class: search space, defaults), its package loaded now
    if it was not yet."""
    cls = _REGISTRY.get(name)
    if cls is not None:
        return cls
    cls = load_plugin(ENTRY_POINT_GROUP, name, what="controller", base=Controller, known=list_controllers(),
                      check=lambda c: None if c.name in (Controller.name, name) or _REGISTRY.get(name) is c
                      else f"registers itself as {c.name!r}")
    if _REGISTRY.get(name) is not cls:
        register(name)(cls)
    return cls


def make_controller(name: str, gains: dict | None = None, period: float = 0.001) -> Controller:
    """Build the control law `name` from a gain dict (as read by load_gains) and the period (s).

    gains=None loads the default gain file gains/<name>.toml.
    """
    cls = controller_class(name)
    if gains is None:
        gains = load_gains(name)
    return cls(gains, period)


# ---------------------------------------------------------------- gains
def default_gain_set(controller: str, feedforward: str = "velocity", folder: str | None = None) -> str:
    """The gain set a controller runs with by default: gains are tuned with one feedforward, so a run
    without the shared feedforward reads gains/no-feedforward/<controller>.toml (exhil tune
    --feedforward none writes it). folder: the gain folder of a profile's machine (a profile's
    `gains = "realistic"`: gains/realistic/<controller>.toml, tuned on that machine); a controller not
    tuned there yet runs on the set tuned on the paper's machine. A law from another package that has no
    gains/<controller>.toml runs on its own `gain_file` (with the feedforward)."""
    name = controller if feedforward == "velocity" else f"no-feedforward/{controller}"
    from exhil_lib.resources import data_dir
    if folder and (data_dir("exhil_lib.gains") / folder / f"{name}.toml").is_file():
        return f"{folder}/{name}"
    if feedforward == "velocity" and not (data_dir("exhil_lib.gains") / f"{name}.toml").is_file():
        own = controller_class(controller).gain_file      # a law from another package brings its own
        if own is not None:
            return str(own)
    return name


def load_gains(path_or_name: str | Path) -> dict:
    """Read a gain file: {"common": {...}, "boom": {...}, "arm": {...}, "bucket": {...}, ...}."""
    path = find_resource("gain set", path_or_name, "exhil_lib.gains")
    d = read_toml(path)
    d.setdefault("common", {})
    for j in JOINTS:
        d.setdefault(j, {})
    d["source"] = str(path)
    return d


def per_joint(gains: dict, defaults: dict) -> dict[str, np.ndarray]:
    """Resolve every gain of `defaults` to a (3,) float array, per joint over common over default.

    `defaults` maps gain name -> default value (None: required). Unknown keys in the common or joint
    tables are an error, so that a typo in a gain file does not pass silently.
    """
    common = gains.get("common", {})
    tables = {"common": common, **{j: gains.get(j, {}) for j in JOINTS}}
    for where, table in tables.items():
        unknown = set(table) - set(defaults)
        if unknown:
            raise KeyError(f"unknown gain(s) {sorted(unknown)} in [{where}]; known: {sorted(defaults)}")
    out = {}
    for key, default in defaults.items():
        vals = []
        for j in JOINTS:
            v = gains.get(j, {}).get(key, common.get(key, default))
            if v is None:
                raise KeyError(f"gain {key!r} missing for {j} (neither in [{j}] nor in [common])")
            vals.append(float(v))
        out[key] = np.array(vals)
    return out
