"""The plant-model interface: what the plant node and the bus-free simulation step. The one factory that
picks the implementation from the profile is plant_server/plant_factory.py.

    model = make_plant_model(profile, machine, scenario.get("plant"))      # plant_server.plant_factory
    state = model.reset(positions)                  # (3,) m, at rest, valves centred
    state = model.step(period, spools, loads)       # (3,) -1..1, (3,) N (+ opposes extension): PlantState

Two implementations:
- `ExcavatorPlant` (plant_server/model.py): this project's nonlinear excavator, built from the machine
  description (`machine`, with the scenario's [plant] overrides);
- `FmuPlant` (plant_server/fmu_plant.py): an FMI 2.0 or 3.0 co-simulation FMU, through fmpy, mapped by the
  profile's [plant] table (exhil_lib/plant_spec.py); one DoStep per call of `step`.

A model gives a `PlantState` per step. A field it does not compute is NaN ("not given by the model":
an FMU maps what it has, telemetry and reports say so), never 0. Positions are always given.
A model that fails during a run (an FMU's DoStep that returns an error, a NaN output) raises
`PlantModelFailed`, whose message names the model, the status and the simulated time; the plant node
then stops its sensors and the gateway puts the valves to neutral (plant_server/node.py).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np



class PlantState(NamedTuple):
    """One sample of the plant; the arrays are fresh copies, safe to keep. A field a model does not
    compute (an FMU that maps no pressure) is NaN: not given by the model (plant_server/plant_model.py)."""

    time: float                  # s since reset
    positions: np.ndarray        # (3,) cylinder positions y, m (0 = retracted)
    velocities: np.ndarray       # (3,) cylinder velocities, m/s (+ extends)
    joint_angles: np.ndarray     # (3,) rad
    cap_pressures: np.ndarray    # (3,) Pa
    rod_pressures: np.ndarray    # (3,) Pa
    spools: np.ndarray           # (3,) actual spool positions, normalised -1..1
    supply_pressure: float       # Pa
    pump_flow: float             # m^3/s drawn by the three valves from the supply node
    relief_flow: float           # m^3/s over the relief valve
    pump_speed: float = math.nan     # rad/s of the pump shaft (the engine's droop moves it)
    payload: float = 0.0             # kg in the bucket (fixed payload + soil dug)
    digging_force: float = 0.0       # N, tangential digging resistance at the bucket tip


class PlantModelFailed(RuntimeError):
    """The model could not advance: its message names the model, what failed and the simulated time."""

    def __init__(self, message: str, time: float = float("nan")):
        super().__init__(message)
        self.time = time


class PlantModel(ABC):
    """A plant the bench can put behind its sensor and valve nodes."""

    #: what the model is, for messages: "the built-in model of mini-excavator", "FMU servo.fmu"
    description: str = "a plant model"
    #: the last state (reset's or step's)
    state = None

    @property
    @abstractmethod
    def sensors(self):
        """The position sensors the bench puts on the model's cylinders (exhil_lib.machine.Sensors)."""

    @abstractmethod
    def reset(self, positions) -> PlantState:
        """At rest at `positions` (3,) m, valves centred; the state at time 0."""

    @abstractmethod
    def step(self, dt: float, spool_commands, external_forces=None) -> PlantState:
        """Advance one control period dt (s) with the spool commands (3,) and loads (3,) N held over it."""

    def compiled_step(self, dt: float):
        """The arrays `plant_server.model.plant_kernel_step` advances by one period dt, for a loop that
        steps the model without Python (the bus-free simulation's); None: the model steps only through
        `step` (an FMU, or a subclass that does more in its step, as one that records its inputs)."""
        return None

    def close(self) -> None:
        """Free what the model holds outside Python (an FMU's instance and library)."""
