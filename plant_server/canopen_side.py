"""The plant node's side of a CANopen machine: its emulated devices (plant_server/canopen_devices.py) in
place of the bench's sensor and valve nodes.

    side = CanopenPlantSide.for_profile(profile)      # None for a profile without [canopen]
    side.receive(msg)                  # every frame the plant reads: True for a device's (NMT, SYNC, RPDO, SDO)
    side.answered                      # lockstep: the gateway's frames of this tick are in (its SYNC, or
                                       # every set-point RPDO without SYNC)
    frames = side.tick(t, readings, spools)    # the devices at t: their TPDOs, heartbeats, EMCY, SDO answers
    side.spool_commands                # what each valve applies next (neutral unless ACTIVE and OPERATIONAL)

The positions the sensors measure are the sensor model's readings (the same as the bench sensors'); a
valve's set point is its own, with the RPDO deadline (1400h:05) in place of the bench's valve timeout.
"""

from __future__ import annotations

from dbc.canopen_map import SYNC_ID, canopen_config
from plant_server.canopen_devices import CanopenDevices


class CanopenPlantSide:
    def __init__(self, cfg):
        self.cfg = cfg
        self.devices = CanopenDevices(cfg)
        rpdos = {p.cob_id(n.node_id) for n in cfg.nodes for p in n.pdos if p.direction == "rpdo"}
        # the gateway's last frame of a tick: the SYNC after its set points, or (no SYNC) its set points
        self._last = {SYNC_ID} if cfg.sync else rpdos
        self._seen: set[int] = set()
        self.answered = False
        self.positions = [0.0, 0.0, 0.0]

    @classmethod
    def for_profile(cls, profile) -> "CanopenPlantSide | None":
        cfg = canopen_config(profile)
        return None if cfg is None else cls(cfg)

    def receive(self, msg) -> bool:
        if not self.devices.receive(msg):
            return False
        cob = msg.arbitration_id
        if cob in self._last:
            self._seen.add(cob)
            if len(self._seen) == len(self._last):
                self.answered = True
        return True

    def new_tick(self) -> None:
        self.answered = False
        self._seen.clear()

    def tick(self, t: float, readings, spools) -> list:
        """readings: the sensor model's (sensor, position m, lost) of this tick; a sensor with no new
        sample (or a lost one) keeps its last position, which its next SYNC or timer sends again."""
        positions = self.positions
        for i, p, lost in readings:
            if not lost:
                positions[i] = p
        return self.devices.tick(t, positions, spools)

    @property
    def spool_commands(self) -> list[float]:
        return self.devices.spool_commands

    def valve_states(self) -> list[str]:
        return [v.state for v in self.devices.valves]
