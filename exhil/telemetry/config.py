"""Zenoh configuration for the telemetry: the loopback default, client mode, files.

Default (no file, no endpoint): **peer mode on loopback, around a rendezvous port**. Every exhil
process (the run, its plant and ECU children, `exhil monitor`, `exhil record`) opens a peer that
listens on the rendezvous endpoint (default tcp/127.0.0.1:7447) *and* on a free loopback port, and
connects to the rendezvous endpoint; a failure of either is not fatal. The first process gets the
port; the others connect to it and meet each other through gossip, so the processes may start in any
order, and a peer that loses the rendezvous process reconnects to the next one. Multicast scouting is
off: nothing leaves the host, and no process finds a stranger's session on the LAN.

- `--connect tcp/HOST:PORT` (repeatable): client mode, connected to that router or peer (a fleet's
  zenohd, a `python -m exhil.telemetry.router`, or a run that listens beyond loopback).
- `--listen ENDPOINT` (repeatable): listen there too, e.g. tcp/0.0.0.0:7447 to be reachable from other
  hosts (without a file, and with care: no authentication).
- `--zenoh-config FILE`: a Zenoh JSON5 file (zenoh/*.json5: client, router, TLS, user/password, ACL);
  --connect / --listen / --zenoh-mode are applied over it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"


@dataclass
class ZenohSettings:
    config_file: str | None = None
    mode: str | None = None                      # peer | client | router (None: the file's, else peer)
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    rendezvous: str | None = None                # default: $EXHIL_ZENOH_RENDEZVOUS or DEFAULT_RENDEZVOUS
    child: bool = False                          # a child of a run: listen failures are not fatal
    # Zenoh's shared memory (on by default: a sender's 16 MB pool for messages over 3 KB). A receiver maps
    # every sender's pool, and each page it reads stays in its RSS: 18 MB per publishing session, for as
    # long as the receiver lives. The long-lived viewers (exhil panel,
    # exhil foxglove) receive over their socket instead: docs/live-views.md, "Memory".
    shared_memory: bool = True

    def rendezvous_endpoint(self) -> str:
        return self.rendezvous or os.environ.get("EXHIL_ZENOH_RENDEZVOUS") or DEFAULT_RENDEZVOUS

    def uses_rendezvous(self) -> bool:
        return not self.config_file and not self.connect

    def effective_mode(self) -> str:
        if self.mode:
            return self.mode
        if self.config_file:
            return "(file)"
        return "client" if self.connect else "peer"

    def to_args(self) -> list[str]:
        """The same settings as command-line flags (for child processes)."""
        out = []
        if self.config_file:
            out += ["--zenoh-config", str(Path(self.config_file).resolve())]
        if self.mode:
            out += ["--zenoh-mode", self.mode]
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.rendezvous:
            out += ["--zenoh-rendezvous", self.rendezvous]
        return out

    def describe(self) -> str:
        if self.config_file:
            extra = f" + connect {self.connect}" if self.connect else ""
            return f"zenoh config {self.config_file}{extra}"
        if self.connect:
            return f"client of {', '.join(self.connect)}"
        return f"peer on loopback (rendezvous {self.rendezvous_endpoint()})"


def free_tcp_port() -> int:
    """A TCP port nobody listens on now, on the loopback: a private rendezvous for a test or a benchmark."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build_config(settings: ZenohSettings):
    """A zenoh.Config from the settings (see the module docstring)."""
    import zenoh

    if settings.config_file:
        conf = zenoh.Config.from_file(str(settings.config_file))
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/delay", "100")
        # a put into a full queue (a stalled subscriber's link) drops after 0.1 ms instead of 1 ms
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "100")
        if settings.connect:
            conf.insert_json5("mode", json.dumps("client"))
        else:
            ep = settings.rendezvous_endpoint()
            conf.insert_json5("mode", json.dumps("peer"))
            conf.insert_json5("listen/endpoints", json.dumps([ep, _loopback_any(ep)] + list(settings.listen)))
            conf.insert_json5("listen/exit_on_failure", "false")
            conf.insert_json5("connect/endpoints", json.dumps([ep]))
            conf.insert_json5("connect/exit_on_failure", "false")
            conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                          "period_increase_factor": 2}))
    if settings.mode:
        conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen and (settings.config_file or settings.connect):
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.child:
        conf.insert_json5("listen/exit_on_failure", "false")
    if not settings.shared_memory:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def _loopback_any(endpoint: str) -> str:
    """The same protocol and host as `endpoint`, on a port the system picks (tcp/127.0.0.1:0)."""
    proto, _, addr = endpoint.partition("/")
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return f"{proto}/{host}:0"


def open_session(settings: ZenohSettings, *, retry_for: float = 0.0, on_wait=None):
    """zenoh.open with these settings. In client mode the router must be reachable: retry for up to
    `retry_for` s (calling on_wait(error) once), then raise ConnectionError with the endpoints."""
    import time

    import zenoh

    conf = build_config(settings)
    end = time.monotonic() + retry_for
    told = False
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= end:
                raise ConnectionError(f"cannot open a Zenoh session ({settings.describe()}): {exc}") from exc
            if on_wait is not None and not told:
                on_wait(exc)
                told = True
            time.sleep(0.5)
            conf = build_config(settings)


def check_settings(settings: ZenohSettings) -> ZenohSettings:
    """The settings as Zenoh will take them: a configuration or an endpoint it refuses is the user's
    to fix, said in one line before anything starts (exhil_lib.errors.BadValue)."""
    import zenoh

    from exhil_lib.errors import BadValue
    try:
        build_config(settings)
    except zenoh.ZError as exc:
        why = " ".join(str(exc).split()).split(" at /")[0]
        raise BadValue(f"Zenoh ({settings.describe()}): {why[:300]}") from None
    return settings


def settings_from_args(args) -> ZenohSettings:
    """The Zenoh settings of a command's parsed --zenoh-* / --connect / --listen flags (exhil/telemetry/cli.py)."""
    return ZenohSettings(config_file=getattr(args, "zenoh_config", None), mode=getattr(args, "zenoh_mode", None),
                         connect=list(getattr(args, "connect", None) or []),
                         listen=list(getattr(args, "listen", None) or []),
                         rendezvous=getattr(args, "zenoh_rendezvous", None),
                         child=bool(getattr(args, "zenoh_child", False)))
