"""The lifecycle model test (issue 9): random sequences of operator requests (two terminals), node kills,
graceful stops, restarts, late joins and pauses, with plant, ECU and gateway in separate processes on a
real bus (udp_multicast, one group per sequence), judged after every step from the frames a second
listener recorded (exhil/judging/judge.py: Invariants).

hypothesis drives it as a RuleBasedStateMachine: LIFECYCLE_SEQUENCES (default 200) sequences of at least
20 steps each. The data is derandomised, so CI runs the same sequences every time (set
EXHIL_LIFECYCLE_EXPLORE=1 to draw new ones). A failing sequence is shrunk and kept as a named regression in
exhil.judging.lifecycle.LIFECYCLE_CASES, which the second test runs.
"""

from __future__ import annotations

import itertools
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test

import can

from dbc.codec import BusContract, choice_table
from exhil.judging.judge import MARKER_ID, NODES, Event, Invariants
from exhil.running.launch import WarmLauncher
from exhil.judging.lifecycle import ACTIONS, LIFECYCLE_CASES, RECORDING_RETRIES, LifecycleRig, run_steps, start_all
from exhil_lib.frames import CanFrame
from exhil_lib.profile import load_profile

SEQUENCES = int(os.environ.get("LIFECYCLE_SEQUENCES", "200"))
STEPS = 20
_groups = itertools.count(1)


def _bus() -> str:
    n = next(_groups)
    return f"udp_multicast:239.74.{190 + n // 250}.{n % 250 + 1}:{45000 + n % 2000}"


@pytest.fixture(scope="module")
def launcher():
    lau = WarmLauncher()
    yield lau
    lau.close()


# one step of a machine's life; requests are the common case
requests = st.tuples(st.just("request"), st.sampled_from(ACTIONS), st.sampled_from("AB"))
STEP = st.one_of(
    requests, requests, requests, requests,
    st.tuples(st.sampled_from(["kill", "stop", "start"]), st.sampled_from(NODES)),
    st.tuples(st.just("start"), st.sampled_from(NODES)),
    # a pause longer than the relaxed sensor timeout (0.15 s) trips it; the shorter ones do not
    st.tuples(st.just("pause"), st.sampled_from(NODES), st.sampled_from([0.01, 0.05, 0.2])),
    st.tuples(st.just("wait"), st.sampled_from([0.01, 0.05, 0.12])),
)


def _state_machine(launcher, work: Path, log: list):
    class Lifecycle(RuleBasedStateMachine):
        def __init__(self):
            super().__init__()
            self.rig = LifecycleRig(launcher, Path(tempfile.mkdtemp(dir=work)), _bus())
            self.steps = []
            start_all(self.rig)

        @rule(step=STEP)
        def one_step(self, step):
            self.steps.append(step)
            run_steps(self.rig, [step])

        @invariant()
        def invariants_hold(self):
            problems = self.rig.check()
            assert not problems, "\n".join(problems) + f"\nsteps: {self.steps}"

        def teardown(self):
            problems = self.rig.close()
            log.append(len(self.steps))
            assert not problems, "\n".join(problems) + f"\nsteps: {self.steps}"

    return Lifecycle


@pytest.mark.slow
@pytest.mark.beside_vcan         # hil_tests/run runs it while the vcan session runs
def test_random_sequences_keep_every_invariant(launcher, tmp_path):
    lengths: list[int] = []
    explore = os.environ.get("EXHIL_LIFECYCLE_EXPLORE") == "1"
    run_state_machine_as_test(
        _state_machine(launcher, tmp_path, lengths),
        settings=settings(max_examples=SEQUENCES + 5, stateful_step_count=STEPS, deadline=None, database=None,
                          derandomize=not explore, suppress_health_check=list(HealthCheck), print_blob=True),
        _min_steps=STEPS)
    # hypothesis may cut an odd example short: count the whole ones
    whole = sum(n >= STEPS for n in lengths)
    assert whole >= SEQUENCES, f"{whole} sequences of {STEPS} steps or more, of {len(lengths)} run"


# ---------------------------------------------------------------------------- named sequences
# The sequences the issue describes, and the ones that failed while this was built (an E-stop acted on 3
# valve frames late by a real-time loop that read the bus in a second thread; a RESET in AUTO mid-cycle),
# kept as regressions: exhil.judging.lifecycle.LIFECYCLE_CASES.
@pytest.mark.slow
@pytest.mark.beside_vcan
@pytest.mark.parametrize("case", LIFECYCLE_CASES, ids=lambda c: c.name)
def test_named_sequences(launcher, tmp_path, case):
    for attempt in range(1 + RECORDING_RETRIES):        # a recording that lost frames is not judged: again
        rig = LifecycleRig(launcher, tmp_path / f"run{attempt}", _bus())
        start_all(rig)
        run_steps(rig, case.steps)
        problems = rig.close()
        if not rig.recording_lost:
            break
    assert not problems, "\n".join(problems)
    assert rig.refused() == []


# ---------------------------------------------------------------------------- the judge itself
ECU_ROLES = ["ecu.mode", "ecu.enable", "ecu.estop", "ecu.gateway_alive", "ecu.reset_seq", "ecu.cycle_seq",
             "ecu.cycle_request", "ecu.request_code", "ecu.request_counter", "ecu.request_result"]


def _judged(script) -> list[str]:
    """Feed Invariants a recording made of `script`: ("status", mode, echoed request, its counter, result)
    for an ECU status frame, ("request", name) for a frame of the terminal's client (its counter from 0)."""
    contract = BusContract.from_profile(load_profile("bench"))
    terminal = BusContract.from_profile(load_profile("bench"))      # a client of its own: its own counter
    modes, requests = choice_table(contract, "ecu.mode"), choice_table(contract, "bench.request")
    results = choice_table(contract, "ecu.request_result")
    ecu = contract.encoder(ECU_ROLES, CanFrame.build)
    client = terminal.encoder(["bench.request", "bench.argument"], CanFrame.build)
    inv = Invariants(contract)
    frames = [can.Message(arbitration_id=MARKER_ID, data=(1).to_bytes(4, "little"), is_extended_id=False)]
    for kind, *a in script:
        if kind == "status":
            mode, echoed, counter, result = a
            frames += ecu([modes[mode], 0, int(mode == "ESTOP"), 1, 0, 0, 0, requests[echoed], counter, results[result]])
        else:
            frames += client([requests[a[0]], 0])
    for k, msg in enumerate(frames):
        msg.timestamp = 0.01 * k
    inv.feed([(m.timestamp, m) for m in frames], [Event(1, "start", "ecu", incarnation=1)])
    return inv.violations


def test_a_reset_the_ecu_answers_as_too_soon_is_judged_by_the_clients_next_frame():
    """The client's first RESET after another terminal's E-stop (within 100 ms) is too soon for the ECU,
    which says so on the bus; the client sends it again with counter 1 once the spacing has passed. However
    long that takes (4 status frames here: a loaded host), the RESET to honour is the second. (Its ancestor,
    a RESET taken for a repetition of the E-stop, was seen in CI beside the vcan session.)"""
    estop = ("status", "ESTOP", "ESTOP", 0, "DONE")
    ignored = ("status", "ESTOP", "RESET", 0, "REFUSED_TOO_SOON")
    assert _judged([estop, ("request", "RESET"), ignored, ignored, ignored, ignored, ("request", "RESET"),
                    ("status", "OFF", "RESET", 1, "DONE")]) == []


def test_a_reset_the_ecu_neither_honours_nor_answers_is_a_violation():
    estop = ("status", "ESTOP", "ESTOP", 0, "DONE")
    assert _judged([estop, ("request", "RESET"), estop, estop, estop, estop]) == [
        "step 1: a RESET after an E-stop that the ECU did not honour (3 status frames later it still reports ESTOP)"]
    # answered as too soon, but another frame (counter 3, not this one's 0): still not honoured
    other = ("status", "ESTOP", "RESET", 3, "REFUSED_TOO_SOON")
    assert len(_judged([estop, ("request", "RESET"), other, other, other, other])) == 1


def test_a_request_the_ecu_refused_because_the_gateway_fell_silent_is_not_held_against_it():
    """On a host that starves the gateway for its heartbeat timeout, the ECU leaves AUTO (as it must) and
    refuses the next START; the recording shows the silence, so the refusal is the right answer, not a
    failure of the sequence. A refusal with the gateway heard all along still is one."""
    contract = BusContract.from_profile(load_profile("bench"))
    status = contract.encoder(["gateway.state", "gateway.fault"], CanFrame.build)
    inv = Invariants(contract, heartbeat_timeout=0.2)
    frames = []
    for step, gap in ((1, 0.01), (2, 0.01), (3, 0.35), (4, 0.01)):
        frames.append(can.Message(arbitration_id=MARKER_ID, data=step.to_bytes(4, "little"), is_extended_id=False))
        for k in range(3):
            frames += status([1, 0])
            frames[-1].timestamp = (frames[-2].timestamp if len(frames) > 1 else 0.0) + (gap if k == 0 else 0.01)
    for m in frames:
        if m.arbitration_id == MARKER_ID:
            m.timestamp = frames[frames.index(m) - 1].timestamp if frames.index(m) else 0.0
    events = [Event(1, "start", "gateway", incarnation=1)] + [Event(s, "request", "ecu", "A:start") for s in (2, 3, 4)]
    inv.feed([(m.timestamp, m) for m in frames], events)
    assert [s for s, _ in inv.gateway_silences] == [3]
    assert inv.gateway_fell_silent(3) and inv.gateway_fell_silent(4) and not inv.gateway_fell_silent(1)
