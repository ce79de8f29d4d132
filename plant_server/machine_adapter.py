"""The plant's machine adapter: what differs between machines on the plant's side of the bus, behind one
small interface, chosen by the profile's `adapter` and found by name in the `exhil.plant_adapters` entry
point group, as python-can finds its interfaces (pyproject.toml registers the shipped ones).

    "can"       the bench's sensor nodes and valve nodes on frames of the DBC (bench, J1939 layouts):
                plant_server/can_adapter.py
    "canopen"   a CANopen machine's emulated devices: plant_server/canopen_adapter.py

    cls = plant_adapter_class(profile.adapter)    # an unknown name: one line (NotFound, exit 2)
    cls.frames_read(profile)          # before the bus opens: identifiers the plant reads beyond the DBC's
    cls.refuse_faults(profile)        # --fault on a machine without the bench's nodes: BadValue
    adapter = cls(profile, contract); adapter.bind(node)      # PlantNode does this
    each tick:  send_sensors(t) before the read; take(frame, msg, now) on each frame read; `answered`
                (lockstep); apply_commands(t, spools, running) after the read; after_step(ticks)
    account:    valves, valve_states(), describe(), report()
    bring-up:   serve_bring_up(stop) on the plant's own thread (a plant process, before its loop);
                answering_bring_up() a context in which a thread answers (one process)
"""

from __future__ import annotations

from contextlib import contextmanager

from exhil_lib.plugins import entry_points_by_name, load_plugin
from exhil_lib.machine import JOINTS

ENTRY_POINT_GROUP = "exhil.plant_adapters"


class PlantAdapter:
    """The base: a machine with nothing to bring up and no frames but the DBC's. A subclass sets the
    tick's members (see the module's docstring)."""

    name = "?"
    answered = False           # lockstep: the gateway's frames of this tick are all in

    def __init__(self, profile, contract):
        self.profile = profile
        self.contract = contract
        self.valve_sign = [float(profile.valves[j].sign) for j in JOINTS]
        self.valves: list = []         # a subclass sets three (boom, arm, bucket) with `.state` and `.events`:
                                       # the node's report and telemetry read them
        self.node = None

    # ------------------------------------------------------------ before the bus opens
    @classmethod
    def frames_read(cls, profile) -> list[int]:
        """Standard identifiers the plant reads beyond the frames of its DBC roles (its bus filters)."""
        return []

    @classmethod
    def refuse_faults(cls, profile) -> None:
        """Raise BadValue when the bench's fault injection (plant_server/faults.py) cannot act here."""

    def bind(self, node) -> None:
        """Wire to the plant node: its bus (routes), its sensor model, its state."""
        self.node = node

    # ------------------------------------------------------------ the tick
    def send_sensors(self, t: float) -> None:
        """Before the read: the frames the sensors send for the state at t."""

    def take(self, frame, msg, now: float):
        """A frame read: None when the adapter took it (or it is not for the node), else the frame for
        the node (the gateway's status, the ECU's)."""
        return frame

    def passes(self, message: str) -> bool:
        """`take` hands every frame of this DBC message back unchanged, and does nothing else with it (the
        node may then read them on a fast path of its own, which never calls `take`). The base: no."""
        return False

    def apply_commands(self, t: float, spools, running: bool):
        """After the read: each valve's spool command over the next period written into `spools` (the
        valve's sign applied) and returned (fault injection may return another array); `running`: the
        model advances (False once it failed)."""
        return spools

    def after_step(self, ticks: int) -> None:
        """After the model's step: the valves' status frames where due."""

    def resync(self) -> None:
        """A backlog dropped unread: the receivers start new sequences."""

    # ------------------------------------------------------------ account
    def valve_states(self) -> list[str]:
        return [v.state for v in self.valves]

    def describe(self):
        """The adapter's own devices (None: none beyond the bench's nodes)."""
        return None

    def report(self) -> dict:
        return {}

    # ------------------------------------------------------------ bring-up
    def serve_bring_up(self, stop=None) -> None:
        """A plant process, before its loop: answer the gateway's bring-up on this thread (nothing here)."""

    @contextmanager
    def answering_bring_up(self):
        """One process: a thread answers the gateway's bring-up inside the context (nothing here)."""
        yield


def list_plant_adapters() -> list[str]:
    return sorted(entry_points_by_name(ENTRY_POINT_GROUP))


_LOADED: dict[str, type[PlantAdapter]] = {}


def plant_adapter_class(name: str) -> type[PlantAdapter]:
    """The plant adapter registered as `name` in the entry point group, loaded now if it was not yet."""
    cls = _LOADED.get(name)
    if cls is not None:
        return cls
    cls = load_plugin(ENTRY_POINT_GROUP, name, what="machine adapter", base=PlantAdapter,
                      unknown_note=" (a profile's `adapter`)", known=list_plant_adapters())
    _LOADED[name] = cls
    return cls


def make_plant_adapter(profile, contract) -> PlantAdapter:
    return plant_adapter_class(profile.adapter)(profile, contract)
