"""The telemetry publisher process: `python -m exhil.telemetry.publish.pubproc PARENT_PID` (started by
`Telemetry`, publisher.py; never by hand).

It owns the Zenoh session. It maps each node sink's shared memory (sinks.py), wakes every 10 ms in
real time (half a period away from the loop's deadlines, so that its work falls in the loop's idle
time on a shared core) or every 50 ms of wall time in lockstep, takes the new rows, builds the columns,
encodes one batch per stream (schema.py) and puts it with congestion control DROP; it publishes the
loop statistics (10 Hz), the status (1 Hz and on every change the loop notes), the events, and answers
the `info` queries. No batch is built for nobody: while no subscriber matches a stream (a matching
listener says so), its rows are taken and counted (`unwatched`). With `commands`, it declares the
ECU's request queryable, answers only a query for exactly its key (a wildcard or overlapping key
expression is refused in one line), and relays each request through the ECU sink's mailbox; on a
client of a router it first checks that the router does not forward this identity's command queries
(`probe_router_access`), and refuses to open otherwise.

It reads commands from its parent on stdin (helper_process.py): open, bind, run, finish, flood,
close; the end of stdin (the parent closed it or died) ends every stream still open, from what the
shared memory holds, and the process.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time

from exhil.running.helper_process import ParentLink, child_setup, leave_parent_cpus
from exhil.telemetry import shm
from exhil.telemetry.access import probe_router_access
from exhil.telemetry.publish.ecu_reader import EcuReader
from exhil.telemetry.publish.readers import GatewayReader, PlantReader, Reader

log = logging.getLogger("exhil.telemetry")


# ============================================================================ the process
class Publisher:
    def __init__(self, link: ParentLink, parent: int):
        self.link = link
        self.parent = parent
        self.session = None
        self.readers: dict[str, "Reader"] = {}
        self.lock = threading.RLock()          # Zenoh's threads (queries) against this one
        self.run_info: dict = {}
        self.access: str | None = None         # who may command, as the parent checked it (access.py)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.wakes = 0

    # ---------------------------------------------------------------- commands from the parent
    def handle(self, msg: dict) -> bool:
        """One command; False: the process ends."""
        op = msg.get("op")
        try:
            if op == "open":
                self._open(msg)
            elif op == "bind":
                self._bind(msg)
            elif op == "run":
                with self.lock:
                    self.run_info = dict(msg.get("info") or {})
                self.link.reply({"ok": True})
            elif op == "finish":
                r = self.readers.pop(msg["node"], None)
                counters = r.finish(msg.get("final") or {}) if r is not None else None
                self.link.reply({"ok": True, "counters": counters})
            elif op == "flood":
                self.link.reply(self._flood(msg["key"], int(msg["count"]), int(msg["size"])))
            elif op == "close":
                self.close()
                self.link.reply({"ok": True})
                return False
            else:
                self.link.reply({"error": f"unknown op {op!r}"})
        except Exception as exc:  # noqa: BLE001 - say it to the parent, stay up
            log.exception("telemetry publisher: %s", op)
            self.link.reply({"error": f"{type(exc).__name__}: {exc}"})
        return True

    def _open(self, msg: dict) -> None:
        from exhil.telemetry.config import ZenohSettings, open_session
        self.machine = msg["machine"]
        self.batch_period = float(msg["batch_period"])
        self.lockstep_batch_period = float(msg["lockstep_batch_period"])
        self.status_period = float(msg["status_period"])
        self.loop_period = float(msg["loop_period"])
        self.commands = bool(msg.get("commands"))
        self.access = msg.get("access")
        settings = ZenohSettings(**msg["settings"])
        try:
            self.session = open_session(settings, retry_for=0.0)
        except ConnectionError as exc:
            self.link.reply({"error": str(exc)})
            return
        if self.commands and msg.get("probe"):
            why = probe_router_access(self.session, settings, self.machine)
            if why is not None:
                self.session.close()
                self.session = None
                self.link.reply({"error": why, "commands_refused": True})
                return
            self.access = f"{self.access}, probed: the router does not forward this machine's own command queries"
        self.link.reply({"ok": True, "pid": os.getpid()})

    def _bind(self, msg: dict) -> None:
        cls = {"gateway": GatewayReader, "plant": PlantReader, "ecu": EcuReader}[msg["node"]]
        with self.lock:
            if msg.get("run") is not None:
                self.run_info = dict(msg["run"])
            old = self.readers.pop(msg["node"], None)
        if old is not None:
            old.finish({})
        r = cls(self, msg)
        with self.lock:
            self.readers[r.node_name] = r
        self.link.reply({"ok": True})

    def _flood(self, key: str, count: int, size: int) -> dict:
        import zenoh
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        payload = b"x" * size
        t0 = time.perf_counter()
        slow = 0
        for _ in range(count):
            a = time.perf_counter()
            pub.put(payload)
            slow += time.perf_counter() - a > 0.0005
        pub.undeclare()
        return {"ok": True, "s": time.perf_counter() - t0, "slow_puts": slow}

    def wake(self) -> None:
        """From a Zenoh thread: get the main loop to look now (an ECU request arrived)."""
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for r in list(self.readers.values()):
            r.finish({})
        self.readers.clear()
        if self.session is not None:
            time.sleep(0.05)                # let the last samples leave before the links close
            self.session.close()
            self.session = None

    # ---------------------------------------------------------------- the loop
    def _clock(self):
        """(kind, period, t0) of the gateway's clock (else the plant's): 1 real time, 2 lockstep."""
        for name in ("gateway", "plant"):
            r = self.readers.get(name)
            if r is not None and r.ints[shm.CLOCK_KIND]:
                return r.ints[shm.CLOCK_KIND], r.floats[shm.F_PERIOD], r.floats[shm.F_T0]
        return 0, math.nan, math.nan

    def _next_wake(self, now: float) -> float:
        kind, period, t0 = self._clock()
        if kind == 2:
            return now + self.lockstep_batch_period
        target = now + self.batch_period
        if kind == 1 and period > 0 and math.isfinite(t0):
            # half a period away from the loop's deadlines: never work just as the loop wakes
            target = t0 + (math.ceil((target - t0) / period) + 0.5) * period
        return target

    def run(self) -> None:
        link = self.link
        next_t = time.monotonic() + self.batch_period if self.session is not None else math.inf
        while True:
            now = time.monotonic()
            pending = any(r.waiting() for r in self.readers.values())
            timeout = max(0.0, next_t - now)
            if pending:
                timeout = min(timeout, 0.001)
            if link.closed:
                break
            import select
            r, _, _ = select.select([link.fd, self._wake_r], [], [], min(timeout, 1.0))
            if self._wake_r in r:
                os.read(self._wake_r, 4096)
            if link.fd in r:
                for msg in link.poll(0.0):
                    if not self.handle(msg):
                        return
                if link.closed:
                    break
            for rd in list(self.readers.values()):
                rd.serve_requests()
            now = time.monotonic()
            if now >= next_t:
                self._pump_all()
                now = time.monotonic()
                next_t = self._next_wake(now if now > next_t + self.batch_period else next_t)
        # the parent is gone (or closed the pipe without a word): end every stream from what is there
        self.close()

    def _pump_all(self) -> None:
        self.wakes += 1
        if self.wakes % 200 == 0:                   # a few seconds: has the loop pinned itself since?
            leave_parent_cpus(self.parent)
        cpu = time.process_time_ns()
        with self.lock:
            readers = sorted(self.readers.values(), key=lambda s: s.node_name != "gateway")
        for r in readers:
            try:
                r.pump()
            except Exception:  # noqa: BLE001 - the publisher must survive anything
                r.errors += 1
                r.ints[shm.ERRORS] = r.errors
                if r.errors <= 3:
                    log.exception("telemetry: %s", r.node_name)
            r.ints[shm.HELPER_CPU_NS] = cpu
            r.ints[shm.HELPER_WAKES] = self.wakes


# ============================================================================ entry point
def main() -> int:
    parent = child_setup()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    link = ParentLink()
    pub = Publisher(link, parent)
    while pub.session is None:                 # the first command opens the session (or says why not)
        msgs = link.poll(1.0)
        if link.closed and not msgs:
            return 0
        for m in msgs:
            pub.handle(m)
            if m.get("op") == "open" and pub.session is None:
                return 1
    pub.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
