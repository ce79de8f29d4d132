"""The realistic machine (machines/realistic.toml, picked with the profile `realistic`): every
non-ideality on, the paper's machine still the default.

Every controller completes S1 on it, over the bus in lockstep, with the gains tuned on it
(gains/realistic/), without a latched fault; and the bus-free simulation gives the same recording (the
paper's machine is checked the same way in test_closed_loop.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exhil_lib.machine import JOINTS, load_machine
from exhil_lib.profile import load_profile
from exhil.running.run import RunConfig, gain_set, resolve_profile, run_embedded_lockstep
from exhil.running.sim import simulate

pytestmark = pytest.mark.slow


def test_the_papers_machine_stays_the_default():
    assert load_profile().machine == "mini_excavator"
    assert load_machine().name == "mini-excavator"
    realistic = load_profile("realistic")
    assert realistic.machine == "realistic" and realistic.dbc_path == load_profile().dbc_path
    assert all(realistic.valves[j].deadband == 0.10 for j in JOINTS)
    assert load_machine("realistic").valves.overlap == 0.11      # close to its compensation, not equal


@pytest.mark.parametrize("controller", ["fo-astsmc", "tsmc", "afsmc", "pid"])
def test_the_realistic_profile_runs_every_controller_on_the_gains_tuned_on_its_machine(controller):
    assert load_profile("realistic").gains == "realistic"
    assert gain_set(RunConfig(controller=controller, profile="realistic")) == f"realistic/{controller}"
    assert gain_set(RunConfig(controller=controller)) == controller            # the paper's machine: gains/
    text = (Path(__file__).resolve().parents[1] / "gains" / "realistic" / f"{controller}.toml").read_text()
    assert "on profile realistic's machine, budget 200 closed-loop runs" in text   # the same budget for all
    # without the feedforward nothing was tuned on the realistic machine: the paper's machine's set
    assert gain_set(RunConfig(controller=controller, profile="realistic", feedforward="none")) == \
        f"no-feedforward/{controller}"


@pytest.mark.parametrize("controller", ["fo-astsmc", "tsmc", "afsmc", "pid"])
def test_every_controller_completes_s1_on_the_realistic_machine_without_a_fault(controller):
    cfg = RunConfig(scenario="s1", controller=controller, profile="realistic")
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, resolve_profile(cfg))
    loop = gateway.loop_summary(clock)
    assert gateway.sequencer.cycle_done and not gateway.sequencer.cycle_aborted
    assert loop["faults"]["latched"] == "NONE", loop["faults"]
    assert loop["neutral_ticks"] == 0
    m = gateway.metrics()
    assert m["samples"] == 22001
    # harder than the paper's machine: the same gains track better there
    paper = simulate(RunConfig(scenario="s1", controller=controller, gains=gain_set(cfg)))
    assert paper.metrics["average"]["rmse_mm"] < m["average"]["rmse_mm"]
    sim = simulate(cfg)
    for j in JOINTS:
        assert sim.metrics["joints"][j] == m["joints"][j]
    assert np.array_equal(sim.command, gateway.recording()["command"])
