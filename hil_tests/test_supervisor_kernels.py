"""The supervisor's compiled checks (gateway/supervisor.py) report what its Python rules did: for a fault
of each kind a kernel raises, the latched fault, its joint, the reason's text, its time, the history, the
counts, the log line and the verdict, equal to what the code before the kernels gave (the expected values
below were printed by it, 55aeb68's gateway/supervisor.py, on these same inputs); a fault found in Python and
one found in a kernel share one latch; a compiled loop that calls the kernels itself gets the same text when
the wrapper collects; the E2E counter check's kernel (dbc/e2e.py) as the Python rule. No test elsewhere pins
the reason texts. About 2 s (the kernels load from numba's cache)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from numba import njit

from dbc.e2e import SequenceChecker, SequenceStatus, sequence_check
from exhil_lib.profile import load_profile
from gateway.supervisor import (Limits, Supervisor, supervisor_evaluate, supervisor_fault_code,
                                supervisor_may_move, supervisor_on_position_value)

STROKES = np.array([0.59, 0.67, 0.62])


def new():
    return Supervisor(load_profile("bench").timing, STROKES, Limits())


def seen(s, t=0.0, values=(0.1, 0.2, 0.3)):
    for i, v in enumerate(values):
        s.on_position_value(i, v, 0, t)


def tick(s, now, times=None, command=None, **kw):
    pos = [0.1, 0.2, 0.3]
    times = [now] * 3 if times is None else times
    args = dict(ecu_age=0.0, ecu_enabled=True, estop=False, overruns=0)
    args.update(kw)
    return s.evaluate(now, pos, times, last_command=command, **args)


def sensor_status(s):
    s.on_position_value(1, 0.1, 3, 0.25)


def out_of_range(s):
    s.on_position_value(2, 0.7, 0, 0.5)


def out_of_range_nan(s):
    s.on_position_value(0, math.nan, 0, 0.5)


def implausible_rate(s):
    s.on_position_value(0, 0.1, 0, 0.0)
    s.on_position_value(0, 0.10345, 0, 0.0017)


def noise(s):
    for k in range(30):
        s.on_position_value(1, 0.1 + (0.0004 if k % 2 else 0.0), 0, k * 0.001)


def repeated(s):
    s.position_counter_ok(2, SequenceStatus.REPEATED, 7, 0.125)


def jumped(s):
    s.position_counter_ok(0, SequenceStatus.WRONG_SEQUENCE, 11, 0.125)


def timeout(s):
    seen(s)
    tick(s, 0.5, times=[0.5, 0.5, 0.4123])


def never_received(s):
    seen(s)
    tick(s, 0.002, times=[0.002, -math.inf, 0.002])


def frozen(s):
    seen(s)
    cmd = np.array([0.0, -0.4321, 0.0])
    for k in range(400):
        tick(s, k * 0.001, command=cmd)


def overruns(s):
    seen(s)
    tick(s, 0.001, overruns=2)
    tick(s, 0.002, overruns=2)
    tick(s, 0.003, overruns=4)
    tick(s, 0.004, overruns=80)


def estop(s):
    seen(s)
    tick(s, 0.003, estop=True)


def heartbeat(s):
    seen(s)
    tick(s, 0.001)
    tick(s, 0.002, ecu_age=0.4734)


def nonfinite(s):
    s.nonfinite_output(0.0625)


def python_then_kernel(s):
    s.foreign_sender(0x123, 0.01)
    s.on_position_value(2, 0.7, 0, 0.02)
    tick(s, 0.03)


def kernel_then_python_reset(s):
    s.on_position_value(2, 0.7, 0, 0.02)
    s.reset(0.04)
    s.bad_position_frame(1, 1, 0x101, 0.05)


SCENARIOS = [sensor_status, out_of_range, out_of_range_nan, implausible_rate, noise, repeated, jumped, timeout,
             never_received, frozen, overruns, estop, heartbeat, nonfinite, python_then_kernel,
             kernel_then_python_reset]



# printed by the code before the kernels: (fault, joint, reason, time, history, counts, verdict's fault,
# joint, reason, may_move) after the scenario and one more tick at t = 1 s; then the log lines
EXPECTED = {
    'sensor_status': ('SENSOR_STATUS', 2, 'arm sensor reports status 3', 0.25, [(0.25, 'SENSOR_STATUS', 2, 'arm sensor reports status 3')], {'SENSOR_STATUS': 1}, 'SENSOR_STATUS', 2, 'arm sensor reports status 3', False),
    'out_of_range': ('OUT_OF_RANGE', 3, 'bucket position 700.00 mm outside 0..620 mm', 0.5, [(0.5, 'OUT_OF_RANGE', 3, 'bucket position 700.00 mm outside 0..620 mm')], {'OUT_OF_RANGE': 1}, 'OUT_OF_RANGE', 3, 'bucket position 700.00 mm outside 0..620 mm', False),
    'out_of_range_nan': ('OUT_OF_RANGE', 1, 'boom position nan mm outside 0..590 mm', 0.5, [(0.5, 'OUT_OF_RANGE', 1, 'boom position nan mm outside 0..590 mm')], {'OUT_OF_RANGE': 1}, 'OUT_OF_RANGE', 1, 'boom position nan mm outside 0..590 mm', False),
    'implausible_rate': ('IMPLAUSIBLE_RATE', 1, 'boom position jumped 3.45 mm in 1.7 ms', 0.0017, [(0.0017, 'IMPLAUSIBLE_RATE', 1, 'boom position jumped 3.45 mm in 1.7 ms')], {'IMPLAUSIBLE_RATE': 1}, 'IMPLAUSIBLE_RATE', 1, 'boom position jumped 3.45 mm in 1.7 ms', False),
    'noise': ('SENSOR_NOISE', 2, 'arm position noise: second difference 0.800 mm RMS over 20 samples (limit 0.250 mm)', 0.022, [(0.022, 'SENSOR_NOISE', 2, 'arm position noise: second difference 0.800 mm RMS over 20 samples (limit 0.250 mm)')], {'SENSOR_NOISE': 8}, 'SENSOR_NOISE', 2, 'arm position noise: second difference 0.800 mm RMS over 20 samples (limit 0.250 mm)', False),
    'repeated': ('E2E_REPEATED', 3, 'bucket position: counter 7 repeated', 0.125, [(0.125, 'E2E_REPEATED', 3, 'bucket position: counter 7 repeated')], {'E2E_REPEATED': 1}, 'E2E_REPEATED', 3, 'bucket position: counter 7 repeated', False),
    'jumped': ('E2E_SEQUENCE', 1, 'boom position: counter jumped to 11', 0.125, [(0.125, 'E2E_SEQUENCE', 1, 'boom position: counter jumped to 11')], {'E2E_SEQUENCE': 1}, 'E2E_SEQUENCE', 1, 'boom position: counter jumped to 11', False),
    'timeout': ('SENSOR_TIMEOUT', 3, 'bucket position is 87.7 ms old (limit 50.0 ms)', 0.5, [(0.5, 'SENSOR_TIMEOUT', 3, 'bucket position is 87.7 ms old (limit 50.0 ms)')], {'SENSOR_TIMEOUT': 1}, 'SENSOR_TIMEOUT', 3, 'bucket position is 87.7 ms old (limit 50.0 ms)', False),
    'never_received': ('SENSOR_TIMEOUT', 2, 'arm position never received', 0.002, [(0.002, 'SENSOR_TIMEOUT', 2, 'arm position never received')], {'SENSOR_TIMEOUT': 1}, 'SENSOR_TIMEOUT', 2, 'arm position never received', False),
    'frozen': ('FROZEN_SENSOR', 2, 'arm position unchanged for 250 ms while its valve is driven at -0.43', 0.25, [(0.25, 'FROZEN_SENSOR', 2, 'arm position unchanged for 250 ms while its valve is driven at -0.43')], {'FROZEN_SENSOR': 150}, 'FROZEN_SENSOR', 2, 'arm position unchanged for 250 ms while its valve is driven at -0.43', False),
    'overruns': ('OVERRUN_STREAK', 0, '78 loop overruns in a row', 0.004, [(0.004, 'OVERRUN_STREAK', 0, '78 loop overruns in a row')], {'OVERRUN_STREAK': 1}, 'OVERRUN_STREAK', 0, '78 loop overruns in a row', False),
    'estop': ('ESTOP', 0, 'E-stop from the ECU', 0.003, [(0.003, 'ESTOP', 0, 'E-stop from the ECU')], {'ESTOP': 1}, 'ESTOP', 0, 'E-stop from the ECU', False),
    'heartbeat': ('ECU_HEARTBEAT_LOST', 0, 'ECU heartbeat is 473 ms old (limit 200 ms)', 0.002, [(0.002, 'ECU_HEARTBEAT_LOST', 0, 'ECU heartbeat is 473 ms old (limit 200 ms)')], {'ECU_HEARTBEAT_LOST': 1}, 'ECU_HEARTBEAT_LOST', 0, 'ECU heartbeat is 473 ms old (limit 200 ms)', False),
    'nonfinite': ('NONFINITE_OUTPUT', 0, 'controller output is not finite', 0.0625, [(0.0625, 'NONFINITE_OUTPUT', 0, 'controller output is not finite')], {'NONFINITE_OUTPUT': 1}, 'NONFINITE_OUTPUT', 0, 'controller output is not finite', False),
    'python_then_kernel': ('FOREIGN_SENDER', 0, "a frame on the gateway's own identifier 0x123 that it did not send (another sender on the bus)", 0.01, [(0.01, 'FOREIGN_SENDER', 0, "a frame on the gateway's own identifier 0x123 that it did not send (another sender on the bus)")], {'FOREIGN_SENDER': 1, 'OUT_OF_RANGE': 1}, 'FOREIGN_SENDER', 0, "a frame on the gateway's own identifier 0x123 that it did not send (another sender on the bus)", False),
    'kernel_then_python_reset': ('E2E_CRC', 2, 'arm position frame 0x101: CRC mismatch', 0.05, [(0.02, 'OUT_OF_RANGE', 3, 'bucket position 700.00 mm outside 0..620 mm'), (0.05, 'E2E_CRC', 2, 'arm position frame 0x101: CRC mismatch')], {'OUT_OF_RANGE': 1, 'E2E_CRC': 1}, 'E2E_CRC', 2, 'arm position frame 0x101: CRC mismatch', False),
}
LOG = {
    'sensor_status': ['FAULT SENSOR_STATUS (arm) at t=0.250 s: arm sensor reports status 3 -> valves to neutral, latched until ECU reset'],
    'out_of_range': ['FAULT OUT_OF_RANGE (bucket) at t=0.500 s: bucket position 700.00 mm outside 0..620 mm -> valves to neutral, latched until ECU reset'],
    'out_of_range_nan': ['FAULT OUT_OF_RANGE (boom) at t=0.500 s: boom position nan mm outside 0..590 mm -> valves to neutral, latched until ECU reset'],
    'implausible_rate': ['FAULT IMPLAUSIBLE_RATE (boom) at t=0.002 s: boom position jumped 3.45 mm in 1.7 ms -> valves to neutral, latched until ECU reset'],
    'noise': ['FAULT SENSOR_NOISE (arm) at t=0.022 s: arm position noise: second difference 0.800 mm RMS over 20 samples (limit 0.250 mm) -> valves to neutral, latched until ECU reset'],
    'repeated': ['FAULT E2E_REPEATED (bucket) at t=0.125 s: bucket position: counter 7 repeated -> valves to neutral, latched until ECU reset'],
    'jumped': ['FAULT E2E_SEQUENCE (boom) at t=0.125 s: boom position: counter jumped to 11 -> valves to neutral, latched until ECU reset'],
    'timeout': ['FAULT SENSOR_TIMEOUT (bucket) at t=0.500 s: bucket position is 87.7 ms old (limit 50.0 ms) -> valves to neutral, latched until ECU reset'],
    'never_received': ['FAULT SENSOR_TIMEOUT (arm) at t=0.002 s: arm position never received -> valves to neutral, latched until ECU reset'],
    'frozen': ['FAULT FROZEN_SENSOR (arm) at t=0.250 s: arm position unchanged for 250 ms while its valve is driven at -0.43 -> valves to neutral, latched until ECU reset'],
    'overruns': ['FAULT OVERRUN_STREAK (machine) at t=0.004 s: 78 loop overruns in a row -> valves to neutral, latched until ECU reset'],
    'estop': ['FAULT ESTOP (machine) at t=0.003 s: E-stop from the ECU -> valves to neutral, latched until ECU reset'],
    'heartbeat': ['FAULT ECU_HEARTBEAT_LOST (machine) at t=0.002 s: ECU heartbeat is 473 ms old (limit 200 ms) -> valves to neutral, latched until ECU reset'],
    'nonfinite': ['FAULT NONFINITE_OUTPUT (machine) at t=0.062 s: controller output is not finite -> valves to neutral, latched until ECU reset'],
    'python_then_kernel': ["FAULT FOREIGN_SENDER (machine) at t=0.010 s: a frame on the gateway's own identifier 0x123 that it did not send (another sender on the bus) -> valves to neutral, latched until ECU reset"],
    'kernel_then_python_reset': ['FAULT OUT_OF_RANGE (bucket) at t=0.020 s: bucket position 700.00 mm outside 0..620 mm -> valves to neutral, latched until ECU reset', 'fault OUT_OF_RANGE cleared by ECU reset at t=0.040 s', 'FAULT E2E_CRC (arm) at t=0.050 s: arm position frame 0x101: CRC mismatch -> valves to neutral, latched until ECU reset'],
}


def run(scenario):
    s = new()
    scenario(s)
    v = tick(s, 1.0)
    return (s.fault.name, s.fault_joint, s.fault_reason, s.fault_time, s.history, s.counts, v.fault.name, v.joint,
            v.reason, v.may_move)


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda f: f.__name__)
def test_a_fault_raised_in_a_kernel_is_reported_as_before(scenario, caplog):
    caplog.set_level(logging.INFO, logger="exhil.gateway.supervisor")
    assert run(scenario) == EXPECTED[scenario.__name__]
    assert [r.getMessage() for r in caplog.records] == LOG[scenario.__name__]


@njit
def _noisy_then_frozen(state, positions, position_time, command):
    for k in range(400):
        now = k * 0.001
        supervisor_on_position_value(state, 1, 0.1 + (0.0004 if k % 2 else 0.0), 0, now)
        supervisor_on_position_value(state, 0, 0.1, 0, now)
        supervisor_on_position_value(state, 2, 0.3, 0, now)
        position_time[:] = now
        supervisor_evaluate(state, now, positions, position_time, 0.0, True, False, command, 0)
    return supervisor_fault_code(state), supervisor_may_move(state)


def test_a_compiled_loop_on_the_same_state_gets_the_same_report():
    """The lead's compiled simulation calls the kernels itself; the wrapper makes the text afterwards."""
    s = new()
    code, may_move = _noisy_then_frozen(s.kernel_state, np.array([0.1, 0.1, 0.3]), np.zeros(3),
                                        np.array([0.0, -0.4321, 0.0]))
    assert code == 16 and not may_move                  # SENSOR_NOISE, the first of the two
    v = s.current_verdict()
    assert (v.fault.name, v.joint, v.reason, v.may_move) == (
        "SENSOR_NOISE", 2, "arm position noise: second difference 0.800 mm RMS over 20 samples (limit 0.250 mm)",
        False)
    assert s.history == [(0.022, "SENSOR_NOISE", 2, v.reason)]
    assert s.counts["SENSOR_NOISE"] == 378


def _python_rule(modulo, max_delta, resync_after, frames):
    """The check as the Python rule was (55aeb68's SequenceChecker.check)."""
    last, last_time, out = None, -math.inf, []
    for counter, now in frames:
        prev, last = last, counter
        if now is not None:
            gap, last_time = now - last_time, now
            if resync_after is not None and gap > resync_after:
                out.append(SequenceStatus.INITIAL)
                continue
        if prev is None:
            out.append(SequenceStatus.INITIAL)
            continue
        delta = (counter - prev) % modulo
        out.append(SequenceStatus.REPEATED if delta == 0 else SequenceStatus.OK if delta == 1 else
                   SequenceStatus.OK_SOME_LOST if delta <= max_delta else SequenceStatus.WRONG_SEQUENCE)
    return out


@pytest.mark.parametrize("resync_after", [None, 0.0035])
@pytest.mark.parametrize("with_time", [True, False])
def test_the_counter_check_kernel_classifies_as_the_python_rule(resync_after, with_time):
    rng = np.random.default_rng(3)
    counters = np.cumsum(rng.choice([0, 1, 1, 1, 2, 3, 9, -1], 3000)) % 16
    times = np.cumsum(rng.choice([0.001, 0.001, 0.002, 0.005], 3000))
    frames = [(int(c), float(t) if with_time else None) for c, t in zip(counters, times)]
    seq = SequenceChecker(max_delta=2, resync_after=resync_after)
    got = [seq.check(c, t) for c, t in frames]
    assert got == _python_rule(16, 2, resync_after, frames)
    assert set(got) == set(SequenceStatus)              # every status, backwards steps among them
    assert sequence_check(seq.kernel_state, frames[-1][0], math.nan) == int(SequenceStatus.REPEATED)
    assert seq.last == frames[-1][0] and seq.resync_after == resync_after
