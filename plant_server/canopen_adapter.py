"""The "canopen" plant adapter (plant_server/machine_adapter.py): a CANopen machine's emulated devices
(plant_server/canopen_devices.py) in place of the bench's sensor and valve nodes.

    adapter.take(frame, msg, now)      # every frame the plant reads: None for a device's (NMT, SYNC, RPDO, SDO)
    adapter.answered                   # lockstep: the gateway's frames of this tick are in (its SYNC, or
                                       # every set-point RPDO without SYNC)
    adapter.apply_commands(t, spools, running)   # the devices at t: their TPDOs, heartbeats, EMCY, SDO
                                       # answers sent; what each valve applies next (neutral unless ACTIVE
                                       # and OPERATIONAL) in `spools`

The positions the sensors measure are the sensor model's readings (the same as the bench sensors'); a
valve's set point is its own, with the RPDO deadline (1400h:05) in place of the bench's valve timeout.
The sensors send after the read: they answer the gateway's SYNC of the tick.
"""

from __future__ import annotations

from contextlib import contextmanager

from dbc.canopen_map import SYNC_ID, canopen_config, device_reads
from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS
from plant_server.canopen_devices import CanopenDevices
from plant_server.can_adapter import ValveNode
from plant_server.machine_adapter import PlantAdapter


class CanopenPlantAdapter(PlantAdapter):
    name = "canopen"

    def __init__(self, profile, contract):
        super().__init__(profile, contract)
        self.cfg = cfg = _config(profile)
        self.devices = CanopenDevices(cfg)
        rpdos = {p.cob_id(n.node_id) for n in cfg.nodes for p in n.pdos if p.direction == "rpdo"}
        # the gateway's last frame of a tick: the SYNC after its set points, or (no SYNC) its set points
        self._last = {SYNC_ID} if cfg.sync else rpdos
        self._seen: set[int] = set()
        self.answered = False
        self.positions = [0.0, 0.0, 0.0]
        # the bench's valve nodes, never commanded: its devices are the valves (the plant's report and
        # telemetry read these; valve_states() gives the devices')
        self.valves = [ValveNode(j, profile.timing.valve_timeout, {}) for j in JOINTS]

    @classmethod
    def frames_read(cls, profile) -> list[int]:
        """NMT, SYNC, the set points, SDO requests: what the devices read."""
        return list(device_reads(_config(profile)))

    @classmethod
    def refuse_faults(cls, profile) -> None:
        raise BadValue(f"--fault injects into the bench's sensor and valve nodes, which the CANopen machine of "
                       f"profile {profile.name} does not have: its device faults are `exhil faults --profile "
                       f"{profile.name}`'s")

    def take(self, frame, msg, now: float):
        if not self.devices.receive(msg):
            return frame
        cob = msg.arbitration_id
        if cob in self._last:
            self._seen.add(cob)
            if len(self._seen) == len(self._last):
                self.answered = True
        return None

    def apply_commands(self, t: float, spools, running: bool):
        """The set points and SYNC of the gateway's last tick applied, the sensors' TPDOs for the positions
        at t (and heartbeats, EMCY, status words) sent. A model that failed: the devices stand still."""
        if not running:
            return spools
        self.answered = False
        self._seen.clear()
        node = self.node
        # a sensor with no new sample (or a lost one) keeps its last position, which its next SYNC or
        # timer sends again
        positions = self.positions
        for i, p, lost in node.sensors.readings(node.state.positions):
            if not lost:
                positions[i] = p
        frames = self.devices.tick(t, positions, node.state.spools)
        sign = self.valve_sign
        for i, c in enumerate(self.devices.spool_commands):
            spools[i] = c * sign[i]
        for msg in frames:
            node.send(msg)
        return spools

    @property
    def spool_commands(self) -> list[float]:
        return self.devices.spool_commands

    def valve_states(self) -> list[str]:
        return [v.state for v in self.devices.valves]

    def describe(self):
        return self.devices.describe()

    # ---------------------------------------------------------------- bring-up
    def _state(self):
        node = self.node
        return node.state.positions, node.state.spools

    def serve_bring_up(self, stop=None) -> None:
        """A plant process, before its loop: the devices answer the gateway's bring-up (NMT, SDO) on this
        thread in wall time, until the gateway announces itself (its first status frame follows its
        bring-up); every other frame goes to the plant's inbox meanwhile. Then the devices go on on the
        node's clock, without a jump in their own time."""
        node = self.node
        handle = node.inbox.handle
        self.devices.serve(node.bus, self._state, until=lambda: node.gateway_seen or (stop is not None and stop()),
                           other=lambda msg: handle(msg, 0.0))
        self.devices.set_clock(0.0)

    @contextmanager
    def answering_bring_up(self):
        """One process: the devices answer the gateway's bring-up (its NMT master over SDO, in wall time) on
        a thread meanwhile; then they go on on the run's clock."""
        node = self.node
        self.devices.start_thread(node.bus, self._state)
        try:
            yield
        finally:
            self.devices.stop_thread()
            node.inbox.discard_pending()
            self.devices.set_clock(0.0)


def _config(profile):
    cfg = canopen_config(profile)
    if cfg is None:
        raise BadValue(f"profile {profile.name}: adapter = \"canopen\" needs a [canopen] table (its nodes)")
    return cfg
