"""The drive chain's numba kernels (gateway/drive.py, interlock.py, sequencer.py, feedforward.py; issue 24)
where no other test pins them: the approach to the start pose equals the readable quintic of
exhil_lib/trajectory.py bit for bit (a lockstep run starts at the start pose and never approaches), the
events the kernels leave come out as the same log lines and callback as before, and the kernels called
from a compiled loop (as the bus-free simulation calls them) give the same records as Drive.update from
Python. About 2 s (the parts are built as the simulation builds them)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from numba import njit

from exhil.benchmarks.drive import _feed, _parts, _ticks
from gateway.drive import drive_begin, drive_finish
from gateway.drive_state import DV_COMMAND, DV_ERROR, DV_REFERENCE
from gateway.sequencer import Approach, CycleTable, Sequencer


def _table(n: int = 200, period: float = 0.001) -> CycleTable:
    s = np.linspace(0.0, 1.0, n)[:, None]
    position = np.ascontiguousarray(np.array([0.30, 0.45, 0.20]) + 0.05 * s * np.array([1.0, -1.0, 0.5]))
    return CycleTable(position, np.ascontiguousarray(np.gradient(position, period, axis=0)), period)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_approach_is_the_quintic_of_the_trajectory_module_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    table = _table()
    seq = Sequencer(table, start_delay=0.0)
    start = table.position[0] + rng.uniform(-0.2, 0.2, 3)
    t0 = float(rng.uniform(0.1, 5.0))
    seq.start(t0, start)
    expected = Approach(start.copy(), table.position[0], t0)
    assert seq.phase == "approach"
    for t in np.linspace(t0, expected.t_end - 1e-6, 257).tolist():
        ref, ref_velocity, i, cycle_time = seq.reference(t)
        p, v = expected.at(t)
        assert np.array_equal(ref, p) and np.array_equal(ref_velocity, v) and (i, cycle_time) == (0, 0.0), t
    ref, _, i, _ = seq.reference(expected.t_end)            # the approach's end: the cycle begins
    assert seq.phase == "cycle" and seq.cycle_start == expected.t_end and np.array_equal(ref, table.position[0])


def test_a_start_within_the_tolerance_begins_the_cycle_at_once():
    table = _table()
    seq = Sequencer(table, start_delay=0.0)
    seq.start(1.0, table.position[0] + 0.0015)
    assert seq.phase == "cycle" and seq.cycle_start == 1.0 and seq.cycle_aborted is None


def test_the_kernels_events_are_the_log_lines_and_the_callback_of_before(caplog):
    parts, table, period, delay = _parts("bench", "fo-astsmc")
    begun = []
    parts.sequencer.on_cycle_begin = lambda: begun.append(parts.sequencer.phase)
    times, positions = _ticks(table, period, delay)
    with caplog.at_level(logging.INFO, logger="exhil.gateway"):
        for k, t in enumerate(times.tolist()):
            _feed(parts, k, t, positions)
            parts.update(t, 0.0, True, False)
        parts.on_ecu_reset(times[-1] + period)
    lines = [r.getMessage() for r in caplog.records if r.name == "exhil.gateway"]
    assert lines[0] == "START 1 seen at t=0.000 s: the valves may move", lines
    assert lines[1].startswith("dig cycle started at t=") and lines[2].startswith("dig cycle finished at t="), lines
    assert lines[3] == f"valves to neutral at t={times[-1] + period:.3f} s until a new START: ECU reset", lines
    assert begun == ["cycle"] and parts.interlock.disarmed_why == "ECU reset"


def test_a_fault_aborts_the_cycle_with_its_name_and_reason():
    parts, table, period, delay = _parts("bench", "fo-astsmc")
    times, positions = _ticks(table, period, delay)
    for k, t in enumerate(times[:500].tolist()):
        _feed(parts, k, t, positions)
        parts.update(t, 0.0, True, False)
    assert parts.sequencer.phase == "cycle"
    t = float(times[500])
    parts.update(t, 0.0, True, True)                          # an E-stop
    assert parts.sequencer.phase == "hold" and not parts.command.driving
    why = f"{parts.verdict.fault.name}: {parts.verdict.reason}"
    assert parts.sequencer.cycle_aborted == why and parts.interlock.disarmed_why == why and not parts.interlock.armed


class _PLaw:
    """A proportional law in Python, the same arithmetic as the compiled loop's below."""

    def __init__(self, gain):
        self.gain, self.out = gain, np.zeros(3)

    def reset(self, error0):
        pass

    def update(self, error):
        for i in range(3):
            self.out[i] = self.gain[i] * error[i]
        return self.out


@njit
def _compiled_run(state, gain, times, positions, feedback, commands, references):
    for k in range(times.shape[0]):
        code = drive_begin(state, times[k], True, 0, True, positions[k])
        if code:
            error = state[2][DV_ERROR]
            for i in range(3):
                feedback[i] = gain[i] * error[i]
            drive_finish(state, feedback)
        commands[k] = state[2][DV_COMMAND]
        references[k] = state[2][DV_REFERENCE]


def test_the_kernels_from_a_compiled_loop_give_the_records_of_drive_update_from_python():
    parts, table, period, delay = _parts("bench", "fo-astsmc")
    gain = np.array([20.0, 15.0, 10.0])
    parts.core.controller = _PLaw(gain)
    fresh = tuple(a.copy() for a in parts.drive.kernel_state)
    times, positions = _ticks(table, period, delay)
    n = 3000
    commands, references = np.zeros((n, 3)), np.zeros((n, 3))
    for k, t in enumerate(times[:n].tolist()):
        _feed(parts, k, t, positions)
        parts.update(t, 0.0, True, False)
        commands[k], references[k] = parts.command.command, parts.command.reference
    c_commands, c_references = np.zeros((n, 3)), np.zeros((n, 3))
    _compiled_run(fresh, gain, times[:n], positions[:n], np.zeros(3), c_commands, c_references)
    assert parts.sequencer.phase == "cycle" and np.any(commands != 0.0)
    assert np.array_equal(commands, c_commands) and np.array_equal(references, c_references)
