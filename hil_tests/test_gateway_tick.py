"""The gateway's update as one compiled call (gateway/tick.py) against the same update through the parts'
methods (GatewayParts.update_by_parts): tick for tick the same verdict, command, reference, phase, latched
fault with its reason, and log lines, for every shipped law, over a cycle with an ECU that drops its
enable, a sensor that stops, an E-stop and a RESET. The node ticks the compiled call; the bus-free
simulation inlines it (so the sim-vs-lockstep tests no longer tell the two paths apart: this one does).
About 10 s."""

from __future__ import annotations

import logging

import pytest

from exhil.benchmarks.drive import _parts, _ticks
from gateway.tick import update_for


def _events(n: int, k0: int) -> dict:
    """What the ECU and the sensors do at some ticks: (ecu_enabled, estop, sensors_fresh)."""
    return {"estop": k0 + 2500, "reset": k0 + 2700, "restart": k0 + 2800, "sensor_stops": (k0 + 3000, k0 + 3100),
            "disable": (k0 + 3500, k0 + 3600)}


def _run(parts, times, positions, ev, fused: bool, caplog) -> list:
    meas, sup = parts.measurements, parts.supervisor
    update = parts.update if fused else parts.update_by_parts
    rows = []
    caplog.clear()
    for k, t in enumerate(times.tolist()):
        fresh = not (ev["sensor_stops"][0] <= k < ev["sensor_stops"][1])
        if fresh:
            for i in range(3):
                meas.position[i] = float(positions[k, i])
                meas.position_time[i] = t
                sup.on_position_value(i, meas.position[i], 0, t)
        if k == ev["reset"]:
            parts.on_ecu_reset(t)
        if k == ev["restart"]:
            parts.on_ecu_cycle(2, True, False)
        enabled = not (ev["disable"][0] <= k < ev["disable"][1])
        driving = update(t, 0.0, enabled, k == ev["estop"], 0)
        v, c = parts.verdict, parts.command
        rows.append((driving, v.may_move, v.enabled, v.fault, v.joint, v.reason, c.command.tolist(),
                     c.reference.tolist(), c.index, c.phase, c.cycle_time, sup.fault_code, sup.fault_reason))
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("exhil")]
    return rows, lines


@pytest.mark.parametrize("law", ["fo-astsmc", "pid", "tsmc", "afsmc"])
def test_the_compiled_update_is_the_update_by_parts_tick_for_tick(law, caplog):
    runs = []
    with caplog.at_level(logging.INFO):
        for fused in (True, False):
            parts, table, period, delay = _parts("bench", law)
            assert update_for(parts.core.controller) is not None           # a shipped law: compiled
            times, positions = _ticks(table, period, delay)
            n = min(len(times), 6000)
            ev = _events(n, int(round(delay / period)) + 1)
            runs.append(_run(parts, times[:n], positions[:n], ev, fused, caplog))
    (rows_f, lines_f), (rows_p, lines_p) = runs
    assert len(rows_f) == len(rows_p)
    for k, (a, b) in enumerate(zip(rows_f, rows_p)):
        assert a == b, (k, a, b)
    k0 = int(round(delay / period)) + 1
    assert sum(r[0] for r in rows_f[:k0 + 2500]) > 2000         # the law drove the cycle
    assert rows_f[k0 + 2500][11] == 15 and rows_f[k0 + 2700][11] == 0 and rows_f[-1][11] == 1, \
        [rows_f[k][11:] for k in (k0 + 2500, k0 + 2700, len(rows_f) - 1)]   # E-stop, RESET, sensor timeout
    assert not any(r[0] for r in rows_f[k0 + 2500:])            # neutral from the E-stop on
    assert lines_f == lines_p and len(lines_f) >= 4, lines_f


def test_a_subclass_with_an_update_of_its_own_goes_through_the_parts():
    parts, *_ = _parts("bench", "fo-astsmc")

    class Subclassed(type(parts.core.controller)):
        def update(self, error):                     # an update of its own: its Python methods are ticked
            return super().update(error)

    assert update_for(parts.core.controller) is not None
    assert update_for(Subclassed.__new__(Subclassed)) is None
