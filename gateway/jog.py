"""Bring-up: jog one cylinder a small, bounded amount (`exhil jog`); the gateway node applies it in
place of the controller's command, under every check of normal operation."""

from __future__ import annotations

import numpy as np

from exhil_lib.machine import JOINTS


class JogRequest:
    """Bring-up: one cylinder, a small bounded command, for a bounded time, under a dead man's handle.

    The command is clamped to +-limit; it stops (neutral) when the time is up, when the dead man's
    handle (`alive()`, e.g. the operator still holding a key) lets go, or when the cylinder comes within
    `end_margin` of the stroke end it is moving towards. Everything else (ECU enable, the supervisor's
    checks) applies as in normal operation.
    """

    def __init__(self, joint: str, command: float, duration: float, *, limit: float = 0.2,
                 max_duration: float = 5.0, end_margin: float = 0.02, alive=None):
        if joint not in JOINTS:
            raise ValueError(f"jog: unknown joint {joint!r}")
        self.index = JOINTS.index(joint)
        self.value = float(np.clip(command, -limit, limit))
        self.duration = min(float(duration), max_duration)
        self.end_margin = end_margin
        self.alive = alive
        self.started: float | None = None
        self.done = False
        self.why = ""
        self.start_position = float("nan")      # m: the cylinder where the jog began
        self.position = float("nan")            # m: at its last tick
        self.elapsed = 0.0                      # s the jog drove
        self._out = np.zeros(3)

    @property
    def moved(self) -> float:
        """m the cylinder moved since the jog began (+: extended)."""
        return self.position - self.start_position

    def command(self, t: float, positions: np.ndarray, strokes: np.ndarray) -> np.ndarray:
        out = self._out
        out[:] = 0.0
        if self.done:
            return out
        y, stroke = positions[self.index], strokes[self.index]
        if self.started is None:
            self.started = t
            self.start_position = float(y)
        self.position = float(y)
        self.elapsed = t - self.started
        if t - self.started >= self.duration:
            self.done, self.why = True, f"{self.duration:.2f} s elapsed"
        elif self.alive is not None and not self.alive():
            self.done, self.why = True, "dead man's handle released"
        elif (self.value > 0 and y > stroke * (1 - self.end_margin)) or (self.value < 0 and y < stroke * self.end_margin):
            self.done, self.why = True, "near the end of the stroke"
        else:
            out[self.index] = self.value
        return out
