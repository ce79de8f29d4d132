"""What a gateway node on a CANopen profile adds to its loop, in one object with small entry points.

    canopen = CanopenGateway.for_profile(profile, contract)      # None for a profile without [canopen]
    report = canopen.bring_up(bus)          # before the loop (not in listen-only); BringUpRefused on a refusal
    ... each received frame: if canopen.on_frame(frame, now, msg.data): a device frame (heartbeat/EMCY/status) ...
    canopen.tick(now, supervisor)           # each tick, after the read, before supervisor.evaluate(): the first
                                            # starts the supervision (heartbeats due from now), each checks it
    ... each tick, after the set-point frames:    for msg in canopen.after_commands(): send(msg)   (SYNC)
    canopen.shutdown(bus, send)             # after the loop: neutral set points + SYNC, then pre-operational

The set points (RPDOs) and positions (TPDOs) are ordinary roles of the contract (`<joint>.valve_command`,
`<joint>.position`): the node's existing encode and decode path carries them; nothing here runs an SDO
or the CANopen library in the tick.
"""

from __future__ import annotations

from dbc.canopen_map import CanopenConfig, canopen_config, sync_frame
from exhil_lib.frames import CanFrame
from gateway.canopen_master import BringUpReport, CanopenMaster, neutral_frames
from gateway.device_supervision import DeviceSupervision


class CanopenGateway:
    def __init__(self, cfg: CanopenConfig, contract):
        self.cfg = cfg
        self.contract = contract
        self.supervision = DeviceSupervision.from_contract(cfg, contract)
        self._sync = [sync_frame(contract, CanFrame.build)] if cfg.sync else []
        self.master: CanopenMaster | None = None
        self.report: BringUpReport | None = None
        self.started = False

    @classmethod
    def for_profile(cls, profile, contract) -> "CanopenGateway | None":
        cfg = canopen_config(profile)
        return None if cfg is None else cls(cfg, contract)

    def bring_up(self, bus, inbox=None) -> BringUpReport:
        """inbox: the node's, emptied afterwards of what the bring-up left queued."""
        self.master = CanopenMaster(bus, self.cfg)
        self.report = self.master.bring_up()
        if inbox is not None:
            inbox.discard_pending()
        return self.report

    def start(self, now: float) -> None:
        self.supervision.start(now)
        self.started = True

    def tick(self, now: float, supervisor) -> None:
        """Each tick, once the node has read the bus (device frames reach `on_frame` from the node's
        inputs): the first tick starts the supervision (heartbeats due from it), then `check`."""
        if not self.started:
            self.start(now)
        self.check(now, supervisor)

    def on_frame(self, frame, now: float, data=None) -> bool:
        return self.supervision.on_frame(frame, now, data)

    def check(self, now: float, supervisor) -> list:
        faults = self.supervision.poll(now)
        for f in faults:
            supervisor.device_fault(f.fault, f.joint, f.reason, now)
        return faults

    def after_commands(self) -> list:
        """The frames that follow the set points each tick: the SYNC where the profile asks for one (the
        same frame object every tick: it carries no data)."""
        return self._sync

    def shutdown(self, bus, send=None) -> None:
        master = self.master or CanopenMaster(bus, self.cfg)
        master.shutdown(neutral_frames(self.contract, self.cfg), send)


def bring_up_devices(node) -> None:
    """GatewayNode.bring_up: before the loop, the machine's devices configured and started (BringUpRefused:
    one line with its fault code). A listen-only or dry-run gateway transmits nothing: it brings up
    nothing and configures nothing; the devices stay as they are (pre-operational), and it only watches."""
    if node.canopen is not None and node.transmit:
        node.canopen.bring_up(node.bus, node.inbox)
