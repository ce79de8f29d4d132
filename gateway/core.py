"""One period of the gateway's control math, with no I/O: the part the bus-free simulation shares.

    core = ControlCore(controller, feedforward, output_stage)
    core.begin(error)                          # (re)start driving: controller reset with the error
    command = core.command(ref_velocity, error)

error (reference - measured) -> controller feedback + shared feedforward of the reference velocity ->
valve output stage (deadband compensation, limits, wiring sign). The drive's kernels (gateway/drive.py
drive_finish) do the same on the tick's path; `feedforward_command` is theirs (a view of the drive's state)
once a Drive holds this core.
"""

from __future__ import annotations

import numpy as np


class ControlCore:
    def __init__(self, controller, feedforward, output):
        self.controller = controller
        self.feedforward = feedforward
        self.output = output
        self.feedback = np.zeros(3)
        self._feedforward_command = np.zeros(3)   # the shared feedforward of the last command

    @property
    def feedforward_command(self) -> np.ndarray:
        """The shared feedforward of the last command (3,)."""
        return self._feedforward_command

    def begin(self, error: np.ndarray) -> None:
        self.controller.reset(error)

    def command(self, ref_velocity, error: np.ndarray) -> np.ndarray:
        self.feedback = self.controller.update(error)
        self._feedforward_command[:] = ff = self.feedforward.command(ref_velocity)
        return self.output.apply(ff, self.feedback)
