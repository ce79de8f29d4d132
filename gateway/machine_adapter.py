"""What differs between kinds of machine on the gateway's side, behind one small interface: the machine
adapter. The profile names it (`Profile.adapter`: "can", "canopen", or a plug-in's); adapters are found
by that name in the entry-point group `exhil.gateway_adapters`, as python-can finds its interfaces, and
built with `for_profile(profile, contract)`.

    adapter = gateway_adapter(profile, contract)
    adapter.name                         # "can", "canopen", ...
    adapter.peers_before_bring_up()      # arbitration ids to hear on the bus before bring_up (heartbeats)
    adapter.bring_up(bus, send)          # before the loop: its devices started (RunFailed on a refusal);
                                         # its report, or None where there was nothing to bring up
    adapter.start_waits_for_positions    # a real-time start waits for the position frames (False: they
                                         # come only when the gateway asks, e.g. on its SYNC)
    adapter.no_positions_before_tick     # the first tick a position can reach (the bus-free simulation)
    adapter.on_frame(frame, now, data)   # True: a frame the adapter took (a device's heartbeat, EMCY, ...)
    adapter.before_verdict(t, supervisor)  # each tick, before the verdict: its devices' faults latch (a
                                         # fault a frame of this tick shows is in this tick's verdict)
    adapter.after_commands(t, send)      # each tick, after the valve commands: its frames (a SYNC)
    adapter.frames_after_commands        # those frames, built before the loop (the node's own identifiers)
    adapter.shutdown(bus, send)          # after the loop

The plain adapter ("can": the positions and valve commands are frames of the DBC, nothing else) does
nothing in each of them. Nothing here runs on the tick's path but `on_frame`, `before_verdict` and
`after_commands`, which allocate nothing.
"""

from __future__ import annotations

from exhil_lib.plugins import load_plugin

ENTRY_POINT_GROUP = "exhil.gateway_adapters"


class MachineAdapter:
    """The plain CAN machine's adapter, and the base of every other: each member a no-op."""

    name = "can"
    start_waits_for_positions = True
    no_positions_before_tick = 0
    frames_after_commands: tuple = ()

    @classmethod
    def for_profile(cls, profile, contract) -> "MachineAdapter":
        return cls()

    def peers_before_bring_up(self) -> set[int]:
        return set()

    def bring_up(self, bus, send):
        return None

    def on_frame(self, frame, now: float, data) -> bool:
        return False

    def before_verdict(self, t: float, supervisor) -> None:
        pass

    def after_commands(self, t: float, send) -> None:
        for msg in self.frames_after_commands:
            send(msg)

    def shutdown(self, bus, send) -> None:
        pass

    def fast_routes(self, general) -> list:
        """(codec, reader(msg, now)) for device frames this adapter reads on the contract's fast path (the
        inputs route them); `general(msg, now)` is the node's path for any frame, for a frame a reader
        refuses. None here: every device frame reaches `on_frame` decoded."""
        return []

    def frame_step(self):
        """`on_frame` as the inputs call it for each frame off their fast paths; None where this adapter
        leaves it as the plain adapter's (it takes no frame: the inputs skip the call)."""
        return None if type(self).on_frame is MachineAdapter.on_frame else self.on_frame

    def tick_steps(self) -> tuple:
        """(before_verdict, after_commands) as the node calls them each tick, None for one this adapter
        leaves as the plain adapter's (it does nothing: the tick skips the call)."""
        base, cls = MachineAdapter, type(self)
        return (None if cls.before_verdict is base.before_verdict else self.before_verdict,
                None if cls.after_commands is base.after_commands and not self.frames_after_commands
                else self.after_commands)


def adapter_class(name: str):
    """The adapter registered as `name` in the entry-point group (its module loaded now); an unknown
    name, or one that cannot be loaded, is one line."""
    return load_plugin(ENTRY_POINT_GROUP, name, what="machine adapter", unknown_note=" (the profile's adapter)",
                       check=lambda c: None if callable(getattr(c, "for_profile", None))
                       else "has no for_profile(profile, contract)")


def gateway_adapter(profile, contract) -> MachineAdapter:
    """The profile's machine adapter, built for it."""
    return adapter_class(getattr(profile, "adapter", "can")).for_profile(profile, contract)
