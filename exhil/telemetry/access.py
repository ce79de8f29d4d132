"""Who may command the ECU over Zenoh: what `--zenoh-commands` asks of the session before it starts.

    access = command_access(settings)                       # CommandsRefused (a BadValue): exit 2, one line
    access = command_access(settings, unauthenticated_loopback=True)   # a bench on this host only: warns

The ECU's request queryable (pubproc.py) moves the machine, so it is declared only on a session that
keeps strangers out:

- **a client of a router** (the shipped deployment, zenoh/client-machine.json5 or client-tls.json5):
  explicit router endpoints, nothing it listens on itself (a client with listen endpoints accepts
  sessions that never pass the router), no multicast scouting (a client that scouts connects to any
  router that answers), and an identity of its own: user and password, or a client certificate over
  TLS. Access control is the router's, which a client's file cannot show: the publisher proves the part
  it can when it opens (`probe`): a second session with this same identity sends a command query to this
  ECU's key, which a router with the shipped access control never forwards (the machine identity may not
  query commands). If it arrives, the router lets identities through that are not the operators'.
- **a peer or a router** (the machine's own process accepts the sessions): its configuration must
  enable access control with default deny, and authenticate every session (a user dictionary, or mutual
  TLS on every endpoint it listens on).
- **`--zenoh-commands-unauthenticated-loopback`**: no authentication, no access control, for a bench
  whose every process is on this host. Every endpoint must be on loopback and multicast scouting off; a
  warning says, at every start, that any process on this host can then move the machine.

Anything else is refused in one line that says what is missing.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

from exhil_lib.errors import BadValue

from exhil.telemetry import schema

LOOPBACK_FLAG = "--zenoh-commands-unauthenticated-loopback"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")
SECURE_LINKS = ("tls/", "quic/")

LOOPBACK_WARNING = ("WARNING: ECU commands over Zenoh WITHOUT authentication or access control "
                    f"({LOOPBACK_FLAG}): any process of any user on this host can E-stop, reset, switch "
                    "to AUTO and START the machine through excavator/{machine}/ecu/request")


class CommandsRefused(BadValue):
    """--zenoh-commands on a session that does not keep strangers out."""


@dataclass(frozen=True)
class CommandAccess:
    kind: str                 # "router" (an authenticated client: the router's access control), "local"
                              # (this session's own access control), "unauthenticated-loopback"
    describe: str             # one line for the ECU's info and its log
    probe: bool               # the publisher checks the router's access control when it opens

    @property
    def warning(self) -> str | None:
        return LOOPBACK_WARNING if self.kind == "unauthenticated-loopback" else None


def _endpoints(section: dict, mode: str) -> list[str]:
    eps = section.get("endpoints") or []
    if isinstance(eps, dict):                  # per mode: {"router": [...], "peer": [...], "client": [...]}
        eps = eps.get(mode) or []
    return [str(e) for e in eps]


def _host(endpoint: str) -> str:
    addr = endpoint.partition("/")[2].split("#")[0]
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def session_facts(settings) -> dict:
    """What the effective Zenoh configuration of `settings` says about who can reach the session."""
    from exhil.telemetry.config import build_config
    conf = json.loads(str(build_config(settings)))
    mode = conf.get("mode") or "peer"
    usr = ((conf.get("transport") or {}).get("auth") or {}).get("usrpwd") or {}
    tls = ((conf.get("transport") or {}).get("link") or {}).get("tls") or {}
    acl = conf.get("access_control") or {}
    multicast = ((conf.get("scouting") or {}).get("multicast") or {}).get("enabled")
    return {"mode": mode, "listen": _endpoints(conf.get("listen") or {}, mode),
            "connect": _endpoints(conf.get("connect") or {}, mode),
            "multicast": multicast is not False,                       # Zenoh's default: on
            "user": bool(usr.get("user") and usr.get("password")), "dictionary": bool(usr.get("dictionary_file")),
            "mtls": bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate")),
            "client_certificate": bool(tls.get("connect_certificate") and tls.get("connect_private_key")),
            "listen_certificate": bool(tls.get("listen_certificate") and tls.get("listen_private_key")),
            "acl": bool(acl.get("enabled")) and str(acl.get("default_permission", "deny")).lower() == "deny"}


def command_access(settings, *, unauthenticated_loopback: bool = False) -> CommandAccess:
    """May this session carry the ECU's command queryable? CommandsRefused (one line) if not."""
    f = session_facts(settings)
    where = settings.describe()
    if unauthenticated_loopback:
        outside = [e for e in f["listen"] + f["connect"] if _host(e) not in LOOPBACK_HOSTS]
        if outside:
            raise CommandsRefused(f"{LOOPBACK_FLAG}: {outside[0]} is not a loopback endpoint: this flag is for "
                                  f"a bench on this host only (use an authenticated session with access "
                                  f"control instead, docs/telemetry.md)")
        if f["multicast"]:
            raise CommandsRefused(f"{LOOPBACK_FLAG}: the Zenoh configuration scouts by multicast, so sessions "
                                  f"from other hosts may join: turn scouting/multicast off")
        return CommandAccess("unauthenticated-loopback", f"NO authentication, NO access control ({where})", False)
    hint = (f"use an authenticated client of a router with access control (zenoh/client-machine.json5 with "
            f"zenoh/router-acl.json5, or client-tls.json5 with router-tls.json5; docs/telemetry.md), or "
            f"{LOOPBACK_FLAG} for a bench on this host only")
    if f["mode"] == "client":
        missing = []
        if not f["connect"]:
            missing.append("no router endpoint to connect to")
        if f["listen"]:
            missing.append(f"it listens on {f['listen'][0]} (sessions there bypass the router's access control)")
        if f["multicast"]:
            missing.append("multicast scouting is on (it would take any router that answers)")
        tls_identity = f["client_certificate"] and f["mtls"] and f["connect"] \
            and all(e.startswith(SECURE_LINKS) for e in f["connect"])
        if not (f["user"] or tls_identity):
            missing.append("no identity of its own (transport/auth/usrpwd user and password, or a client "
                           "certificate with enable_mtls on tls/ endpoints)")
        if missing:
            raise CommandsRefused(f"--zenoh-commands refused on {where}: {'; '.join(missing)}: {hint}")
        identity = "user/password" if f["user"] else "client certificate"
        return CommandAccess("router", f"client of {', '.join(f['connect'])} ({identity}); access control: the "
                                       f"router's", True)
    missing = []
    if not f["acl"]:
        missing.append("no access control (access_control enabled, default_permission deny)")
    listen_tls = f["mtls"] and f["listen_certificate"] and f["listen"] \
        and all(e.startswith(SECURE_LINKS) for e in f["listen"])
    if not (f["dictionary"] or listen_tls):
        missing.append("no authentication of the sessions it accepts (a usrpwd dictionary_file, or mutual TLS "
                       "on every listen endpoint)")
    if missing:
        raise CommandsRefused(f"--zenoh-commands refused on {where} ({f['mode']} mode): {'; '.join(missing)}: {hint}")
    return CommandAccess("local", f"{f['mode']} with its own access control ({where})", False)


# ============================================================================ the router's access control
PROBE_FOR = 1.5             # s: how long a probe of the router's access control is repeated
PROBE_EVERY = 0.1


def probe_router_access(session, settings, machine: str) -> str | None:
    """Does the router keep the ECU's command queries from identities other than the operators'? Asked
    of the one such identity at hand, this session's own: a second session with the same settings sends
    command queries with a nonce, for this ECU's key and for wildcard expressions that overlap it,
    repeated for PROBE_FOR s (declarations take a moment to reach the router), while a queryable of this
    session listens. A router with the shipped access control (zenoh/router-acl.json5) forwards none of
    them; one without access control, or whose rules let the machine identity reach a request key by any
    expression, does. None if none arrived; else why --zenoh-commands is refused (also when the second
    session cannot open: nothing was checked, so nothing is allowed). It checks the one identity at hand,
    not the viewers': what they may do is the router's file."""
    import secrets

    from exhil.telemetry.config import open_session
    key = schema.key(machine, "ecu", "request")
    nonce = secrets.token_hex(8)
    reached = threading.Event()

    def on_query(query):
        if query.parameters.get("probe") == nonce:
            reached.set()
        try:
            query.reply_err(b"probe")
            query.drop()
        except Exception:  # noqa: BLE001
            pass

    listener = session.declare_queryable(key, on_query)
    try:
        try:
            other = open_session(settings, retry_for=2.0)
        except ConnectionError as exc:
            return f"--zenoh-commands refused: the router's access control could not be checked (a second " \
                   f"session with this identity did not open: {exc})"
        try:
            end = time.monotonic() + PROBE_FOR
            selectors = [key, "excavator/*/ecu/request", "excavator/*/*/request", "excavator/**", f"{key[:-4]}$*"]
            while not reached.is_set() and time.monotonic() < end:
                for sel in selectors:
                    other.get(f"{sel}?probe={nonce}", lambda reply: None, timeout=PROBE_EVERY * 5)
                reached.wait(PROBE_EVERY)
        finally:
            other.close()
    finally:
        listener.undeclare()
    if reached.is_set():
        return (f"--zenoh-commands refused: the router ({settings.describe()}) forwarded a command query for "
                f"{key} from this machine's own identity: it does not keep command queries from identities "
                f"other than the operators' (zenoh/router-acl.json5 denies them; docs/telemetry.md)")
    return None
