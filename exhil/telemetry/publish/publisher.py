"""Telemetry off the loop's process: per-node sinks in shared memory, one publisher process.

    tel = Telemetry("bench")                       # starts the publisher process (pubproc.py) on first use
    gateway = GatewayNode(..., telemetry=tel)      # the node binds its sink: tel.bind(node)
    ... the node's tick calls sink.offer(...)      # one row into shared memory (sinks.py), nothing else
    tel.close()                                    # "end" events, tokens withdrawn, the process ends

The loop's process holds no Zenoh session and runs no thread for telemetry: a node's tick writes one
fixed-layout row into its ring in shared memory (sinks.py) and goes on. The publisher process, which
this object starts (and which dies with this process: PR_SET_PDEATHSIG, and the end of its stdin when
this process goes), owns the Zenoh session; it reads the rings, batches, publishes, answers `info`
and relays the ECU's operator requests (pubproc.py). One publisher process serves all the nodes of
this process (an embedded run has three). Setting up, binding and closing talk to it over a pipe,
outside the loop.

One node of each kind per Telemetry: binding a new gateway (plant, ECU) ends the previous one's stream.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys

from exhil.running.helper_process import Helper, HelperError
from exhil.telemetry import schema
from exhil.telemetry.access import LOOPBACK_FLAG, CommandsRefused, command_access
from exhil.telemetry.config import ZenohSettings
from exhil.telemetry.publish.sinks import ECU_ACTIONS, EcuSink, GatewaySink, PlantSink  # noqa: F401 (re-exported)

log = logging.getLogger("exhil.telemetry")

START_TIMEOUT = 60.0        # s: the publisher process imports zenoh and opens its session (a loaded machine)


class Telemetry:
    """One per process: the publisher process and the sinks of the nodes in this process."""

    def __init__(self, machine: str = "bench", settings: ZenohSettings | None = None, *,
                 batch_period: float = 0.01, lockstep_batch_period: float = 0.05, ring_capacity: int = 8192,
                 commands: bool = False, unauthenticated_loopback: bool = False,
                 status_period: float = 1.0, loop_period: float = 0.1, required: bool = False):
        self.machine = schema.valid_machine(machine)
        self.settings = settings or ZenohSettings()
        # the ECU's request queryable only on a session that keeps strangers out (access.py): refused here,
        # before anything starts, in one line (CommandsRefused)
        self.commands = bool(commands or unauthenticated_loopback)
        self.unauthenticated_loopback = bool(unauthenticated_loopback)
        self.access = command_access(self.settings, unauthenticated_loopback=self.unauthenticated_loopback) \
            if self.commands else None
        self.batch_period = batch_period                    # real time (and before a clock runs)
        self.lockstep_batch_period = lockstep_batch_period  # lockstep: the loop runs flat out, batch more
        self.ring_capacity = ring_capacity
        self.status_period = status_period
        self.loop_period = loop_period
        self.required = required            # True: a session that cannot be opened is an error
        self.error: str | None = None       # why the telemetry is off, if it is
        self._helper: Helper | None = None
        self._sinks: dict[str, object] = {}
        self._closed = False
        self.run_info: dict = {}

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "Telemetry":
        """Start the publisher process and let it open its Zenoh session. If Zenoh cannot be reached (a
        client whose router is down), the run goes on without telemetry: a warning, and `bind` gives the
        nodes no sink (`required`: ConnectionError instead). With `commands`, CommandsRefused instead: the
        session did not open, or the router forwarded this identity's command query (access.py)."""
        if self._helper is None and self.error is None and not self._closed:
            if self.access is not None and self.access.warning:
                print(self.access.warning.format(machine=self.machine), file=sys.stderr, flush=True)
            helper = Helper.start("exhil.telemetry.publish.pubproc")
            try:
                reply = helper.call({"op": "open", "machine": self.machine,
                                     "settings": dataclasses.asdict(self.settings),
                                     "batch_period": self.batch_period,
                                     "lockstep_batch_period": self.lockstep_batch_period,
                                     "status_period": self.status_period, "loop_period": self.loop_period,
                                     "commands": self.commands,
                                     "access": self.access.describe if self.access else None,
                                     "probe": bool(self.access and self.access.probe)}, timeout=START_TIMEOUT)
            except HelperError as exc:
                reply = {"error": f"the telemetry publisher process failed to start: {exc}"}
            if "error" in reply:
                helper.stop(timeout=5)
                self.error = reply["error"]
                if reply.get("commands_refused"):
                    raise CommandsRefused(self.error)
                if self.commands:          # asked for a command path: not without one (an operator relies on it)
                    raise CommandsRefused(f"--zenoh-commands: {self.error}: the ECU does not start without "
                                          f"its command path")
                if self.required:
                    raise ConnectionError(self.error)
                log.warning("telemetry is off for this run: %s", self.error)
                return self
            self._helper = helper
        return self

    def __enter__(self) -> "Telemetry":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Every node's stream ends (its last rows, status and `end` event published), then the
        publisher process closes its session and exits."""
        if self._closed:
            return
        self._closed = True
        for s in list(self._sinks.values()):
            s.finish()
        if self._helper is not None:
            try:
                self._helper.call({"op": "close"}, timeout=15)
            except HelperError as exc:
                log.warning("telemetry: closing the publisher process: %s", exc)
            self._helper.stop()
            self._helper = None

    def helper_alive(self) -> bool:
        return self._helper is not None and self._helper.alive()

    def _call(self, msg: dict, timeout: float = 30.0) -> dict | None:
        if self._helper is None:
            return None
        try:
            return self._helper.call(msg, timeout=timeout)
        except HelperError as exc:
            log.warning("telemetry: %s", exc)
            return None

    # ------------------------------------------------------------------ composition hooks
    def for_run(self, cfg=None, profile=None, *, declared: bool = False) -> "Telemetry":
        """What the run is (for the nodes' `info`, and `exhil report`). exhil.running.run.run calls it with the
        profile as given (declared=True: the keys of its --json); the builders call it again with the
        profile a node actually got (an embedded run's private channel): that one only fills in what
        is missing, and adds `bus_actual`."""
        info = {}
        if cfg is not None:
            from exhil.running.run import gain_set      # here: exhil.running.run builds the nodes that bind to this module
            info.update({"scenario": cfg.scenario, "controller": cfg.controller, "mode": cfg.mode,
                         "feedforward": cfg.feedforward, "gains": gain_set(cfg)})
        if profile is not None:
            from exhil.live.gate import panel_allowed
            info.update({"profile": profile.name, "machine_model": profile.machine,
                         "live_panel": panel_allowed(profile),
                         "bus": {"interface": profile.bus.interface, "channel": profile.bus.channel}})
            if cfg is not None:
                try:
                    from exhil.running.run import choose_processes
                    info["processes"] = choose_processes(cfg, profile)
                except Exception:  # noqa: BLE001 - descriptive only
                    pass
        if declared:
            self.run_info = info
            self._declared = True
        elif self._declared:
            self._declared = False
            if "bus" in info:
                self.run_info["bus_actual"] = info.pop("bus")
            info.pop("processes", None)
            for k, v in info.items():
                self.run_info.setdefault(k, v)
        else:
            self.run_info = info
        if self._helper is not None:
            self._call({"op": "run", "info": self.run_info})
        return self

    _declared = False

    def bind(self, node):
        """The sink for `node` (a GatewayNode, PlantNode or EcuNode), declared on Zenoh by the publisher."""
        kind = type(node).__name__
        cls = {"GatewayNode": GatewaySink, "PlantNode": PlantSink, "EcuNode": EcuSink}.get(kind)
        if cls is None:
            raise TypeError(f"no telemetry for {kind}")
        self.open()
        if self._helper is None:
            return None                      # telemetry off (see open): the node runs without
        old = self._sinks.pop(cls.node_name, None)
        if old is not None:
            old.finish()
        sink = cls(self, node)
        try:
            config = sink.config()
        except Exception as exc:  # noqa: BLE001 - descriptive only
            config = {"error": f"{type(exc).__name__}: {exc}"}
        reply = self._call({"op": "bind", "node": sink.node_name, "pid": os.getpid(), "layout": sink.layout(),
                            "config": config, "run": self.run_info})
        sink.unlink()
        if not reply or "error" in reply:
            log.warning("telemetry is off for the %s: %s", sink.node_name, (reply or {}).get("error", "no publisher"))
            sink._detach()
            return None
        self._sinks[sink.node_name] = sink
        return sink

    def _finish_sink(self, sink, final: dict) -> dict | None:
        """(sinks.py) The publisher drains the sink's rings and ends its stream."""
        if self._sinks.get(sink.node_name) is sink:
            del self._sinks[sink.node_name]
        return self._call({"op": "finish", "node": sink.node_name, "final": final}, timeout=30)

    def child_args(self) -> list[str]:
        """Command-line flags that give a child process (`exhil plant`, `exhil ecu run`) the same telemetry."""
        out = ["--telemetry", "--machine", self.machine, *self.settings.to_args(), "--zenoh-child"]
        if self.unauthenticated_loopback:
            out.append(LOOPBACK_FLAG)
        elif self.commands:
            out.append("--zenoh-commands")
        return out

    def counters(self) -> dict:
        return {name: s.counters() for name, s in self._sinks.items()}

    def sink(self, node_name: str):
        return self._sinks.get(node_name)

    def publisher_cpu(self) -> tuple[float, int]:
        """(CPU seconds, wake-ups) of the publisher process so far (the benchmark)."""
        from exhil.telemetry import shm
        for s in self._sinks.values():
            return s.ints[shm.HELPER_CPU_NS] * 1e-9, int(s.ints[shm.HELPER_WAKES])
        return 0.0, 0

    def flood(self, key: str, count: int, size: int) -> dict | None:
        """Put `count` payloads of `size` bytes on `key` from the publisher's session (congestion
        control DROP): the tests and the benchmark fill a stalled subscriber's link with it."""
        return self._call({"op": "flood", "key": key, "count": count, "size": size}, timeout=120)
