"""The tick's update (pure, no I/O): from the supervisor's verdict to this tick's valve command.

    drive = Drive(supervisor, sequencer, interlock, core, strokes)
    drive.update(t, verdict, positions)       # then drive.command, .reference, .index, .cycle_time

The valves follow the controller (or a jog, which replaces its command) only while the verdict allows
it and a START armed the gateway; otherwise the command is neutral. When driving begins, or resumes
after a pause, the reference is where the machine stands (the sequencer's hold) and the controller
starts over from that error, so nothing winds up while the valves were neutral. A non-finite command
is a fault, and neutral. The gateway node and the bus-free simulation (exhil/running/sim.py) both tick this.
"""

from __future__ import annotations

import math

import numpy as np


class Drive:
    def __init__(self, supervisor, sequencer, interlock, core, strokes: np.ndarray):
        self.supervisor = supervisor
        self.sequencer = sequencer
        self.interlock = interlock
        self.core = core
        self.strokes = strokes
        self.jog = None                 # a JogRequest (gateway/jog.py) drives instead of the controller
        self.driving = False            # the valves followed the controller (or the jog) this tick
        self.neutral = np.zeros(3)
        self.neutral.flags.writeable = False      # the command of every neutral tick, shared
        self.command = self.neutral     # this tick's command, normalised -1 .. 1
        self.reference = np.zeros(3)    # this tick's reference, m
        self.ref_velocity = [0.0, 0.0, 0.0]
        self.index = 0                  # this tick's row of the cycle table
        self.cycle_time = 0.0           # s into the cycle (0 outside one)
        self._zero3 = [0.0, 0.0, 0.0]

    @property
    def reported_cycle_time(self) -> float:
        """The cycle time the status frame carries: this tick's while a cycle runs, else 0."""
        return self.cycle_time if self.sequencer.phase == "cycle" else 0.0

    def update(self, t: float, verdict, positions: np.ndarray) -> bool:
        """This tick's reference and command; True if the valves follow it (False: neutral)."""
        interlock, sequencer = self.interlock, self.sequencer
        interlock.update(t, verdict)
        interlock.begin_if_due(t, verdict, positions)
        ref, ref_velocity, self.index, self.cycle_time = sequencer.reference(t)
        if verdict.drive and (interlock.armed or self.jog is not None):
            if not self.driving:
                held = sequencer.hold_here(positions)      # start (or resume) where it stands
                if held is not None:
                    ref, ref_velocity = held
                error = ref - positions
                self.core.begin(error)
                self.driving = True
            else:
                error = ref - positions
            command = self.core.command(ref_velocity, error)
            if self.jog is not None:
                command = self.core.output.apply(self.jog.command(t, positions, self.strokes), self._zero3)
            if not math.isfinite(command[0] + command[1] + command[2]):   # |command| <= 1, or NaN
                self.supervisor.nonfinite_output(t)
                command = self.neutral
                self.driving = False
        else:
            self.driving = False
            command = self.neutral
        self.command, self.reference, self.ref_velocity = command, ref, ref_velocity
        return self.driving
