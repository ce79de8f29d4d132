"""Fault injection on the plant and bus side, for the fault matrix (exhil/judging/faults.py) and for the CLI.

A fault is written as ``KIND[:JOINT][@START[+DURATION]][,key=value,...]``; START and DURATION are in
seconds of the plant's own time (its tick count times the period), DURATION absent means "until the end".

    loss:boom@5.0+0.5,p=0.3      random frame loss (share p of the boom position frames dropped)
    burst:arm@5.0,n=20           a burst of n consecutive arm position frames lost
    delay:arm@5.0+1,ms=5         arm position frames held back by ms before they are sent
    frozen:bucket@6.0            the bucket sensor keeps sending its last value (fresh counters)
    noise:boom@5.0+1,sigma=2e-4  Gaussian noise of sigma (m) on the boom position
    spike:arm@5.0,amp=0.005      one sample off by amp (m)
    range:arm@5.0                the arm position reported past the end of its stroke
    status:boom@5.0              the boom sensor reports status FAULT (2)
    crc:boom@5.0                 one boom frame with a corrupted CRC
    counter-jump:arm@5.0         one arm frame whose counter skips ahead
    counter-repeat:arm@5.0       one arm frame that repeats the previous counter
    dlc:bucket@5.0               one bucket frame one byte short
    valve-crc@5.0+0.05           the valves receive their command frames corrupted (fail E2E) for 50 ms

Every injection only changes what the sensor nodes put on the bus; the plant model is untouched.
"""

from __future__ import annotations

import dataclasses
import heapq
import random
from dataclasses import dataclass, field

from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS

SENSOR_KINDS = {"loss", "burst", "delay", "frozen", "noise", "spike", "range", "status", "crc",
                "counter-jump", "counter-repeat", "dlc", "valve-crc"}
ONE_SHOT = {"spike", "crc", "counter-jump", "counter-repeat", "dlc", "range", "status"}


@dataclass
class FaultSpec:
    kind: str
    joint: int | None = None          # index into JOINTS
    start: float = 0.0
    duration: float | None = None
    params: dict = field(default_factory=dict)

    def active(self, t: float) -> bool:
        if t < self.start - 1e-9:
            return False
        return self.duration is None or t < self.start + self.duration - 1e-9

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """KIND[:JOINT][@START[+DURATION]][,PARAM=VALUE...], e.g. loss:boom@3+0.5,p=0.3."""
        try:
            return cls._parse(text)
        except ValueError as exc:
            if isinstance(exc, BadValue):
                raise
            raise BadValue(f"fault {text!r}: {exc} (KIND[:JOINT][@START[+DURATION]][,PARAM=VALUE...])") from None

    @classmethod
    def _parse(cls, text: str) -> "FaultSpec":
        head, *rest = text.split(",")
        params = {}
        for item in rest:
            k, _, v = item.partition("=")
            params[k.strip()] = float(v)
        when = None
        if "@" in head:
            head, when = head.split("@", 1)
        kind, _, joint = head.partition(":")
        kind = kind.strip()
        if kind not in SENSOR_KINDS:
            raise BadValue(f"unknown fault kind {kind!r}; known: {', '.join(sorted(SENSOR_KINDS))}")
        j = None
        if joint:
            if joint not in JOINTS:
                raise BadValue(f"unknown joint {joint!r} in fault {text!r}")
            j = JOINTS.index(joint)
        start, duration = 0.0, None
        if when:
            s, _, d = when.partition("+")
            start = float(s)
            duration = float(d) if d else None
        import math
        for name, v in (("start", start), ("duration", duration), *params.items()):
            if v is not None and not math.isfinite(v):
                raise BadValue(f"fault {text!r}: {name} = {v} is not a finite number")
        if start < 0 or (duration is not None and duration < 0):
            raise BadValue(f"fault {text!r}: a start and a duration are at least 0 s")
        if kind in ONE_SHOT and duration is None and kind not in ("range", "status"):
            duration = 0.0     # one frame
        return cls(kind, j, start, duration, params)

    def __str__(self) -> str:
        j = f":{JOINTS[self.joint]}" if self.joint is not None else ""
        d = f"+{self.duration:g}" if self.duration else ""
        p = "".join(f",{k}={v:g}" for k, v in self.params.items())
        return f"{self.kind}{j}@{self.start:g}{d}{p}"


class PlantFaults:
    """Applies fault specs to the sensor nodes' values and frames (the hooks of PlantNode)."""

    def __init__(self, specs: list[FaultSpec], strokes, period: float, seed: int = 1):
        self.specs = list(specs)
        self.strokes = list(strokes)
        self.period = period
        self.rng = random.Random(seed)
        self.injected: list[tuple[float, str]] = []      # (plant time, what) for the report
        self._frozen: dict[int, float] = {}
        self._burst_left: dict[int, int] = {}
        self._done: set[int] = set()
        self._delayed: list[tuple[float, int, object]] = []
        self._seq = 0

    @classmethod
    def from_strings(cls, texts, strokes, period: float, seed: int = 1) -> "PlantFaults":
        return cls([FaultSpec.parse(t) for t in texts], strokes, period, seed)

    def _note(self, t: float, what: str) -> None:
        if not self.injected or self.injected[-1][1] != what:
            self.injected.append((t, what))

    def _fires_once(self, k: int, spec: FaultSpec, t: float) -> bool:
        """A one-shot fault fires on the first tick at or after its start."""
        if k in self._done or t < spec.start - 1e-9:
            return False
        self._done.add(k)
        return True

    # --- values, before encoding ------------------------------------------------------------
    def on_sensor_values(self, i: int, values: dict, t: float) -> dict | None:
        pos_role = f"{JOINTS[i]}.position"
        status_role = f"{JOINTS[i]}.sensor_status"
        for k, spec in enumerate(self.specs):
            if spec.joint != i:
                continue
            if spec.kind == "frozen" and spec.active(t):
                frozen = self._frozen.setdefault(i, values[pos_role])
                values[pos_role] = frozen
                self._note(t, str(spec))
            elif spec.kind == "noise" and spec.active(t):
                values[pos_role] += self.rng.gauss(0.0, spec.params.get("sigma", 2e-4))
                self._note(t, str(spec))
            elif spec.kind == "spike" and self._fires_once(k, spec, t):
                values[pos_role] += spec.params.get("amp", 0.005)
                self._note(t, str(spec))
            elif spec.kind == "range" and spec.active(t):
                values[pos_role] = self.strokes[i] + spec.params.get("beyond", 0.02)
                self._note(t, str(spec))
            elif spec.kind == "status" and spec.active(t):
                values[status_role] = int(spec.params.get("value", 2))
                self._note(t, str(spec))
        return values

    # --- frames, after encoding -------------------------------------------------------------
    def on_sensor_frame(self, i: int, msg, t: float):
        for k, spec in enumerate(self.specs):
            if spec.joint != i:
                continue
            if spec.kind == "loss" and spec.active(t):
                if self.rng.random() < spec.params.get("p", 0.2):
                    self._note(t, str(spec))
                    return None
            elif spec.kind == "burst" and t >= spec.start - 1e-9:
                left = self._burst_left.setdefault(k, int(spec.params.get("n", 10)))
                if left > 0:
                    self._burst_left[k] = left - 1
                    self._note(t, str(spec))
                    return None
            elif spec.kind == "delay" and spec.active(t):
                due = t + spec.params.get("ms", 5.0) / 1000.0
                self._seq += 1
                heapq.heappush(self._delayed, (due, self._seq, msg))
                self._note(t, str(spec))
                return None
            elif spec.kind == "crc" and self._fires_once(k, spec, t):
                msg.data[0] ^= 0x5A
                self._note(t, str(spec))
            elif spec.kind == "counter-jump" and self._fires_once(k, spec, t):
                msg.data[1] = (msg.data[1] & 0xF0) | ((msg.data[1] + 5) & 0x0F)
                self._resign(msg)
                self._note(t, str(spec))
            elif spec.kind == "counter-repeat" and self._fires_once(k, spec, t):
                msg.data[1] = (msg.data[1] & 0xF0) | ((msg.data[1] - 1) & 0x0F)
                self._resign(msg)
                self._note(t, str(spec))
            elif spec.kind == "dlc" and self._fires_once(k, spec, t):
                del msg.data[-1]
                msg.dlc = len(msg.data)
                self._note(t, str(spec))
        return msg

    def release_delayed(self, t: float) -> list:
        """Frames held back by a delay fault whose time has come."""
        out = []
        while self._delayed and self._delayed[0][0] <= t + 1e-9:
            out.append(heapq.heappop(self._delayed)[2])
        return out

    _resigner = None

    def _resign(self, msg) -> None:
        """Recompute the CRC after changing the counter, so that only the counter is wrong."""
        if self._resigner is not None:
            self._resigner(msg)

    def on_valve_frame(self, frame, now: float):
        """Valve side: command frames received corrupted (the CRC check fails) while valve-crc is active."""
        for spec in self.specs:
            if spec.kind == "valve-crc" and spec.active(now) and frame.valid and frame.values \
                    and any(r.endswith(".valve_command") for r in frame.values):
                self._note(now, str(spec))
                return dataclasses.replace(frame, crc_ok=False, values={}, counter=None)
        return frame

    def on_spools(self, spools, t: float):
        return spools
