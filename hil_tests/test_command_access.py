"""Who may command the ECU over Zenoh (issue 19, items 1 and 5): identities x transports x selectors,
judged by what the ECU does on the bus.

Real parts: a router process (`python -m exhil.telemetry.router`, standing in for zenohd) with the
shipped zenoh/router-acl.json5 or router-tls.json5 (ports, paths and passwords changed, nothing else), a
real ECU process (`exhil ecu run --telemetry --zenoh-commands`) with the shipped client file of the
machine identity, on udp_multicast; the identities are Zenoh sessions of the test made from the shipped
client files; a listener on the bus records every ECU status frame. One router and one ECU per transport,
every query of the matrix against them.

- user/password and mTLS: no credentials (or no certificate) opens no session; a stranger (an unknown
  user: none; a certificate of the CA with another name: a session that may do nothing), the viewer, the
  machine and the operator each query the request key with every selector form Zenoh allows (the exact
  key, `*`, `**`, `$*` inside a chunk, expressions that overlap it); only the operator's exact key
  (with its parameters, or the action as payload) moves anything on the bus: every other query leaves
  every ECU status frame as it was (mode, reset count, cycle count, the echo of the last request);
  `exhil ecu estop --over-zenoh` with the viewer's file is refused, with the operator's done;
- the default peer on loopback: `--zenoh-commands` refuses to start (exit 2, one line); with
  `--zenoh-commands-unauthenticated-loopback` it warns, any local peer's exact query is carried out, and
  every other selector is refused by the ECU itself in one line, the bus unchanged; the flag with an
  endpoint beyond loopback refuses to start;
- an ECU whose router authenticates but has no access control refuses to start (the probe);
- the static checks of `command_access`, and the two shipped routers' rules are the same.

Cost: about 10 s per transport on the development VM (the ECU's start, its 1.5 s probe, the routers).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

zenoh = pytest.importorskip("zenoh")

from dbc.codec import BusContract, choice_table  # noqa: E402
from exhil_lib.profile import load_profile  # noqa: E402
from exhil.telemetry.config import ZenohSettings, free_tcp_port  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
KEY = "excavator/bench/ecu/request"
ACTION = "reset"           # carried out in any mode, and it moves a counter on the bus (reset_seq)
# every form a query could take to reach the request queryable but the exact key (Zenoh 1.x key
# expressions: * one chunk, ** any chunks, $* within a chunk); each intersects excavator/bench/ecu/request
NOT_EXACT = ["excavator/*/ecu/request", "excavator/*/*/request", "excavator/bench/*/request", "*/bench/ecu/request",
             "excavator/**", "**", "excavator/bench/**", "excavator/bench/ecu/*", "excavator/bench/ecu/**",
             "**/request", "excavator/**/request", "excavator/bench/ecu/request/**", "excavator/bench/ecu/req$*",
             "excavator/bench/ecu/$*quest", "excavator/bench/ecu/re$*st", "excavator/bench/e$*/request",
             "excavator/b$*/ecu/request", "excavator/*/e$*/r$*", "**/ecu/**"]
EXACT = [f"{KEY}?action={ACTION}", f"{KEY}?action={ACTION};_anyke", KEY]      # the last: the action as payload


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _router(tmp: Path, text: str) -> tuple[subprocess.Popen, int]:
    port = free_tcp_port()
    conf = tmp / f"router-{port}.json5"
    conf.write_text(text)
    ready = tmp / f"router-{port}.ready"
    proc = subprocess.Popen([PY, "-m", "exhil.telemetry.router", "--config", str(conf), "--listen",
                             f"{'tls' if 'tls:' in text else 'tcp'}/127.0.0.1:{port}", "--ready-file", str(ready)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=REPO)
    end = time.monotonic() + 60
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"router did not start: {proc.stdout.read()}")
        time.sleep(0.05)
    return proc, port


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------------------- the transports
@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """make-certs.sh's CA and certificates, and one more of the same CA for a name the ACL does not know."""
    import shutil
    if shutil.which("openssl") is None:
        pytest.fail("the mTLS transport needs the openssl command (zenoh/make-certs.sh makes its certificates)")
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(REPO / "zenoh" / "make-certs.sh"), str(out), "localhost"], check=True,
                   capture_output=True, timeout=120)
    run = lambda *a: subprocess.run(a, cwd=out, check=True, capture_output=True, timeout=60)  # noqa: E731
    run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=stranger", "-keyout", "stranger.key",
        "-out", "stranger.csr")
    (out / "stranger.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                                      "extendedKeyUsage=clientAuth\n")
    run("openssl", "x509", "-req", "-in", "stranger.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-days", "30", "-extfile", "stranger.ext", "-out", "stranger.pem")
    return out


class Transport:
    """One router of the shipped kind and the client files of each identity for it."""

    def __init__(self, kind: str, tmp: Path, certs: Path | None):
        self.kind, self.tmp, self.certs = kind, tmp, certs
        if kind == "userpass":
            users = tmp / "users.txt"
            users.write_text("machine:m-pw\noperator:o-pw\nviewer:v-pw\n")
            text = (REPO / "zenoh" / "router-acl.json5").read_text().replace('"users.txt"', json.dumps(str(users)))
        else:
            text = (REPO / "zenoh" / "router-tls.json5").read_text()
            for name in ("ca.pem", "router.pem", "router.key"):
                text = text.replace(f'"certs/{name}"', json.dumps(str(certs / name)))
        self.router, self.port = _router(tmp, text)

    def client_file(self, who: str) -> str:
        """The shipped client file for `who` (none: no credentials; stranger: unknown to the ACL)."""
        if self.kind == "userpass":
            if who == "none":
                text = (REPO / "zenoh" / "client.json5").read_text()
            else:
                template = who if who in ("machine", "operator", "viewer") else "viewer"
                text = (REPO / "zenoh" / f"client-{template}.json5").read_text()
                text = text.replace(f'user: "{template}"', f'user: "{who}"')
                text = text.replace(f'password: "CHANGE-ME-{template}"', f'password: "{who[0]}-pw"')
            text = text.replace("tcp/ROUTER_HOST:7447", f"tcp/127.0.0.1:{self.port}")
        else:
            text = (REPO / "zenoh" / "client-tls.json5").read_text().replace("tls/ROUTER_HOST:7447",
                                                                             f"tls/127.0.0.1:{self.port}")
            text = text.replace('"certs/ca.pem"', json.dumps(str(self.certs / "ca.pem")))
            if who == "none":                   # the CA's trust, no certificate of its own
                text = text.replace('connect_certificate: "certs/viewer.pem",', "")
                text = text.replace('connect_private_key: "certs/viewer.key",', "")
                text = text.replace("enable_mtls: true", "enable_mtls: false")
            else:
                text = text.replace('"certs/viewer.pem"', json.dumps(str(self.certs / f"{who}.pem")))
                text = text.replace('"certs/viewer.key"', json.dumps(str(self.certs / f"{who}.key")))
        p = self.tmp / f"client-{self.kind}-{who}.json5"
        p.write_text(text)
        return str(p)

    def close(self) -> None:
        _stop(self.router)


# ---------------------------------------------------------------------------- the ECU and the bus
class EcuProcess:
    def __init__(self, tmp: Path, name: str, *zenoh_args: str):
        self.group = f"239.74.19.{os.getpid() % 100 + 100 + len(name)}"
        self.port = 45000 + (os.getpid() * 7 + len(name) * 13) % 5000
        self.log = tmp / f"ecu-{name}.log"
        self.watch = BusWatch(self.group, self.port)
        self.proc = subprocess.Popen([PY, "-m", "exhil.cli", "ecu", "run", "--bus",
                                      f"udp_multicast:{self.group}:{self.port}", "--mode", "realtime", "--telemetry",
                                      "--machine", "bench", *zenoh_args],
                                     stdout=open(self.log, "w"), stderr=subprocess.STDOUT, env=_env(), cwd=REPO,
                                     start_new_session=True)

    def wait_ready(self, session, timeout: float = 60.0) -> dict:
        """Until the ECU answers `info` with its command path declared (its status)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert self.proc.poll() is None, f"the ECU exited: {self.log.read_text()}"
            for r in session.get("excavator/bench/ecu/info", timeout=1.0):
                if r.ok is not None:
                    info = json.loads(r.ok.payload.to_string())
                    if (info.get("status") or {}).get("commands"):
                        return info
            time.sleep(0.2)
        raise AssertionError(f"the ECU's command path never appeared: {self.log.read_text()}")

    def info(self, session) -> dict:
        for r in session.get("excavator/bench/ecu/info", timeout=2.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_string())
        raise AssertionError("no info from the ECU")

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.watch.close()


class BusWatch:
    """Every ECU status frame on the bus: (receive time, what it says that a request could change)."""

    def __init__(self, group: str, port: int):
        profile = load_profile("bench")
        self.contract = BusContract.from_profile(profile)
        self.names = {v: k for k, v in choice_table(self.contract, "bench.request").items()}
        self.results = {v: k for k, v in choice_table(self.contract, "ecu.request_result").items()}
        self.modes = {v: k for k, v in choice_table(self.contract, "ecu.mode").items()}
        self._ecu = self.contract.frame_id("ecu.mode")
        self.bus = can.Bus(interface="udp_multicast", channel=group, port=port)
        self.frames: list[tuple[float, tuple]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.1)
            if m is None or m.arbitration_id != self._ecu:
                continue
            f = self.contract.decode(m)
            if f is None or not f.valid:
                continue
            v = f.values
            self.frames.append((time.monotonic(), (
                self.modes[int(v["ecu.mode"])], int(v["ecu.reset_seq"]), int(v["ecu.cycle_seq"]),
                (self.names.get(int(v["ecu.request_code"])), int(v["ecu.request_counter"]),
                 int(v["ecu.request_client"]), self.results[int(v["ecu.request_result"])]))))

    def last(self, timeout: float = 10.0) -> tuple:
        end = time.monotonic() + timeout
        while not self.frames and time.monotonic() < end:
            time.sleep(0.05)
        assert self.frames, "no ECU status on the bus"
        return self.frames[-1][1]

    def since(self, t: float) -> list[tuple]:
        return [s for ts, s in list(self.frames) if ts >= t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def _open(conf: str | None = None, **settings):
    from exhil.telemetry.config import open_session
    return open_session(ZenohSettings(config_file=conf, **settings), retry_for=0.0)


def _replies(session, selectors: list[str]) -> dict[str, list]:
    """Every selector queried at once (action=reset as a parameter), then every reply collected:
    ("ok", decoded) or ("err", decoded)."""
    pending = {sel: session.get(f"{sel}?action={ACTION}" if "?" not in sel else sel, timeout=2.0)
               for sel in selectors}
    out = {}
    for sel, handler in pending.items():
        got = []
        for r in handler:
            if r.ok is not None:
                got.append(("ok", json.loads(r.ok.payload.to_string())))
            else:
                got.append(("err", json.loads(r.err.payload.to_string())))
        out[sel] = got
    return out


def _operator_exact(ecu: EcuProcess, operator, before: tuple) -> None:
    """The operator's exact key, in each form: each carried out (the reset count moves on the bus, the
    echo says RESET done, client 0: a request that came over Zenoh)."""
    seq = before[1]
    for sel in EXACT:
        time.sleep(0.12)                                  # the ECU takes requests 100 ms apart
        if "?" in sel:
            (reply,) = list(operator.get(sel, timeout=3.0))
        else:
            (reply,) = list(operator.get(sel, payload=ACTION, timeout=3.0))
        assert reply.ok is not None, reply.err.payload.to_string()
        answer = json.loads(reply.ok.payload.to_string())
        assert answer["accepted"] is True and answer["result"] == "DONE", (sel, answer)
        seq = (seq + 1) & 0x0F
        end = time.monotonic() + 5
        while time.monotonic() < end and ecu.watch.last()[1] != seq:
            time.sleep(0.02)
        status = ecu.watch.last()
        assert status[1] == seq and status[3] == ("RESET", 0, 0, "DONE"), (sel, status)


# ---------------------------------------------------------------------------- the matrix
@pytest.mark.parametrize("kind", ["userpass", "mtls"])
def test_only_the_operators_exact_key_is_carried_out(kind, tmp_path, certs, capsys):
    transport = Transport(kind, tmp_path, certs if kind == "mtls" else None)
    ecu = sessions = None
    try:
        ecu = EcuProcess(tmp_path, kind, "--zenoh-commands", "--zenoh-config", transport.client_file("machine"))
        sessions = {}
        for who in ("none", "stranger", "viewer", "machine", "operator"):
            try:
                sessions[who] = _open(transport.client_file(who))
            except ConnectionError:
                sessions[who] = None
        assert sessions["none"] is None                          # no credentials: no session at all
        assert (sessions["stranger"] is None) is (kind == "userpass")   # an unknown user: none either
        assert all(sessions[w] is not None for w in ("viewer", "machine", "operator"))
        info = ecu.wait_ready(sessions["operator"])
        assert "probed" in info["status"]["commands_access"]
        before = ecu.watch.last()
        t0 = time.monotonic()
        answers = {}
        for who, s in sessions.items():
            if s is not None:
                answers[who] = _replies(s, NOT_EXACT + ([] if who == "operator" else EXACT))
        time.sleep(0.3)                                          # the ECU's status frames meanwhile
        seen = ecu.watch.since(t0)
        assert seen and set(seen) == {before}, [s for s in seen if s != before][:3]   # nothing moved
        accepted = [(who, sel) for who, a in answers.items() for sel, rs in a.items()
                    if any(kind_ == "ok" and r.get("accepted") for kind_, r in rs)]
        assert accepted == []
        # the router stopped every one: none reached the ECU (its own check is the default transport's test)
        assert sum(len(rs) for a in answers.values() for rs in a.values()) == 0
        assert ecu.info(sessions["operator"])["status"]["requests"] == {"accepted": 0, "refused": 0, "not_exact": 0}
        _operator_exact(ecu, sessions["operator"], before)
        # a viewer still reads telemetry and info
        assert ecu.info(sessions["viewer"])["node"] == "ecu"
        # the operator's command line (exhil ecu ACTION --over-zenoh, in this process): the viewer's is refused
        from exhil.cli import main
        for who, code, said in (("viewer", 1, "over Zenoh refused: no answer within 2.0 s"),
                                ("operator", 0, "estop done over Zenoh (mode ESTOP)")):
            time.sleep(0.12)
            capsys.readouterr()
            assert main(["ecu", "estop", "--over-zenoh", "--zenoh-config", transport.client_file(who),
                         "--timeout", "2"]) == code
            out = capsys.readouterr().out
            assert said in out, out
        end = time.monotonic() + 5
        while ecu.watch.last()[0] != "ESTOP" and time.monotonic() < end:
            time.sleep(0.02)
        assert ecu.watch.last()[0] == "ESTOP" and ecu.watch.last()[3] == ("ESTOP", 0, 0, "DONE")
    finally:
        for s in (sessions or {}).values():
            if s is not None:
                s.close()
        if ecu is not None:
            ecu.close()
        transport.close()
    assert "Traceback" not in ecu.log.read_text()


def test_the_default_peer_refuses_commands_unless_told_it_is_a_loopback_bench(tmp_path, capsys):
    rendezvous = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = ["ecu", "run", "--bus", "udp_multicast:239.74.19.99:44999", "--mode", "realtime", "--telemetry",
              "--zenoh-rendezvous", rendezvous]
    p = subprocess.run([PY, "-m", "exhil.cli", *common, "--zenoh-commands"], capture_output=True, text=True,
                       timeout=120, env=_env(), cwd=REPO)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (p.returncode, p.stderr)
    assert "--zenoh-commands refused" in p.stderr and "no identity of its own" not in p.stderr
    assert "--zenoh-commands-unauthenticated-loopback" in p.stderr and "Traceback" not in p.stderr
    # (the same command line in this process: it refuses before the node starts)
    from exhil.cli import main
    for argv, why in (([*common, "--zenoh-commands-unauthenticated-loopback", "--listen", "tcp/0.0.0.0:0"],
                       "tcp/0.0.0.0:0 is not a loopback endpoint"),
                      (["ecu", "run", "--bus", common[3], "--zenoh-commands"], "--zenoh-commands needs --telemetry")):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert why in err and len(err.strip().splitlines()) == 1, err

    ecu = EcuProcess(tmp_path, "loopback", "--zenoh-commands-unauthenticated-loopback", "--zenoh-rendezvous",
                     rendezvous)
    peer = None
    try:
        peer = _open(rendezvous=rendezvous)
        info = ecu.wait_ready(peer)
        assert "NO authentication" in info["status"]["commands_access"]
        before = ecu.watch.last()
        t0 = time.monotonic()
        answers = _replies(peer, NOT_EXACT)
        time.sleep(0.3)
        seen = ecu.watch.since(t0)
        assert seen and set(seen) == {before}, [s for s in seen if s != before][:3]
        # no access control here: every query reached the ECU, which refused each in one line (wide ones
        # also reach the nodes' info queryables, which answer what they always answer)
        for sel, rs in answers.items():
            rs = [r for r in rs if "accepted" in r[1]]
            assert len(rs) == 1 and rs[0][0] == "err", (sel, rs)
            error = rs[0][1]["error"]
            assert error == f"refused: only a query for exactly {KEY} is carried out, not {sel}", error
        assert ecu.info(peer)["status"]["requests"]["not_exact"] == len(NOT_EXACT)
        _operator_exact(ecu, peer, before)                 # any local peer is the operator here
    finally:
        if peer is not None:
            peer.close()
        ecu.close()
    log = ecu.log.read_text()
    assert "WARNING: ECU commands over Zenoh WITHOUT authentication or access control" in log, log
    assert "Traceback" not in log


def test_an_ecu_whose_router_lets_its_identity_command_refuses_to_start(tmp_path):
    """A router that authenticates (the machine's credentials open a session) but has no access control,
    and the router as shipped before this fix (its deny rule named the request key; a wildcard query of the
    machine identity went through): the ECU's probe sees its own identity's command query arrive."""
    import subprocess as sp
    users = tmp_path / "users.txt"
    users.write_text("machine:m-pw\noperator:o-pw\nviewer:v-pw\n")
    no_acl = ('{ mode: "router", scouting: { multicast: { enabled: false } }, transport: { auth: { usrpwd: '
              f'{{ user: "router", password: "r-pw", dictionary_file: {json.dumps(str(users))} }} }} }} }}')
    old = sp.run(["git", "show", "c9aa40b:zenoh/router-acl.json5"], cwd=REPO, capture_output=True, text=True)
    configs = [("no access control", no_acl)]
    if old.returncode == 0:                                        # a clone with the history
        configs.append(("the old rules", old.stdout.replace('"users.txt"', json.dumps(str(users)))))
    for name, text in configs:
        router, port = _router(tmp_path, text)
        try:
            conf = tmp_path / f"machine-{port}.json5"
            conf.write_text((REPO / "zenoh" / "client-machine.json5").read_text()
                            .replace("tcp/ROUTER_HOST:7447", f"tcp/127.0.0.1:{port}").replace("CHANGE-ME-machine", "m-pw"))
            p = subprocess.run([PY, "-m", "exhil.cli", "ecu", "run", "--bus", "udp_multicast:239.74.19.98:44998",
                                "--mode", "realtime", "--telemetry", "--zenoh-commands", "--zenoh-config", str(conf)],
                               capture_output=True, text=True, timeout=120, env=_env(), cwd=REPO)
        finally:
            _stop(router)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (name, p.returncode, p.stderr)
        assert "forwarded a command query" in p.stderr and "Traceback" not in p.stderr, (name, p.stderr)


# ---------------------------------------------------------------------------- the static checks
def test_command_access_says_what_a_session_lacks():
    from exhil.telemetry.access import CommandsRefused, command_access

    def refused(settings, **kw) -> str:
        with pytest.raises(CommandsRefused) as e:
            command_access(settings, **kw)
        return str(e.value)

    z = REPO / "zenoh"
    assert "no identity of its own" in refused(ZenohSettings(connect=["tcp/10.0.0.1:7447"]))
    assert "no authentication" in refused(ZenohSettings())                    # the loopback peer
    assert "no access control" in refused(ZenohSettings(config_file=str(z / "router.json5")))
    assert "listens on tcp/0.0.0.0:7448" in refused(ZenohSettings(config_file=str(z / "client-machine.json5"),
                                                                 listen=["tcp/0.0.0.0:7448"]))
    a = command_access(ZenohSettings(config_file=str(z / "client-machine.json5")))
    assert a.kind == "router" and a.probe and a.warning is None
    assert command_access(ZenohSettings(config_file=str(z / "client-tls.json5"))).probe
    assert command_access(ZenohSettings(config_file=str(z / "router-acl.json5"))).kind == "local"
    assert command_access(ZenohSettings(config_file=str(z / "router-tls.json5"))).kind == "local"
    loop = command_access(ZenohSettings(), unauthenticated_loopback=True)
    assert loop.kind == "unauthenticated-loopback" and not loop.probe and "WITHOUT authentication" in loop.warning
    assert "not a loopback endpoint" in refused(ZenohSettings(connect=["tcp/192.168.1.5:7447"]),
                                                unauthenticated_loopback=True)


def test_the_two_shipped_routers_have_the_same_rules():
    """router-tls.json5 is router-acl.json5's access control matched on certificate names: the same rules and
    policies, the same identities."""
    acl = [json.loads(zenoh.Config.from_file(str(REPO / "zenoh" / f)).get_json("access_control"))
           for f in ("router-acl.json5", "router-tls.json5")]
    assert acl[0]["rules"] == acl[1]["rules"] and acl[0]["policies"] == acl[1]["policies"]
    assert acl[0]["enabled"] and acl[0]["default_permission"] == "deny" == acl[1]["default_permission"]
    names = [{s["id"]: s.get(k) for s in a["subjects"]} for a, k in zip(acl, ("usernames", "cert_common_names"))]
    assert names[0] == names[1] == {"machines": ["machine"], "operators": ["operator"], "viewers": ["viewer"]}
