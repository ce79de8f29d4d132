"""The records a gateway tick passes between its parts, each made once and written in place (no
allocation on the tick's path):

    Measurements   inputs.py writes it as frames arrive: the positions, when each arrived and its sensor's
                   status, and the ECU's view (mode, enable, E-stop, cycle and reset sequences)
    Verdict        supervisor.py's, each tick: may the valves move, and the latched fault (supervisor.py)
    DriveCommand   drive.py's, each tick: the command, the reference, the cycle's phase and time
    GatewayStatus  what the status frame says, filled by the node before it is sent (outputs.py reads it)

The positions live here only: the supervisor, the drive, the recording and telemetry read this record.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.drive_state import DF_CYCLE_TIME, DF_REPORTED_CYCLE_TIME, DI_DRIVING, DI_INDEX, DI_PHASE
from gateway.sequencer import PHASES


class Measurements:
    __slots__ = ("position", "position_time", "tick_position", "sensor_status", "ecu_mode", "ecu_enable",
                 "ecu_estop", "ecu_time", "ecu_cycle_seq", "ecu_reset_seq")

    def __init__(self):
        # plain lists where the frames write them (a list's item is cheaper to write and to read than a
        # numpy array's); the tick's control math takes them as an array, `tick_position`, filled in place
        # at the start of each tick (GatewayParts.update): the positions that tick worked on
        self.position = [math.nan] * 3              # measured positions, m, as the frames write them
        self.position_time = [-math.inf] * 3        # when each arrived, on the node's clock
        self.tick_position = np.full(3, np.nan)     # the positions of this tick, m
        self.sensor_status = [0, 0, 0]              # each sensor's status signal (0 where it has none)
        self.ecu_mode: int | None = None            # the ECU's last status: its mode value (None: unheard)
        self.ecu_enable = False
        self.ecu_estop = False
        self.ecu_time = -math.inf                   # when it arrived
        self.ecu_cycle_seq: int | None = None
        self.ecu_reset_seq: int | None = None


class DriveCommand:
    """A view of the drive's kernel state (gateway/drive.py, gateway/drive_state.py): the arrays are rows of
    the state, written in place each tick (the command read-only here: the drive's kernels write it)."""

    __slots__ = ("_di", "_df", "command", "reference", "ref_velocity")

    def __init__(self, ints: np.ndarray, floats: np.ndarray, command: np.ndarray, reference: np.ndarray,
                 ref_velocity: np.ndarray):
        self._di, self._df = ints, floats
        self.command = command.view()          # this tick's command, normalised -1 .. 1 (0: neutral)
        self.command.flags.writeable = False
        self.reference = reference             # this tick's reference, m
        self.ref_velocity = ref_velocity       # m/s

    @property
    def index(self) -> int:
        """This tick's row of the cycle table."""
        return int(self._di[DI_INDEX])

    @property
    def phase(self) -> str:
        """The sequencer's phase after this tick's update."""
        return PHASES[self._di[DI_PHASE]]

    @property
    def driving(self) -> bool:
        """The valves follow the controller (or a jog) this tick."""
        return bool(self._di[DI_DRIVING])

    @property
    def cycle_time(self) -> float:
        """s into the cycle (0 outside one)."""
        return float(self._df[DF_CYCLE_TIME])

    @property
    def reported_cycle_time(self) -> float:
        """What the status frame carries: cycle_time in a cycle, else 0."""
        return float(self._df[DF_REPORTED_CYCLE_TIME])


class GatewayStatus:
    __slots__ = ("state", "fault", "fault_joint", "cycle_time", "overruns", "load", "reset_seq")

    def __init__(self):
        self.state = "INIT"
        self.fault = 0
        self.fault_joint = 0
        self.cycle_time = 0.0
        self.overruns = 0
        self.load = 0.0          # the last tick's compute, % of the period
        self.reset_seq = 0
