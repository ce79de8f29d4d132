"""What one period of a plant model costs: the adapter's whole `step` against the FMU's own DoStep
(fmi2DoStep or fmi3DoStep, its ctypes call included), and the built-in model's step, on the same valve
commands.

    costs = step_costs(make, commands, loads, period, start)   # {"step_us", "dostep_us", "overhead_us", "calls", ...}
"""

from __future__ import annotations

import time

import numpy as np

from exhil_lib.metrics import percentiles_us


def _stats(samples_ns: list) -> dict:
    a = np.asarray(samples_ns, dtype=float) * 1e-9
    return percentiles_us(a)


def replay_commands(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) valve commands and loads that move every cylinder both ways: slow sines, as a dig cycle's."""
    t = np.arange(n) * 0.001
    cmd = np.stack([0.3 * np.sin(2 * np.pi * t / p) for p in (4.0, 3.0, 2.5)], axis=1)
    return np.ascontiguousarray(cmd), np.zeros((n, 3))


def step_costs(make, commands: np.ndarray, loads: np.ndarray, period: float, start) -> dict:
    """make(): a new model. Two instances advance over the same commands, step by step: one through its
    whole `step` (timed), the other (an FMU) with its fmi2DoStep and its fmi2SetReal + fmi2GetReal timed
    alone, so that both see the same machine noise. overhead_us: step less DoStep (medians);
    adapter_python_us: that less the set and get calls, the adapter's own Python; calls: the FMU's
    names of them (fmi2DoStep, fmi3SetFloat64, ...)."""
    a = make()
    b = make()
    try:
        a.reset(start)
        b.reset(start)
        step_ns, dostep_ns, io_ns = [], [], []
        raw = getattr(b, "dostep_alone", None)
        clock = time.perf_counter_ns
        for k in range(len(commands)):
            u, f = commands[k], loads[k]
            t0 = clock()
            a.step(period, u, f)
            t1 = clock()
            step_ns.append(t1 - t0)
            if raw is not None:
                d, io = raw(period, u, f)
                dostep_ns.append(d)
                io_ns.append(io)
        out = {"steps": len(commands), "step_us": _stats(step_ns)}
        if raw is not None:
            out["dostep_us"] = _stats(dostep_ns)
            out["set_get_us"] = _stats(io_ns)
            out["overhead_us"] = out["step_us"]["p50"] - out["dostep_us"]["p50"]
            out["adapter_python_us"] = out["overhead_us"] - out["set_get_us"]["p50"]
            out["calls"] = dict(b.calls)
        return out
    finally:
        a.close()
        b.close()
