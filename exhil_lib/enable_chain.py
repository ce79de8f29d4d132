"""The machine's hardwired enable chain, emulated: the ECU's enable output wired to the valves' supply.

On a machine the E-stop does not depend on a CAN message. The ECU's safety output (or a safety relay
behind the E-stop buttons) switches the valves' supply through a wire: the solenoid of the pilot
supply's cut-off valve (`pilot-cutoff`: without pilot pressure the main spools centre on their
springs), or a relay in the valve coils' power (`coil-power`: without current a proportional valve
centres). Whatever command frames arrive, a valve without its supply does not open (ISO 13850 stop
function, ISO 13849 safety-related parts; ISO 19014 for earth-moving machines). The chain fails safe:
the supply is on only while the output says so and is alive.

The bench emulates the wire out of band, never as a CAN frame:

- the ECU writes its enable output every tick with a counter (`EnableOutput.write`): on only in the
  modes the profile's `[safety] enabled_in` names (AUTO);
- the plant reads it every tick (`ValveSupply.on`): no supply when the output is off, when its counter
  has not moved for `stale_after` (a dead or hung ECU), or when there is no wire at all (no ECU ever
  wrote one: a broken wire);
- in one process (the embedded and virtual buses) the wire is a shared word; across processes it is an
  8-byte file in shared memory, `/dev/shm/exhil-chain-<bus>` (named after the bus: a udp_multicast
  group and port, a SocketCAN channel, so two benches on one host have two wires), mapped by both. It
  works for udp_multicast benches and inside user-mode Linux (its own /dev/shm) for vcan alike.

One 64-bit word carries both (counter << 1 | enable), written and read in one access.
"""

from __future__ import annotations

import math
import mmap
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from exhil_lib.errors import BadValue

CHAIN_KINDS = ("pilot-cutoff", "coil-power", "none")
IN_PROCESS_BUSES = ("embedded", "virtual")
WORD = 8
REOPEN_EVERY = 0.05        # s: a reader without a live wire looks for the file again this often

_wires: dict[str, memoryview] = {}      # in-process wires, by bus


@dataclass(frozen=True)
class SafetySpec:
    """A profile's [safety] table: which supply the ECU's enable output cuts."""

    enable_chain: str = "none"          # pilot-cutoff, coil-power, or none (the valves obey their frames alone)
    stale_after: float | None = None    # s: an output whose counter has not moved this long is off (None:
                                        # the profile's heartbeat timeout: the ECU is dead to the gateway too)
    enabled_in: tuple[str, ...] = ("AUTO",)   # the ECU modes in which its enable output is on

    @classmethod
    def from_profile(cls, profile) -> "SafetySpec":
        table = dict((getattr(profile, "extra", None) or {}).get("safety", {}) or {})
        name = getattr(profile, "name", "?")
        known = {"enable_chain", "stale_after", "enabled_in", "wire"}
        for key in table:
            if key not in known:
                raise BadValue(f"profile {name}: [safety] {key!r} is not a safety key; known: {', '.join(sorted(known))}")
        kind = table.get("enable_chain", "none")
        if kind not in CHAIN_KINDS:
            raise BadValue(f"profile {name}: [safety] enable_chain = {kind!r}: one of {', '.join(CHAIN_KINDS)}")
        stale = table.get("stale_after")
        if stale is not None and (isinstance(stale, bool) or not isinstance(stale, (int, float)) or not stale > 0):
            raise BadValue(f"profile {name}: [safety] stale_after = {stale!r}: a positive number of seconds")
        modes = table.get("enabled_in", ["AUTO"])
        if not isinstance(modes, list) or not all(isinstance(m, str) for m in modes):
            raise BadValue(f"profile {name}: [safety] enabled_in = {modes!r}: a list of ECU modes")
        return cls(kind, float(stale) if stale is not None else None, tuple(modes))

    @property
    def wired(self) -> bool:
        return self.enable_chain != "none"

    def stale_time(self, timing) -> float:
        return self.stale_after if self.stale_after is not None else float(timing.heartbeat_timeout)


def wire_name(bus) -> str:
    """The wire's name: the bus it belongs to (interface, channel, port), as a file name."""
    port = (getattr(bus, "options", None) or {}).get("port")
    text = f"{bus.interface}-{bus.channel}" + (f"-{port}" if port else "")
    return "exhil-chain-" + re.sub(r"[^A-Za-z0-9._-]", "_", text)


def wire_dir() -> Path:
    """/dev/shm where it is a writable directory (Linux, user-mode Linux), else the temporary directory."""
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK | os.X_OK):
        return shm
    return Path(tempfile.gettempdir())


def _map(path: Path, create: bool) -> tuple[mmap.mmap, memoryview] | None:
    try:
        fd = os.open(path, os.O_RDWR | (os.O_CREAT if create else 0), 0o600)
    except OSError:
        return None
    try:
        if os.fstat(fd).st_size < WORD:
            if not create:
                return None
            os.ftruncate(fd, WORD)
        mm = mmap.mmap(fd, WORD)
    except OSError:
        return None
    finally:
        os.close(fd)
    return mm, memoryview(mm).cast("Q")


class EnableOutput:
    """The ECU's end of the wire: `write(enabled)` every tick; `close()` turns it off for good."""

    def __init__(self, spec: SafetySpec, bus):
        self.spec = spec
        self.name = wire_name(bus)
        self.counter = 0
        self._mm = None
        self._path: Path | None = None
        if bus.interface in IN_PROCESS_BUSES:
            self._word = _wires.setdefault(self.name, memoryview(bytearray(WORD)).cast("Q"))
        else:
            self._path = wire_dir() / self.name
            mapped = _map(self._path, create=True)
            if mapped is None:
                raise BadValue(f"enable chain: cannot create {self._path} (the ECU's enable output)")
            self._mm, self._word = mapped

    def write(self, enabled: bool) -> None:
        """Each tick: the output's state, and a new count that says the ECU is alive."""
        self.counter = (self.counter + 1) & 0x3FFFFFFFFFFFFFFF
        self._word[0] = (self.counter << 1) | (1 if enabled else 0)

    def close(self) -> None:
        """The ECU stops: its output off at once (not only once stale), and the wire's file removed."""
        if self._word is None:
            return
        self._word[0] = ((self.counter + 1) & 0x3FFFFFFFFFFFFFFF) << 1
        if self._path is None and _wires.get(self.name) is self._word:
            del _wires[self.name]                   # a reader keeps the word it holds: off
        if self._mm is not None:
            self._word.release()
            self._mm.close()
            self._mm = None
            try:
                os.unlink(self._path)
            except OSError:
                pass
        self._word = None


class ValveSupply:
    """The plant's end: `on(now)` each tick says whether the valves have their supply. It is on only
    while the ECU's output is on and its counter moved within `stale_after` of the plant's time. A
    first reading is not taken for a live ECU (a file a dead ECU left behind still holds its last word):
    the count must move once more."""

    def __init__(self, spec: SafetySpec, bus, stale_after: float):
        self.spec = spec
        self.kind = spec.enable_chain
        self.stale_after = float(stale_after)
        self.name = wire_name(bus)
        self._in_process = bus.interface in IN_PROCESS_BUSES
        self._path = None if self._in_process else wire_dir() / self.name
        self._mm = None
        self._word = None
        self._inode = None
        self._last: int | None = None
        self._moved = -math.inf           # plant time at which the count last moved
        self._next_open = -math.inf
        self.supplied = False
        self.events: list[tuple[float, bool, str]] = []    # (time, supplied, why) at each change
        self._attach(-math.inf)

    def _attach(self, now: float) -> None:
        self._next_open = now + REOPEN_EVERY
        if self._in_process:
            word = _wires.get(self.name)
            if word is not None and word is not self._word:
                self._word, self._last = word, None
            return
        try:
            inode = os.stat(self._path).st_ino
        except OSError:
            return
        if self._word is not None and inode == self._inode:
            return
        mapped = _map(self._path, create=False)
        if mapped is None:
            return
        self._release()
        self._mm, self._word = mapped
        self._inode, self._last = inode, None

    def on(self, now: float) -> bool:
        """Each tick, on the plant's clock: are the valves supplied?"""
        word = self._word[0] if self._word is not None else None
        if word is not None and word != self._last:
            if self._last is not None:
                self._moved = now
            self._last = word
        stale = now - self._moved > self.stale_after
        if (stale or word is None) and now >= self._next_open:
            self._attach(now)              # no wire, or a dead one: an ECU that (re)started makes a new file
        supplied = word is not None and bool(word & 1) and not stale
        if supplied != self.supplied:
            self.supplied = supplied
            why = ("the ECU's enable output is on" if supplied else
                   "no wire (no ECU has driven the enable output)" if word is None else
                   f"the ECU's enable output is dead (no change for {self.stale_after * 1000:.0f} ms)" if stale else
                   "the ECU's enable output is off")
            if len(self.events) < 10000:
                self.events.append((now, supplied, why))
        return supplied

    def _release(self) -> None:
        if self._mm is not None:
            self._word.release()
            self._mm.close()
        self._mm = self._word = None

    def close(self) -> None:
        if not self._in_process:
            self._release()


def enable_output(profile) -> EnableOutput | None:
    """The ECU's enable output for a profile with an enable chain (None: the profile has none)."""
    spec = SafetySpec.from_profile(profile)
    return EnableOutput(spec, profile.bus) if spec.wired else None


def valve_supply(profile) -> ValveSupply | None:
    """The valves' supply as the plant sees it, for a profile with an enable chain (None: none)."""
    spec = SafetySpec.from_profile(profile)
    return ValveSupply(spec, profile.bus, spec.stale_time(profile.timing)) if spec.wired else None
