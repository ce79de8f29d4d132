"""The gateway's machine adapter for a CANopen machine (gateway/machine_adapter.py; "canopen" in the
entry-point group exhil.gateway_adapters): its devices brought up before the loop, supervised in it.

    adapter = CanopenAdapter.for_profile(profile, contract)   # the profile's [canopen] table
    adapter.peers_before_bring_up()   # its nodes' heartbeat identifiers
    adapter.bring_up(bus, send)       # before the loop (not in listen-only); BringUpRefused on a refusal
    ... each received frame: if adapter.on_frame(frame, now, msg.data): a device frame (heartbeat/EMCY/status) ...
    adapter.before_verdict(now, supervisor)   # each tick, after the read: the first starts the supervision
                                              # (heartbeats due from now), each polls it
    adapter.after_commands(now, send)         # each tick, after the set-point frames: the SYNC
    adapter.shutdown(bus, send)       # after the loop: neutral set points + SYNC, then pre-operational

The set points (RPDOs) and positions (TPDOs) are ordinary roles of the contract (`<joint>.valve_command`,
`<joint>.position`): the node's existing encode and decode path carries them; nothing here runs an SDO
or the CANopen library in the tick.
"""

from __future__ import annotations

from dbc.canopen_map import HEARTBEAT_BASE, CanopenConfig, canopen_config, sync_frame
from exhil_lib.errors import BadValue
from exhil_lib.frames import CanFrame
from gateway.canopen_master import BringUpReport, CanopenMaster, neutral_frames
from gateway.device_supervision import DeviceSupervision
from gateway.machine_adapter import MachineAdapter


class CanopenAdapter(MachineAdapter):
    name = "canopen"
    start_waits_for_positions = False      # its sensors' TPDOs answer the gateway's SYNC

    def __init__(self, cfg: CanopenConfig, contract):
        self.cfg = cfg
        self.contract = contract
        self.supervision = DeviceSupervision.from_contract(cfg, contract)
        # the SYNC where the profile asks for one (the same frame object every tick: it carries no data)
        self.frames_after_commands = (sync_frame(contract, CanFrame.build),) if cfg.sync else ()
        # with SYNC, the sensors send when the gateway's SYNC of the tick before has come: no position
        # reaches tick 0 (the first SYNC follows the gateway's tick 0)
        self.no_positions_before_tick = 1 if cfg.sync else 0
        self.master: CanopenMaster | None = None
        self.report: BringUpReport | None = None
        self.started = False

    @classmethod
    def for_profile(cls, profile, contract) -> "CanopenAdapter":
        cfg = canopen_config(profile)
        if cfg is None:
            raise BadValue(f"profile {profile.name}: adapter \"canopen\" needs a [canopen] table")
        return cls(cfg, contract)

    def peers_before_bring_up(self) -> set[int]:
        return {HEARTBEAT_BASE + n.node_id for n in self.cfg.nodes}

    def bring_up(self, bus, send=None) -> BringUpReport:
        self.master = CanopenMaster(bus, self.cfg)
        self.report = self.master.bring_up()
        return self.report

    def start(self, now: float) -> None:
        self.supervision.start(now)
        self.started = True

    def before_verdict(self, now: float, supervisor) -> None:
        """Each tick, once the node has read the bus (device frames reach `on_frame` from the node's
        inputs): the first tick starts the supervision (heartbeats due from it), then `check`."""
        if not self.started:
            self.start(now)
        self.check(now, supervisor)

    def on_frame(self, frame, now: float, data=None) -> bool:
        return self.supervision.on_frame(frame, now, data)

    def fast_routes(self, general) -> list:
        return self.supervision.fast_routes(self.contract, general)

    def check(self, now: float, supervisor) -> list:
        faults = self.supervision.poll(now)
        for f in faults:
            supervisor.device_fault(f.fault, f.joint, f.reason, now)
        return faults

    def shutdown(self, bus, send=None) -> None:
        master = self.master or CanopenMaster(bus, self.cfg)
        master.shutdown(neutral_frames(self.contract, self.cfg), send)
