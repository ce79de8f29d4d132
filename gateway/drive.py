"""The tick's update (pure, no I/O): from the supervisor's verdict to this tick's valve command.

    drive = Drive(supervisor, sequencer, interlock, core, strokes)
    drive.update(t, verdict, positions)       # then its record drive.out (gateway/records.py DriveCommand):
                                              # .command, .reference, .index, .cycle_time, .driving

The valves follow the controller (or a jog, which replaces its command) only while the verdict allows
it and a START armed the gateway; otherwise the command is neutral. When driving begins, or resumes
after a pause, the reference is where the machine stands (the sequencer's hold) and the controller
starts over from that error, so nothing winds up while the valves were neutral. A non-finite command
is a fault, and neutral. The gateway node and the bus-free simulation (exhil/running/sim.py) both tick this.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.records import DriveCommand


class Drive:
    def __init__(self, supervisor, sequencer, interlock, core, strokes: np.ndarray):
        self.supervisor = supervisor
        self.sequencer = sequencer
        self.interlock = interlock
        self.core = core
        self.strokes = strokes
        self.jog = None                 # a JogRequest (gateway/jog.py) drives instead of the controller
        self.neutral = np.zeros(3)
        self.neutral.flags.writeable = False      # the command of every neutral tick, shared
        self.out = DriveCommand(self.neutral)     # this tick's decision, the record the others read
        self._zero3 = [0.0, 0.0, 0.0]

    def update(self, t: float, verdict, positions: np.ndarray) -> bool:
        """This tick's reference and command; True if the valves follow it (False: neutral)."""
        interlock, sequencer, out = self.interlock, self.sequencer, self.out
        interlock.update(t, verdict)
        interlock.begin_if_due(t, verdict, positions)
        ref, ref_velocity, out.index, cycle_time = sequencer.reference(t)
        driving = out.driving
        if verdict.may_move and (interlock.armed or self.jog is not None):
            if not driving:
                held = sequencer.hold_here(positions)      # start (or resume) where it stands
                if held is not None:
                    ref, ref_velocity = held
                error = ref - positions
                self.core.begin(error)
                driving = True
            else:
                error = ref - positions
            command = self.core.command(ref_velocity, error)
            if self.jog is not None:
                command = self.core.output.apply(self.jog.command(t, positions, self.strokes), self._zero3)
            if not math.isfinite(command[0] + command[1] + command[2]):   # |command| <= 1, or NaN
                self.supervisor.nonfinite_output(t)
                command = self.neutral
                driving = False
        else:
            driving = False
            command = self.neutral
        phase = sequencer.phase
        out.command, out.reference, out.ref_velocity, out.driving, out.phase, out.cycle_time = \
            command, ref, ref_velocity, driving, phase, cycle_time
        out.reported_cycle_time = cycle_time if phase == "cycle" else 0.0
        return driving
