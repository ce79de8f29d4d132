"""The machine's life as sequences: operator requests, node kills and restarts, late joins and pauses,
with the nodes in separate processes on a real bus, judged from the frames a second listener records.

The fault matrix (exhil/judging/faults.py) proves each fault alone, from a clean start. This module drives
sequences of the things that happen to a machine between clean starts, and checks, after every step,
what must hold whatever came before (`Invariants`):

- valves open (VALVE_CMD with its enable) only while the ECU reports AUTO with its enable, and only after a
  START that the ECU carried out after this gateway joined the bus and after the last RESET;
- an E-stop request puts the valves to neutral within 2 periods (2 valve frames) from any state, and a
  RESET after it is honoured;
- every fault a gateway latched is on the bus in its GATEWAY_STATUS before it stops;
- a gateway that joins a clean bus (plant and ECU running, no E-stop) latches no fault (unless the
  recording shows the sensors' frames really silent for most of the sensor timeout: a host stall of a
  paused-and-resumed plant, which the gateway is right to latch);
- no node's log holds a traceback.

`LifecycleRig` runs one sequence. Nodes start as forks of a warm process (exhil/running/launch.py: `WarmLauncher`):
each is a process of its own with nothing but its fresh state, only Python's start-up and imports are
skipped, so a restart costs about 0.1 s instead of 2. Between steps the rig puts a marker frame on the bus (an ID the contract does
not know, one per step), so that the recording says exactly which frames came before and after each
action. hil_tests/test_lifecycle.py drives random sequences (hypothesis) and keeps shrunk failures as
regression sequences; `exhil faults --lifecycle` runs the named sequences of LIFECYCLE_CASES.

The nodes run in real time with a bench's relaxed timeouts (RELAXED_TIMING): this shared machine stalls
for several ms now and then, and the invariants count frames, not milliseconds, so they hold however the
machine stalls. The invariants themselves are the judge's (exhil/judging/judge.py: `Invariants`).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from dbc.codec import BusContract
from exhil.judging.judge import MARKER_ID, NODES, Event, Invariants
from exhil.running.launch import WarmLauncher

RELAXED_TIMING = {"sensor_timeout": 0.15, "valve_timeout": 0.1, "heartbeat_timeout": 0.2,
                  "overrun_streak": 1000, "max_counter_delta": 15}
ACTIONS = ("auto", "manual", "off", "estop", "reset", "start", "stop")
ANSWER_WAIT = 5.0          # s the rig's operator waits for the ECU's answer to a request (it returns with it)
RECORDING_RETRIES = 2      # a named sequence whose recording lost frames (the judge's, not the nodes') runs again


# ============================================================================ one sequence
@dataclass
class NodeProc:
    name: str
    pid: int
    incarnation: int
    log: Path
    report: Path | None
    marker: int                   # the marker sent just before it was started
    paused: bool = False
    ended: str | None = None      # "killed", "stopped" (SIGTERM), "exited"
    started_wall: float = 0.0     # wall time (time.time(): the clock of the frames' receive times) of its start


class LifecycleRig:
    """One sequence: plant, ECU and gateway as processes on one bus, an operator with two terminals,
    a recorder. Every action is a step, preceded by a marker frame; `check()` judges the recording."""

    def __init__(self, launcher: WarmLauncher, work: Path, bus: str, *, profile: str = "bench",
                 timing: dict | None = None, extra: dict | None = None):
        from exhil_lib.busio import open_bus
        from exhil.judging.bus_recorder import Recorder
        from exhil_lib.profile import load_profile
        self.launcher = launcher
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.profile = load_profile(profile).with_bus(bus)
        self.bus = bus
        self.timing = dict(RELAXED_TIMING if timing is None else timing)
        self.extra = extra or {}
        self.contract = BusContract.from_profile(self.profile)
        self.recorder = Recorder(self.profile.bus)
        self.recording_lost = 0          # frames the listener's socket dropped: the recording is not whole
        self._marker_bus = open_bus(self.profile.bus)
        self.nodes: dict[str, NodeProc] = {}
        self.ended: list[NodeProc] = []
        self.events: list[Event] = []
        self.marker = 0
        self.incarnations = {n: 0 for n in NODES}
        self.answers: list[tuple[str, str, object]] = []     # (terminal, action, RequestResult)
        self.answer_steps: list[int] = []                    # the marker of each request
        # judged at the timing the nodes run at: the profile's, with the overrides they are given
        self.invariants = Invariants.for_timing(self.contract,
                                                dataclasses.replace(self.profile.timing, **self.timing))
        self._fed = 0

    # ---------------------------------------------------------------- steps
    def _mark(self, kind: str, node: str | None = None, detail: str = "", incarnation: int = 0) -> int:
        import can
        self.marker += 1
        self.events.append(Event(self.marker, kind, node, detail, incarnation))
        self._marker_bus.send(can.Message(arbitration_id=MARKER_ID, is_extended_id=False,
                                          data=self.marker.to_bytes(4, "little")))
        return self.marker

    def _argv(self, name: str, report: Path | None) -> list[str]:
        common = ["--bus", self.bus, "--profile", str(self.profile.source), "--mode", "realtime", "--no-telemetry"]
        common += [f"--timing={k}={v}" for k, v in self.timing.items()]
        if name == "plant":
            return ["plant", *common, "--scenario", self.extra.get("scenario", "s1"), "--report", str(report)]
        if name == "ecu":
            return ["ecu", "run", *common]
        return ["gateway", *common, "--forever", "--report", str(report)]

    def running(self, name: str) -> bool:
        n = self.nodes.get(name)
        return n is not None and n.ended is None

    def start(self, name: str, *, wait: bool = True) -> None:
        """Start a node (a late join when the others run); with `wait`, until its first frame is heard."""
        if self.running(name):
            return
        self.incarnations[name] += 1
        k = self.incarnations[name]
        report = self.work / f"{name}{k}.json" if name in ("plant", "gateway") else None
        marker = self._mark("start", name, incarnation=k)
        log = self.work / f"{name}{k}.log"
        started = time.time()
        pid = self.launcher.spawn(self._argv(name, report), log)
        self.nodes[name] = NodeProc(name, pid, k, log, report, marker, started_wall=started)
        if wait:
            self._wait_heard(name)

    def _wait_heard(self, name: str, timeout: float = 5.0) -> bool:
        ids = {"plant": self.contract.frame_id("boom.position"), "ecu": self.contract.frame_id("ecu.mode"),
               "gateway": self.contract.frame_id("gateway.state")}[name]
        # its frames by their receive times (the kernel's): a recorder behind on a loaded host still appends
        # frames from before this start (a killed gateway's), and those are not this node's
        since = self.nodes[name].started_wall if name in self.nodes else time.time()
        start = max(0, len(self.recorder.frames) - 5000)           # its first frames may be in already
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            frames = self.recorder.frames
            n = len(frames)
            if any(m.arbitration_id == ids and m.timestamp >= since for _, m in frames[start:n]):
                return True
            start = n
            if self.launcher.returncode(self.nodes[name].pid) is not None:
                return False
            time.sleep(0.005)
        return False

    def kill(self, name: str) -> None:
        self._end(name, signal.SIGKILL, "killed")

    def stop(self, name: str) -> None:
        """A graceful stop (SIGTERM): the node says goodbye (the gateway its last status and neutral)."""
        self._end(name, signal.SIGTERM, "stopped")

    def _end(self, name: str, sig, how: str) -> None:
        self._end_all([name], sig, how)

    def _end_all(self, names, sig, how: str) -> None:
        """Signal the nodes, then wait until each has exited (SIGKILL after 10 s)."""
        procs = [self.nodes[n] for n in names if self.running(n)]
        for n in procs:
            self._mark("kill" if sig == signal.SIGKILL else "stop", n.name, incarnation=n.incarnation)
            try:
                if n.paused:
                    os.kill(n.pid, signal.SIGCONT)
                os.kill(n.pid, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + 10
        for n in procs:
            while self.launcher.returncode(n.pid) is None and time.monotonic() < end:
                time.sleep(0.005)
            if self.launcher.returncode(n.pid) is None:
                os.kill(n.pid, signal.SIGKILL)
            n.ended = how
            self.ended.append(n)

    def pause(self, name: str, seconds: float) -> None:
        """SIGSTOP for `seconds`, then SIGCONT: a node that hangs for a while (a stalled computer)."""
        n = self.nodes.get(name)
        if n is None or n.ended is not None:
            return
        self._mark("pause", name, f"{seconds:.3f}", n.incarnation)
        os.kill(n.pid, signal.SIGSTOP)
        n.paused = True
        time.sleep(seconds)
        os.kill(n.pid, signal.SIGCONT)
        n.paused = False
        self._mark("resume", name, incarnation=n.incarnation)

    def request(self, action: str, terminal: str = "A") -> object:
        """An operator request from one of two terminals. Each is what `exhil ecu ACTION` is: a new
        client, its own number, its counter from 0 (two requests within 100 ms: the ECU refuses the
        second as too soon, and its client sends it again once the spacing has passed)."""
        from ecu_sim.client import EcuClient
        step = self._mark("request", "ecu", f"{terminal}:{action}")
        # the client returns with the ECU's answer; a loaded host may starve the ECU for seconds, and a
        # request not acknowledged in that time is the host's doing, not the ECU's (the invariants judge
        # what the ECU did in its status frames)
        wait = ANSWER_WAIT if self.running("ecu") else 0.02
        with EcuClient(self.profile) as client:
            result = client.request(action, wait=wait)
        self.answers.append((terminal, action, result))
        self.answer_steps.append(step)
        return result

    def refused(self) -> list[str]:
        """The requests the ECU did not carry out, but those it was right to refuse because the recording
        shows the gateway silent for its heartbeat timeout or longer since the previous request (a host
        that starved the gateway: the ECU left AUTO, as it must)."""
        out = []
        for step, (_, action, r) in zip(self.answer_steps, self.answers):
            if r.accepted:
                continue
            if r.result in ("REFUSED_NOT_AUTO", "REFUSED_NO_GATEWAY") and self.invariants.gateway_fell_silent(step):
                continue
            out.append(f"{action}: {r.message}")
        return out

    def wait(self, seconds: float) -> None:
        self._mark("wait", None, f"{seconds:.3f}")
        time.sleep(seconds)

    def settle(self, seconds: float = 0.015) -> None:
        """Let what the last step caused reach the recording (the nodes react within a few periods)."""
        time.sleep(seconds)

    # ---------------------------------------------------------------- judging
    def check(self) -> list[str]:
        """Every violation of the invariants in the recording so far, one line each."""
        frames = self.recorder.frames
        n = len(frames)
        self.invariants.feed(frames[self._fed:n], self.events)
        self._fed = n
        self.recording_lost = self.recorder.dropped() or 0
        if self.recording_lost:
            # the listener fell behind the bus and its socket dropped frames: what is judged is not what
            # happened (an ECU frame missing reads as a mode never left), so it is not judged at all
            return [f"the recording lost {self.recording_lost} frames (the listener fell behind on this host): "
                    f"the sequence is not judged"]
        return list(self.invariants.violations)

    def crashed(self) -> list[str]:
        """The nodes whose log shows an exception that escaped."""
        out = []
        for n in [*self.ended, *self.nodes.values()]:
            if n.log.exists() and "Traceback (most recent call last)" in n.log.read_text(errors="replace"):
                out.append(f"{n.name}{n.incarnation}: a traceback in {n.log}")
        return sorted(set(out))

    def close(self) -> list[str]:
        """Stop every node gracefully, then give the violations of the whole sequence."""
        self._end_all(NODES[::-1], signal.SIGTERM, "stopped")
        time.sleep(0.05)
        # the recording whole before the last judgement: a recorder behind on a loaded host still holds
        # the end (the gateways' last status frames) in its socket
        self.recorder.close()
        problems = self.check()
        self._marker_bus.shutdown()
        # the enable chain's wire of this rig's bus: an ECU that was killed last (no goodbye) left it behind
        from exhil_lib.enable_chain import wire_dir, wire_name
        (wire_dir() / wire_name(self.profile.bus)).unlink(missing_ok=True)
        if self.recording_lost:
            return problems + self.crashed()
        return self.invariants.finish(self.ended) + self.crashed()


# ============================================================================ named sequences
@dataclass
class LifecycleCase:
    name: str
    steps: list[tuple]            # ("request", action, terminal) | ("kill"|"stop"|"start", node) |
                                  # ("pause", node, seconds) | ("wait", seconds)
    expect: dict = field(default_factory=dict)


LIFECYCLE_CASES = [
    LifecycleCase("requests from separate processes take effect in order",
                  [("request", "manual", "A"), ("request", "estop", "B"), ("request", "reset", "A"),
                   ("request", "auto", "B"), ("request", "start", "A"), ("wait", 0.3)]),
    LifecycleCase("E-stop in MANUAL, reset, E-stop in AUTO mid-cycle",
                  [("request", "manual", "A"), ("request", "estop", "A"), ("request", "reset", "A"),
                   ("request", "auto", "A"), ("request", "start", "A"), ("wait", 0.3), ("request", "estop", "B"),
                   ("wait", 0.1), ("request", "reset", "B")]),
    LifecycleCase("AUTO alone moves nothing", [("request", "auto", "A"), ("wait", 0.5)]),
    LifecycleCase("a gateway restarted after a RESET waits for a new START",
                  [("request", "auto", "A"), ("request", "start", "A"), ("wait", 0.3), ("request", "reset", "A"),
                   ("kill", "gateway"), ("start", "gateway"), ("request", "auto", "A"), ("wait", 0.4)]),
    LifecycleCase("a gateway that joins a running bus latches nothing",
                  [("kill", "gateway"), ("wait", 1.0), ("start", "gateway"), ("wait", 0.3)]),
    LifecycleCase("a gateway stopped with a latched fault says so first",
                  [("request", "auto", "A"), ("request", "start", "A"), ("wait", 0.2), ("request", "estop", "A"),
                   ("wait", 0.05), ("stop", "gateway")]),
    LifecycleCase("the ECU restarts under a running gateway",
                  [("request", "auto", "A"), ("request", "start", "A"), ("wait", 0.2), ("kill", "ecu"),
                   ("wait", 0.5), ("start", "ecu"), ("request", "auto", "A"), ("wait", 0.3)]),
]


def run_steps(rig: LifecycleRig, steps: list[tuple]) -> None:
    for step in steps:
        kind, *args = step
        if kind == "request":
            rig.request(args[0], args[1] if len(args) > 1 else "A")
        elif kind in ("kill", "stop", "start"):
            getattr(rig, kind)(args[0])
        elif kind == "pause":
            rig.pause(args[0], float(args[1]))
        elif kind == "wait":
            rig.wait(float(args[0]))
        else:
            raise ValueError(f"unknown lifecycle step {step!r}")
        rig.settle()


def run_cases(cases=None, *, only=None, progress=print, workdir: Path | None = None) -> list[dict]:
    """The named sequences (`exhil faults --lifecycle`): each on its own bus, judged; one dict a case."""
    import tempfile
    cases = list(cases if cases is not None else LIFECYCLE_CASES)
    if only:
        cases = [c for c in cases if any(o.lower() in c.name.lower() for o in only)]
    work = Path(workdir or tempfile.mkdtemp(prefix="exhil-lifecycle-"))
    launcher = WarmLauncher()
    out = []
    try:
        for n, case in enumerate(cases):
            t = time.monotonic()
            progress(f"[{n + 1}/{len(cases)}] {case.name} ...")
            for attempt in range(1 + RECORDING_RETRIES):
                rig = LifecycleRig(launcher, work / f"seq{n:02d}-{attempt}", f"udp_multicast:239.74.167.{10 + n}:{43500 + n}")
                start_all(rig)
                run_steps(rig, case.steps)
                problems = rig.close()
                if not rig.recording_lost:
                    break
                progress(f"    the recording lost {rig.recording_lost} frames (the listener fell behind on this "
                         f"host, not the nodes): the sequence runs again")
            refused = rig.refused()
            out.append({"name": case.name, "steps": [list(s) for s in case.steps], "violations": problems,
                        "refused": refused, "ok": not problems and not refused,
                        "seconds": round(time.monotonic() - t, 2)})
            progress(f"    {'ok' if out[-1]['ok'] else 'FAILED'} ({out[-1]['seconds']:.1f} s)"
                     + "".join(f"\n    {x}" for x in problems + refused))
    finally:
        launcher.close()
    return out


def start_all(rig: LifecycleRig) -> None:
    """A sequence begins with the machine running: plant, ECU, then the gateway (OFF, no cycle)."""
    for name in NODES:
        rig.start(name, wait=False)
    for name in NODES:
        rig._wait_heard(name)
    rig.settle(0.05)

