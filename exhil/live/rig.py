"""A bench on this computer for the live views' tests, soak and screenshot: a Zenoh router with the
shipped access control (zenoh/router-acl.json5, fresh passwords), the plant, the ECU (operator
requests over Zenoh) and the gateway as their own processes on a udp_multicast group in real time,
each as the `machine` identity; then `exhil panel` (the `operator` identity) or `exhil foxglove`
(the `viewer` identity); and a bus listener that keeps every valve command frame with its arrival time.

Everything is started as a user would (the `exhil` commands, in their own processes) and stopped
with SIGTERM, then SIGKILL, whatever happened.
"""

from __future__ import annotations

import json
import os
import random
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from exhil.running import launch
from exhil.telemetry.config import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
ZENOH_DIR = REPO / "zenoh"
# a shared or loaded computer stalls the simulated nodes now and then: no timing fault may end the run
RELAXED = ["--timing", "sensor_timeout=0.5", "--timing", "valve_timeout=0.5", "--timing", "heartbeat_timeout=1.0",
           "--timing", "overrun_streak=1000000", "--timing", "max_counter_delta=15"]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def exhil_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "exhil.cli", *args]


class Rig:
    """with Rig(tmp) as rig: rig.start_nodes(); rig.start_panel(); ... (everything stops on exit)."""

    def __init__(self, workdir: Path, *, acl: bool = True):
        self.dir = Path(workdir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.acl = acl
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.router_port = free_tcp_port()
        self.bus = f"udp_multicast:239.74.{random.randint(160, 250)}.{random.randint(1, 250)}:{random.randint(43200, 46000)}"
        self.passwords = {who: secrets.token_hex(8) for who in ("machine", "operator", "viewer")}
        self.listener: BusListener | None = None
        self.panel_url: str | None = None
        self.foxglove_url: str | None = None

    # ---------------------------------------------------------------- Zenoh
    def client_config(self, who: str, password: str | None = None) -> str:
        """zenoh/client-<who>.json5 for this router, with this rig's (or the given) password."""
        template = who if who in ("machine", "operator", "viewer") else "viewer"
        text = (ZENOH_DIR / f"client-{template}.json5").read_text()
        text = text.replace("tcp/ROUTER_HOST:7447", f"tcp/127.0.0.1:{self.router_port}")
        text = text.replace(f'user: "{template}"', f'user: "{who}"')
        pw = password if password is not None else self.passwords.get(who, "x")
        text = text.replace(f'password: "CHANGE-ME-{template}"', f'password: "{pw}"')
        p = self.dir / f"client-{who}-{pw}.json5"
        p.write_text(text)
        return str(p)

    def zenoh_args(self, who: str) -> list[str]:
        return ["--zenoh-config", self.client_config(who)]

    def start_router(self) -> None:
        users = self.dir / "users.txt"
        users.write_text("".join(f"{who}:{pw}\n" for who, pw in self.passwords.items()))
        conf = self.dir / "router.json5"
        src = ZENOH_DIR / ("router-acl.json5" if self.acl else "router.json5")
        conf.write_text(src.read_text().replace('"users.txt"', json.dumps(str(users))))
        ready = self.dir / "router.ready"
        self._start("router", [sys.executable, "-m", "exhil.telemetry.router", "--config", str(conf), "--listen",
                               f"tcp/127.0.0.1:{self.router_port}", "--ready-file", str(ready)])
        self._wait_for(lambda: ready.exists(), "router", 60)

    # ---------------------------------------------------------------- processes
    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = self.dir / f"{name}.log"
        self.logs[name] = log
        fh = open(log, "w")
        # the rig stops each in order (stop_all); no pre-exec hook: this process runs threads (the listener)
        proc = launch.spawn(cmd, name=name, session=False, die_with_parent=False, stdout=fh, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, text=True, env=_env(), cwd=REPO)
        fh.close()
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        p = self.logs.get(name)
        return p.read_text() if p and p.exists() else ""

    def _wait_for(self, cond, name: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not cond():
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{name} exited ({proc.returncode}): {self.log(name)[-2000:]}")
            if time.monotonic() > end:
                raise RuntimeError(f"{name} not ready within {timeout} s: {self.log(name)[-2000:]}")
            time.sleep(0.1)

    def start_nodes(self, *, telemetry_plant: bool = True, fifo: int | None = None) -> None:
        """Plant, ECU (requests over Zenoh, no autostart: an operator starts the cycle) and gateway.
        fifo: run the three under SCHED_FIFO at that priority (chrt; a bench on a loaded computer)."""
        if "router" not in self.procs:
            self.start_router()
        common = ["--bus", self.bus, "--mode", "realtime"]
        tel = ["--telemetry", *self.zenoh_args("machine")]
        pre = ["chrt", "-f", str(fifo)] if fifo else []
        self._start("plant", pre + exhil_cmd("plant", *common, *(tel if telemetry_plant else ["--no-telemetry"])))
        self._start("ecu", pre + exhil_cmd("ecu", "run", *common, *RELAXED, *tel, "--zenoh-commands"))
        self._start("gateway", pre + exhil_cmd("gateway", *common, *RELAXED, *tel, "--forever"))
        self.listener = BusListener(self.bus)
        self.listener.start()

    def start_panel(self, *extra: str, who: str = "operator", timeout: float = 180.0) -> str:
        port = free_tcp_port()
        self._start("panel", exhil_cmd("panel", "--port", str(port), "--wait", str(timeout), *self.zenoh_args(who),
                                       *extra))
        self._wait_for(lambda: "on http://" in self.log("panel"), "panel", timeout + 30)
        self.panel_url = f"http://127.0.0.1:{port}/"
        return self.panel_url

    def start_foxglove(self, *extra: str, who: str = "viewer") -> str:
        port = free_tcp_port()
        self._start("foxglove", exhil_cmd("foxglove", "--port", str(port), "--wait", "120", *self.zenoh_args(who),
                                          *extra))
        self._wait_for(lambda: " on ws://" in self.log("foxglove"), "foxglove", 120)
        self.foxglove_url = f"ws://127.0.0.1:{port}"
        return self.foxglove_url

    def pid(self, name: str) -> int:
        return self.procs[name].pid

    def stop(self, name: str, timeout: float = 15.0) -> int | None:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        return proc.returncode

    def close(self) -> None:
        if self.listener is not None:
            self.listener.stop()
        for name in ("panel", "foxglove", "gateway", "ecu", "plant", "router"):
            self.stop(name)
        for name in list(self.procs):
            self.stop(name)

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class BusListener:
    """Every valve command frame on the bench's bus: (wall time when received, commands (3,), enable)."""

    def __init__(self, bus: str, profile_name: str | None = None):
        from dbc.codec import BusContract
        from exhil_lib.busio import open_bus
        from exhil_lib.profile import load_profile
        self.profile = load_profile(profile_name).with_bus(bus)
        self.contract = BusContract.from_profile(self.profile)
        self.bus = open_bus(self.profile.bus)
        self.frames: list[tuple[float, tuple, bool]] = []
        self.ecu: list[tuple[float, dict]] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-listener", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        joints = ("boom", "arm", "bucket")
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            now = time.time()
            f = self.contract.decode(msg)
            if f is None or not f.valid:
                continue
            v = f.values
            if "boom.valve_command" in v:
                cmd = tuple(float(v.get(f"{j}.valve_command", 0.0)) for j in joints)
                with self.lock:
                    self.frames.append((now, cmd, bool(v.get("boom.valve_enable", 0))))
            elif "ecu.mode" in v:
                with self.lock:
                    self.ecu.append((now, dict(v)))

    def since(self, t: float) -> list:
        with self.lock:
            return [f for f in self.frames if f[0] >= t]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()
