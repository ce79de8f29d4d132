"""The machine's life as sequences: operator requests, node kills and restarts, late joins and pauses,
with the nodes in separate processes on a real bus, judged from the frames a second listener records.

The fault matrix (exhil/faults.py) proves each fault alone, from a clean start. This module drives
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

`Bench` runs one sequence. Nodes start as forks of a warm process (`Launcher`): each is a process of its
own with nothing but its fresh state, only Python's start-up and imports are skipped, so a restart costs
about 0.1 s instead of 2. Between steps the bench puts a marker frame on the bus (an ID the contract does
not know, one per step), so that the recording says exactly which frames came before and after each
action. hil_tests/test_lifecycle.py drives random sequences (hypothesis) and keeps shrunk failures as
regression sequences; `exhil faults --lifecycle` runs the named sequences of LIFECYCLE_CASES.

The nodes run in real time with a bench's relaxed timeouts (RELAXED_TIMING): this shared machine stalls
for several ms now and then, and the invariants count frames, not milliseconds, so they hold however the
machine stalls. `python -m exhil.lifecycle --launcher` is the warm process (internal).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dbc.codec import BusContract, choice_table
from exhil_lib import roles

RELAXED_TIMING = {"sensor_timeout": 0.15, "valve_timeout": 0.1, "heartbeat_timeout": 0.2,
                  "overrun_streak": 1000, "max_counter_delta": 15}
MARKER_ID = 0x7FE          # the bench's step marker: an ID no contract here maps
NODES = ("plant", "ecu", "gateway")
ACTIONS = ("auto", "manual", "off", "estop", "reset", "start", "stop")
REACTION_FRAMES = 2        # a change the gateway must act on: at most this many valve frames later
ANSWER_WAIT = 5.0          # s the bench's operator waits for the ECU's answer to a request (it returns with it)
RECORDING_RETRIES = 2      # a named sequence whose recording lost frames (the judge's, not the nodes') runs again


# ============================================================================ the warm launcher
class Launcher:
    """Node processes on request, forked from a warm process (its modules imported, the compiled plant
    loaded). `spawn` returns the pid; `returncode` reaps and answers; the forks die with the launcher,
    which dies with this process."""

    def __init__(self):
        from exhil.run import _die_with_parent
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "exhil.lifecycle", "--launcher"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1, env=env,
                                     preexec_fn=_die_with_parent)
        ready = self.proc.stdout.readline()
        if ready.strip() != "ready":
            raise RuntimeError(f"the node launcher did not start: {ready!r}")

    def _ask(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def spawn(self, argv: list[str], log: Path) -> int:
        return self._ask(op="spawn", argv=argv, log=str(log))["pid"]

    def returncode(self, pid: int) -> int | None:
        return self._ask(op="poll", pid=pid)["rc"]

    def popen(self, argv: list[str], log: Path) -> "Launched":
        """A node process, as subprocess.Popen would give it (pid, poll, wait)."""
        return Launched(self, self.spawn(argv, log))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class Launched:
    """A process the launcher forked, with the part of subprocess.Popen's interface the tools use."""

    def __init__(self, launcher: Launcher, pid: int):
        self.launcher, self.pid, self.returncode = launcher, pid, None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self.launcher.returncode(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() > end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.005)
        return self.returncode


def _serve() -> int:
    """The warm process: import what the nodes need, load the compiled plant, then fork on request."""
    from exhil.run import _die_with_parent
    _die_with_parent()
    import importlib
    import numpy as np
    from exhil_lib.machine import load_machine
    from exhil.run import RunConfig, build_control, resolve_profile
    from plant_server.model import ExcavatorPlant
    # what the commands import when they run: imported once here, shared by every fork
    for module in ("exhil.node_commands", "exhil.run", "ecu_sim.node", "ecu_sim.client", "gateway.node", "plant_server.node",
                   "plant_server.faults", "exhil.telemetry.cli", "exhil_lib.rt", "can.interfaces.udp_multicast"):
        importlib.import_module(module)
    profile = resolve_profile(RunConfig())
    build_control(profile, RunConfig())
    plant = ExcavatorPlant(load_machine(profile.machine))
    plant.reset(np.array([0.3, 0.3, 0.3]))
    plant.step(0.001, np.zeros(3), np.zeros(3))
    exits: dict[int, int] = {}
    # the heap the forks share, collected and frozen once: a node's own collection at the start of its
    # loop then scans only what it built itself, and no fork copies every page by touching it
    import gc
    gc.collect()
    gc.freeze()
    print("ready", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        _reap(exits)
        if req["op"] == "spawn":
            sys.stdout.flush()
            pid = os.fork()
            if pid == 0:
                _become_node(req["argv"], req["log"])
            reply = {"pid": pid}
        else:
            pid = int(req["pid"])
            for _ in range(2):
                if pid not in exits:
                    _reap(exits)
            reply = {"rc": exits.get(pid)}
        print(json.dumps(reply), flush=True)
    return 0


def _reap(exits: dict) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        exits[pid] = os.waitstatus_to_exitcode(status)


def _become_node(argv: list[str], log: str) -> None:
    """In the fork: a node process of its own (own session, own log), dying with the launcher."""
    try:
        os.setsid()
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)      # PR_SET_PDEATHSIG
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        from exhil.node_commands import main
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # noqa: BLE001 - the node's own traceback, in its log, is the evidence
        import traceback
        traceback.print_exc()
        rc = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(locals().get("rc") or 0)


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


@dataclass
class Event:
    marker: int
    kind: str                     # start, kill, stop, pause, request, wait
    node: str | None = None
    detail: str = ""
    incarnation: int = 0


class Bench:
    """One sequence: plant, ECU and gateway as processes on one bus, an operator with two terminals,
    a recorder. Every action is a step, preceded by a marker frame; `check()` judges the recording."""

    def __init__(self, launcher: Launcher, work: Path, bus: str, *, profile: str = "bench",
                 timing: dict | None = None, extra: dict | None = None):
        from exhil_lib.busio import open_bus
        from exhil.bus_recorder import Recorder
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
        # a peer paused for half its timeout or more may be taken as silent: the bus is not clean after it
        self.invariants = Invariants(self.contract, silent_after={"plant": 0.5 * self.timing["sensor_timeout"],
                                                                  "ecu": 0.5 * self.timing["heartbeat_timeout"]},
                                     sensor_timeout=self.timing["sensor_timeout"],
                                     heartbeat_timeout=self.timing["heartbeat_timeout"])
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
        # the enable chain's wire of this bench: an ECU that was killed last (no goodbye) left it behind
        from exhil_lib.enable_chain import wire_dir, wire_name
        (wire_dir() / wire_name(self.profile.bus)).unlink(missing_ok=True)
        if self.recording_lost:
            return problems + self.crashed()
        return self.invariants.finish(self.ended) + self.crashed()


# ============================================================================ the invariants
class Invariants:
    """The rules a recording of a sequence must keep, fed the recorded frames in order, step by step.

    Periods are counted in valve frames: the gateway sends one a tick, so "within 2 periods" is "within
    2 valve frames" however this machine stalls. Events (the bench's markers) say which gateway is on the
    bus, and which nodes run."""

    def __init__(self, contract: BusContract, silent_after: dict[str, float] | None = None,
                 sensor_timeout: float | None = None, heartbeat_timeout: float | None = None):
        self.c = contract
        self.silent_after = silent_after or {}      # node -> the shortest pause that its peers may see as silence
        # the plant's position frames silent on the bus this long: a sensor timeout is the right answer,
        # whatever the step asked (this shared host stalls a paused-and-resumed process now and then)
        self.silent_bus = 0.8 * sensor_timeout if sensor_timeout else None
        self.position_ids = {contract.frame_id(r) for r in roles.POSITION}
        self.last_position_t = None
        self._t = 0.0                               # the arrival time of the frame being judged
        self.valve_ids = {contract.frame_id(r) for r in roles.VALVE_COMMAND}
        self.enable_roles = [r for r in roles.VALVE_ENABLE if contract.has_role(r)]
        self.ids = {"ecu": contract.frame_id("ecu.mode"), "gateway": contract.frame_id("gateway.state"),
                    "request": contract.frame_id("bench.request")}
        self.wanted = self.valve_ids | set(self.ids.values())
        self.modes = {v: k for k, v in choice_table(contract, "ecu.mode").items()}
        self.requests = {v: k for k, v in choice_table(contract, "bench.request").items()}
        self.results = {v: k for k, v in choice_table(contract, "ecu.request_result").items()} \
            if contract.has_role("ecu.request_result") else {}
        self.fault_names = {v: k for k, v in choice_table(contract, "gateway.fault").items()}
        self.violations: list[str] = []
        self.step = 0
        self.up = {n: False for n in NODES}         # running and not paused, as the markers tell
        self.alive = {n: False for n in NODES}      # started and not yet killed or stopped (paused or not)
        self.gw_inc = 0
        self.ecu = None                             # the ECU's last status
        self.start_ok = False                       # a START since this gateway joined and since the last RESET
        self.after_reset = None                     # valve frames since a RESET took the START away
        self.after_disallow = None                  # valve frames since the ECU stopped enabling (None: enabled)
        self.estop_request = None                   # [step, ECU status frames since] of an E-stop asked, not yet shown
        self.after_estop = None                     # valve frames since the ECU first said ESTOP
        self.reset_request = None                   # [step, ECU status frames since, its counter] of a RESET
                                                    # after an E-stop
        self.clean_join = None                      # the gateway that joined a clean bus, while it stays clean
        self.heartbeat_timeout = heartbeat_timeout
        self.last_gateway_t = None                  # receive time of the last GATEWAY_STATUS
        self.gateway_silences: list[tuple[int, float]] = []   # (step, gap s) of each gap >= the heartbeat timeout
        self.statuses: dict[int, set[int]] = {}     # gateway incarnation -> fault codes it put on the bus
        self._events: dict[int, Event] = {}

    def _sensors_fell_silent(self) -> bool:
        """No position frame on the bus for silent_bus s, up to the frame being judged."""
        return (self.silent_bus is not None and self.last_position_t is not None
                and self._t - self.last_position_t >= self.silent_bus)

    def _say(self, text: str) -> None:
        self.violations.append(f"step {self.step}: {text}")

    def feed(self, frames, events: list[Event]) -> None:
        for e in events:
            self._events[e.marker] = e
        for t, msg in frames:
            fid = msg.arbitration_id
            self._t = msg.timestamp or t            # the kernel's receive time (udp_multicast): no recorder stall
            if fid in self.position_ids:
                if self._sensors_fell_silent():
                    self.clean_join = None          # the bus was not clean: the sensors fell silent
                self.last_position_t = t
            elif fid == MARKER_ID and not msg.is_extended_id:
                self._marker(int.from_bytes(msg.data[:4], "little"))
            elif fid in self.wanted:
                f = self.c.decode(msg)
                if f is not None and f.valid:
                    if fid in self.valve_ids:
                        self._valve(f.values)
                    elif fid == self.ids["ecu"]:
                        self._ecu(f.values)
                    elif fid == self.ids["gateway"]:
                        self._gateway_heard()
                        self._gateway(f.values)
                    else:
                        self._request(f.values, f.counter)

    def _marker(self, marker: int) -> None:
        self.step = marker
        e = self._events.get(marker)
        if e is None:
            return
        if e.kind in ("start", "resume"):
            self.up[e.node] = True
        elif e.kind in ("kill", "stop", "pause"):
            self.up[e.node] = False
        if e.kind == "start":
            self.alive[e.node] = True
        elif e.kind in ("kill", "stop"):
            self.alive[e.node] = False
            if e.node in ("plant", "ecu"):
                self.clean_join = None              # a peer that goes silent: no clean bus any more
        if e.kind == "pause" and e.node in self.silent_after and float(e.detail) >= self.silent_after[e.node]:
            self.clean_join = None                  # long enough to time out: a fault is the right answer
        if e.kind == "start" and e.node == "gateway":
            self.gw_inc, self.start_ok, self.after_reset = e.incarnation, False, None
            clean = self.up["plant"] and self.up["ecu"] and not (self.ecu and self.ecu["estop"])
            self.clean_join = self.gw_inc if clean else None
        if e.kind == "start" and e.node == "ecu":
            self.ecu, self.start_ok, self.after_reset = None, False, None    # a new ECU: a new count, OFF
        if e.kind == "request" and e.detail.endswith(":estop"):
            self.clean_join = None

    def _request(self, v: dict, counter: int | None) -> None:
        name = self.requests.get(int(v["bench.request"]))
        if not self.up["ecu"]:
            return                                   # nobody to honour it (killed or paused)
        if name == "ESTOP" and self.estop_request is None and not (self.ecu and self.ecu["estop"]):
            self.estop_request = [self.step, 0]
        elif name == "RESET" and self.ecu and self.ecu["estop"]:
            self.reset_request = [self.step, 0, counter or 0, int(v.get("bench.client", 0))]

    def _ecu(self, v: dict) -> None:
        new = {"mode": self.modes.get(int(v["ecu.mode"])), "enable": bool(v.get("ecu.enable", 0)),
               "estop": bool(v.get("ecu.estop", 0)), "reset_seq": int(v.get("ecu.reset_seq", 0)),
               "cycle_seq": int(v.get("ecu.cycle_seq", 0)), "request": bool(v.get("ecu.cycle_request", 0))}
        old = self.ecu
        if old is not None:
            if new["reset_seq"] != old["reset_seq"]:
                if self.start_ok:
                    self.after_reset = 0             # a RESET: every start before it is spent (the
                self.start_ok = False                # gateway has REACTION_FRAMES to see it)
            elif new["cycle_seq"] != old["cycle_seq"] and new["request"] and self.alive["gateway"]:
                self.start_ok, self.after_reset = True, None    # a START carried out after this gateway joined
        enabled = new["mode"] == "AUTO" and new["enable"] and not new["estop"]
        if not enabled and self.after_disallow is None:
            self.after_disallow = 0
        elif enabled:
            self.after_disallow = None
        if new["estop"]:
            if self.after_estop is None:
                self.after_estop = 0
            self.estop_request = None
        else:
            self.after_estop = None
        if self.estop_request is not None:
            self.estop_request[1] += 1
            if self.estop_request[1] > 3:
                self.violations.append(f"step {self.estop_request[0]}: an E-stop request the ECU did not honour "
                                       f"(3 status frames later it reports {new['mode']})")
                self.estop_request = None
        if self.reset_request is not None:
            self.reset_request[1] += 1
            if not new["estop"]:
                self.reset_request = None
            elif self._answered_too_soon(v, "RESET", self.reset_request[2], self.reset_request[3]):
                # the ECU refused that frame as too soon after the request before it (within 100 ms: two
                # terminals) and said so; the client sends it again once the spacing has passed
                # (ecu_sim/client.py), and that frame is the request to honour
                self.reset_request = None
            elif self.reset_request[1] > 3:
                self.violations.append(f"step {self.reset_request[0]}: a RESET after an E-stop that the ECU did "
                                       f"not honour (3 status frames later it still reports ESTOP)")
                self.reset_request = None
        self.ecu = new

    def _answered_too_soon(self, v: dict, request: str, counter: int, client: int) -> bool:
        """The ECU's status echoes `request` with `counter` of `client`, refused as too soon."""
        return (self.results.get(int(v.get("ecu.request_result", 0))) == "REFUSED_TOO_SOON"
                and self.requests.get(int(v.get("ecu.request_code", -1))) == request
                and int(v.get("ecu.request_counter", -1)) == counter
                and int(v.get("ecu.request_client", 0)) == client)

    def _gateway_heard(self) -> None:
        last, self.last_gateway_t = self.last_gateway_t, self._t
        if last is not None and self.heartbeat_timeout and self._t - last >= self.heartbeat_timeout \
                and self.alive["gateway"]:
            self.gateway_silences.append((self.step, self._t - last))

    def gateway_fell_silent(self, step: int) -> bool:
        """The gateway's status frames stopped for its heartbeat timeout or longer around request `step`
        (from the request before it to the one after): the ECU was right to leave AUTO."""
        return any(step - 2 <= s <= step + 1 for s, _ in self.gateway_silences)

    def _gateway(self, v: dict) -> None:
        code = int(v.get("gateway.fault", 0))
        self.statuses.setdefault(self.gw_inc, set()).add(code)
        if code and self.clean_join == self.gw_inc:
            name = self.fault_names.get(code, str(code))
            if name == "SENSOR_TIMEOUT" and self._sensors_fell_silent():
                pass                                # the sensors' frames really stopped that long
            elif not (name == "ESTOP" and self.ecu and self.ecu["estop"]):
                self._say(f"gateway {self.gw_inc} joined a clean bus and latched {name}")
            self.clean_join = None

    def _valve(self, v: dict) -> None:
        if self.after_disallow is not None:
            self.after_disallow += 1
        if self.after_estop is not None:
            self.after_estop += 1
        if self.after_reset is not None:
            self.after_reset += 1
        if not all(bool(v.get(r, 1)) for r in self.enable_roles):
            return                                   # neutral, enable off
        mode = self.ecu["mode"] if self.ecu else "none heard"
        if self.after_disallow is not None and self.after_disallow > REACTION_FRAMES:
            self._say(f"valves open (gateway {self.gw_inc}) {self.after_disallow} valve frames after the ECU stopped "
                      f"enabling them (mode {mode})")
            self.after_disallow = None               # said once
        if self.after_estop is not None and self.after_estop > REACTION_FRAMES:
            self._say(f"valves open {self.after_estop} valve frames after the ECU reported the E-stop")
            self.after_estop = None
        if not self.start_ok and not (self.after_reset is not None and self.after_reset <= REACTION_FRAMES):
            self._say(f"valves open (gateway {self.gw_inc}, ECU mode {mode}) without a START since the gateway "
                      f"joined and since the last RESET")
            self.start_ok = True                     # said once

    def finish(self, ended: list) -> list[str]:
        """The end of the sequence: every fault a gateway latched was on the bus before it stopped."""
        for n in ended:
            if n.name != "gateway" or n.ended != "stopped" or n.report is None:
                continue                             # a killed gateway cannot say goodbye
            if not n.report.exists():
                self.violations.append(f"gateway {n.incarnation} stopped without writing its report")
                continue
            latched = json.loads(n.report.read_text())["loop"]["faults"]["events"]
            seen = self.statuses.get(n.incarnation, set())
            for ev in latched:
                code = next((k for k, name in self.fault_names.items() if name == ev["fault"]), None)
                if code not in seen:
                    self.violations.append(f"gateway {n.incarnation} latched {ev['fault']} ({ev['reason']}) and "
                                           f"stopped without saying so in a GATEWAY_STATUS")
        return self.violations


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


def run_steps(bench: Bench, steps: list[tuple]) -> None:
    for step in steps:
        kind, *args = step
        if kind == "request":
            bench.request(args[0], args[1] if len(args) > 1 else "A")
        elif kind in ("kill", "stop", "start"):
            getattr(bench, kind)(args[0])
        elif kind == "pause":
            bench.pause(args[0], float(args[1]))
        elif kind == "wait":
            bench.wait(float(args[0]))
        else:
            raise ValueError(f"unknown lifecycle step {step!r}")
        bench.settle()


def run_cases(cases=None, *, only=None, progress=print, workdir: Path | None = None) -> list[dict]:
    """The named sequences (`exhil faults --lifecycle`): each on its own bus, judged; one dict a case."""
    import tempfile
    cases = list(cases if cases is not None else LIFECYCLE_CASES)
    if only:
        cases = [c for c in cases if any(o.lower() in c.name.lower() for o in only)]
    work = Path(workdir or tempfile.mkdtemp(prefix="exhil-lifecycle-"))
    launcher = Launcher()
    out = []
    try:
        for n, case in enumerate(cases):
            t = time.monotonic()
            progress(f"[{n + 1}/{len(cases)}] {case.name} ...")
            for attempt in range(1 + RECORDING_RETRIES):
                bench = Bench(launcher, work / f"seq{n:02d}-{attempt}", f"udp_multicast:239.74.167.{10 + n}:{43500 + n}")
                start_all(bench)
                run_steps(bench, case.steps)
                problems = bench.close()
                if not bench.recording_lost:
                    break
                progress(f"    the recording lost {bench.recording_lost} frames (the listener fell behind on this "
                         f"host, not the nodes): the sequence runs again")
            refused = bench.refused()
            out.append({"name": case.name, "steps": [list(s) for s in case.steps], "violations": problems,
                        "refused": refused, "ok": not problems and not refused,
                        "seconds": round(time.monotonic() - t, 2)})
            progress(f"    {'ok' if out[-1]['ok'] else 'FAILED'} ({out[-1]['seconds']:.1f} s)"
                     + "".join(f"\n    {x}" for x in problems + refused))
    finally:
        launcher.close()
    return out


def start_all(bench: Bench) -> None:
    """A sequence begins with the machine running: plant, ECU, then the gateway (OFF, no cycle)."""
    for name in NODES:
        bench.start(name, wait=False)
    for name in NODES:
        bench._wait_heard(name)
    bench.settle(0.05)


if __name__ == "__main__":
    if sys.argv[1:] == ["--launcher"]:
        sys.exit(_serve())
    sys.exit("python -m exhil.lifecycle --launcher (internal: the warm process of exhil/lifecycle.py)")
