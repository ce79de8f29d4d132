"""Telemetry over Zenoh (issue 5), with real Zenoh sessions; subscribers in separate processes.

Every test runs its sessions in peer mode on loopback, on its own port, multicast scouting off
(exhil.telemetry.config): a rendezvous endpoint tcp/127.0.0.1:PORT that each process listens on or
connects to. Sessions are closed explicitly.

- codec and ring: round trip, NaN, sizes; overflow is counted, order kept;
- a recorder in another process (`python -m exhil.telemetry record`) gets every tick of a lockstep run,
  in order, none lost; the values are the ones the gateway used and the bus carried; `report` gives the
  gateway's RMSE and MAXE to the last bit and the keys of `exhil run --json`;
- liveliness tokens and the info queryable of the three nodes;
- `monitor --once` (another process) shows a running run;
- a subscriber process that never reads does not block the loop (real time), nothing dropped at the source;
- access control: a router with user/password and zenoh/router-acl.json5: a viewer reads telemetry but its
  request to the ECU is refused, an operator's is carried out, wrong credentials open no session;
- a router that goes down mid-run, or no Zenoh at all at the start: the run goes on, nothing blocks;
- slow: the full 22 s S1 cycle recorded: 22 000 ticks of the cycle, the report equal to the run's --json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from exhil_lib.machine import JOINTS  # noqa: E402
from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep, run_embedded_realtime  # noqa: E402
from exhil.telemetry import schema  # noqa: E402
from exhil.telemetry.client import StreamCheck, TelemetryClient  # noqa: E402
from exhil.telemetry.config import ZenohSettings, free_tcp_port  # noqa: E402
from exhil.telemetry.publish.publisher import Telemetry  # noqa: E402
from exhil.telemetry.report import load, report  # noqa: E402
from exhil.telemetry.ring import Ring  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


@pytest.fixture
def rendezvous():
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start_recorder(path: Path, rendezvous: str, *extra) -> subprocess.Popen:
    ready = path.with_suffix(".ready")
    proc = subprocess.Popen([PY, "-m", "exhil.telemetry", "record", str(path), "--zenoh-rendezvous", rendezvous,
                             "--ready-file", str(ready), "--wait", "120", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=REPO)
    end = time.monotonic() + 60
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"recorder did not start: {proc.stdout.read()}")
        time.sleep(0.05)
    return proc


def short_scenario(tmp_path: Path) -> str:
    """The first phase of S1 (2.6 s) as a scenario of its own: a short real-time cycle."""
    p = tmp_path / "short.toml"
    p.write_text('name = "short"\nduration = 2.6\nvia_velocities = "smooth"\n'
                 "[start]\nt = 0.0\njoints_deg = [22.3, -64.0, 6.5]\n"
                 '[[phases]]\nname = "contacting"\nwaypoints = [\n'
                 "  { t = 0.65, joints_deg = [18.9, -60.6, 7.2] },\n"
                 "  { t = 1.95, joints_deg = [5.9, -46.1, 10.4] },\n"
                 "  { t = 2.60, joints_deg = [2.8, -42.0, 11.2] },\n]\n")
    return str(p)


# ---------------------------------------------------------------------------- codec and ring
def test_batch_round_trip_and_errors():
    rng = np.random.default_rng(1)
    n = 17
    cols = {}
    for c in schema.GATEWAY_JOINTS.columns:
        shape = (n, c.width) if c.width > 1 else (n,)
        cols[c.name] = rng.integers(0, 5, shape) if c.dtype[1] in "iu" else rng.normal(size=shape)
    cols["tick"] = np.arange(100, 100 + n)
    cols["sliding"][3, 1] = np.nan
    payload = schema.encode_batch(schema.GATEWAY_JOINTS, 7, 3, 123456789, cols)
    assert len(payload) == schema.HEADER_SIZE + n * schema.GATEWAY_JOINTS.row_size
    b = schema.decode_batch(payload)
    assert (b.seq, b.first_tick, b.n, b.dropped, b.epoch_ns) == (7, 100, n, 3, 123456789)
    for c in schema.GATEWAY_JOINTS.columns:
        want = np.asarray(cols[c.name]).astype(c.dtype)
        np.testing.assert_array_equal(b.columns[c.name], want, err_msg=c.name)
    rows = schema.batch_rows(b)
    assert rows[3]["sliding"][1] is None and rows[0]["tick"] == 100
    json.dumps(rows)                                  # JSON-clean (NaN -> null)
    with pytest.raises(ValueError):
        schema.decode_batch(b"XXXX" + payload[4:])
    with pytest.raises(ValueError):
        schema.decode_batch(payload[:-1])
    d = schema.describe()
    assert d["version"] == schema.SCHEMA_VERSION and len(d["streams"]) == 2


def test_ring_keeps_order_and_counts_overflow():
    r = Ring([("tick", "q", 1), ("x", "d", 3)], capacity=1024)
    for k in range(700):
        r.push(k, k * 1.0, 0.0, 0.0)
    rec, first = r.take()
    assert first == 0 and rec["tick"].tolist() == list(range(700)) and r.dropped == 0
    for k in range(700, 3000):                        # the consumer falls behind by more than a turn
        r.push(k, 0.0, 0.0, 0.0)
    rec, first = r.take()
    assert r.dropped == 3000 - 700 - 1023               # capacity - 1 records are kept
    assert rec["tick"].tolist() == list(range(3000 - 1023, 3000)) and first == 3000 - 1023
    rec, _ = r.take(limit=10)                         # nothing new, and a limit behind the tail
    assert len(rec) == 0


def test_stream_check_counts_gaps():
    c = StreamCheck()
    mk = lambda seq, first, n: schema.Batch(schema.GATEWAY_JOINTS, seq, first, 0, 0,  # noqa: E731
                                            {"tick": np.arange(first, first + n)})
    c.add(mk(0, 0, 10))
    c.add(mk(1, 10, 10))
    c.add(mk(3, 30, 10))
    s = c.summary()
    assert s["lost_batches"] == 1 and s["lost_rows"] == 10 and s["rows"] == 30


# ---------------------------------------------------------------------------- a run, a recorder process
def _run_with_tap(tel, max_time=None, scenario="s1"):
    """A lockstep run on the embedded bus with telemetry; a tap on the same virtual channel keeps what
    the bus carried each tick: the decoded sensor positions and valve commands."""
    import can
    cfg = RunConfig(scenario=scenario)
    profile = resolve_profile(cfg)
    tap = {"bus": None, "pos": {}, "cmd": {}, "enable": {}}

    def on_tick(t, plant, ecu, gw):
        if tap["bus"] is None:
            tap["bus"] = can.Bus(interface="embedded", channel=gw.bus.channel_id)
            tap["first"] = gw.tick            # frames of later ticks only
            return
        k = gw.tick - 1
        pos = [None, None, None]
        while (msg := tap["bus"].recv(0.0)) is not None:
            f = gw.contract.decode(msg)
            if f is None or not f.valid:
                continue
            for i, j in enumerate(JOINTS):
                if f"{j}.position" in f.values:
                    pos[i] = gw.inputs.calibration[i].to_position(f.values[f"{j}.position"])
                if f"{j}.valve_command" in f.values:
                    tap["cmd"].setdefault(k, [None] * 3)[i] = f.values[f"{j}.valve_command"]
                    if f"{j}.valve_enable" in f.values:
                        tap["enable"].setdefault(k, [None] * 3)[i] = f.values[f"{j}.valve_enable"]
        if None not in pos:
            tap["pos"][k] = pos

    try:
        gw, clock, wall, nodes = run_embedded_lockstep(cfg, profile, telemetry=tel, on_tick=on_tick,
                                                       max_time=max_time)
    finally:
        if tap["bus"] is not None:
            tap["bus"].shutdown()
    return gw, clock, tap


def _check_recording(path: Path, gw, tap=None):
    rec = load(path)
    g = rec.gateway
    ticks = g["tick"]
    # every tick of the run, in order, none lost
    assert ticks.tolist() == list(range(gw.tick)), "ticks missing or out of order"
    assert rec.plant["tick"].tolist() == list(range(rec.plant["tick"].size))
    # the cycle's ticks are the gateway's recorded ones, with the same float64 values
    filled = gw.record.filled
    incycle = g["phase"] == schema.PHASE_CODE["cycle"]
    assert int(incycle.sum()) == int(filled.sum())
    np.testing.assert_array_equal(g["reference"][incycle], gw.record.reference[filled])
    np.testing.assert_array_equal(g["position"][incycle], gw.record.position[filled])
    np.testing.assert_array_equal(g["command"][incycle], gw.record.command[filled])
    np.testing.assert_array_equal(g["error"], g["reference"] - g["position"])
    np.testing.assert_array_equal(g["compute"], gw.stats.compute[: gw.stats.n])
    if tap is not None:
        # what the bus carried: positions exactly (same decode + calibration), commands as quantised
        ks = sorted(k for k in tap["pos"] if k < ticks.size)
        assert len(ks) > 0.9 * ticks.size
        np.testing.assert_array_equal(g["position"][ks], np.array([tap["pos"][k] for k in ks]))
        ks = sorted(k for k in tap["cmd"] if k < ticks.size and None not in tap["cmd"][k])
        assert len(ks) > 0.9 * ticks.size
        q = [gw.contract.quantiser(f"{j}.valve_command") for j in JOINTS]
        sent = np.array([[q[i](float(g["command"][k, i]) if g["drive"][k] else 0.0) for i in range(3)] for k in ks])
        np.testing.assert_array_equal(sent, np.array([tap["cmd"][k] for k in ks]))
    return rec


def test_recorder_process_gets_every_tick_and_the_gateway_metrics(tmp_path, rendezvous):
    f = tmp_path / "run.mcap"
    rec_proc = start_recorder(f, rendezvous)
    try:
        with Telemetry("bench", ZenohSettings(rendezvous=rendezvous)) as tel:
            time.sleep(0.3)                     # the recorder's subscription reaches this session
            gw, clock, tap = _run_with_tap(tel, max_time=3.0)
        out, _ = rec_proc.communicate(timeout=60)
    finally:
        rec_proc.kill()
    assert rec_proc.returncode == 0, out
    c = gw.telemetry.counters()
    assert c["dropped"] == 0 and c["offer_errors"] == 0 and c["rows"] == c["offered"] == gw.stats.ticks
    rec = _check_recording(f, gw, tap)
    # report: the gateway's own metrics, to the last bit, and `exhil run --json`'s keys
    rep = report(rec)
    mine = gw.metrics()
    for j in JOINTS:
        assert rep["joints"][j] == mine["joints"][j], j
    assert rep["average"] == mine["average"] and rep["samples"] == mine["samples"]
    loop = gw.loop_summary(clock)
    assert rep["loop"]["compute_us"] == loop["compute_us"] and rep["loop"]["ticks"] == loop["ticks"]
    for k in ("scenario", "controller", "mode", "bus", "joints", "average", "loop", "processes", "profile",
              "feedforward", "samples", "cycle_duration_s", "gains"):
        assert k in rep, k
    assert rep["bus"] == {"interface": "embedded", "channel": gw.profile.bus.channel}
    assert rep["scenario"] == "s1" and rep["controller"] == "fo-astsmc" and rep["mode"] == "lockstep"
    # the command line, with plots and --json
    js = tmp_path / "rep.json"
    r = subprocess.run([PY, "-m", "exhil.telemetry", "report", str(f), "--json", str(js), "--plots", str(tmp_path)],
                       capture_output=True, text=True, env=_env(), cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(js.read_text())["average"] == mine["average"]
    assert (tmp_path / "run-tracking.png").stat().st_size > 10000
    assert f"{mine['average']['rmse_mm']:.3f}" in r.stdout


def test_liveliness_and_info_queryables(rendezvous):
    with TelemetryClient("bench", ZenohSettings(rendezvous=rendezvous), retry_for=5) as client:
        tel = Telemetry("bench", ZenohSettings(rendezvous=rendezvous), status_period=0.2)
        done = threading.Event()
        result = {}

        def runner():
            with tel:
                result["gw"], *_ = run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), telemetry=tel,
                                                         max_time=1.0, on_tick=lambda *a: time.sleep(0.002))
                done.wait(30)                   # stay up until the queries are done

        th = threading.Thread(target=runner)
        th.start()
        try:
            end = time.monotonic() + 30
            while client.alive != {"gateway", "plant", "ecu"} and time.monotonic() < end:
                client.get(timeout=0.1)
            assert client.alive == {"gateway", "plant", "ecu"}
            infos = {n: client.query(n, "info", timeout=3.0) for n in ("gateway", "plant", "ecu")}
            # one query for every node: each replies under its own key, so Zenoh's default
            # consolidation (one reply per key) keeps all three
            every = client.query("*", "info", timeout=3.0)
        finally:
            done.set()
            th.join(60)
        for n, replies in infos.items():
            assert len(replies) == 1 and replies[0].get("node") == n and replies[0]["schema"] == schema.SCHEMA_VERSION, replies
        assert sorted(r.get("node") for r in every) == ["ecu", "gateway", "plant"], every
        gi = infos["gateway"][0]
        assert gi["config"]["controller"] == "fo-astsmc" and gi["run"]["scenario"] == "s1"
        assert gi["keys"]["joints"] == "excavator/bench/gateway/joints"
        assert [c["name"] for c in gi["streams"][0]["columns"]][:2] == ["tick", "t"]
        assert "mode" in infos["ecu"][0]["status"]
        # the tokens go with the run
        end = time.monotonic() + 10
        while client.alive and time.monotonic() < end:
            client.get(timeout=0.1)
        assert client.alive == set()


class _Stop(Exception):
    pass


def test_monitor_once_shows_a_running_run(rendezvous):
    mon = subprocess.Popen([PY, "-m", "exhil.telemetry", "monitor", "--once", "--zenoh-rendezvous", rendezvous,
                            "--timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=_env(), cwd=REPO)
    stop = threading.Event()

    def slow(*a):
        time.sleep(0.001)                       # a lockstep run at about real time: the monitor has time to look
        if stop.is_set():
            raise _Stop

    def runner(tel):
        try:
            run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), telemetry=tel, max_time=20.0, on_tick=slow)
        except _Stop:
            pass

    try:
        with Telemetry("bench", ZenohSettings(rendezvous=rendezvous)) as tel:
            th = threading.Thread(target=runner, args=(tel,))
            th.start()
            try:
                out, err = mon.communicate(timeout=90)
            finally:
                stop.set()
                th.join(60)
    finally:
        mon.kill()
    assert mon.returncode == 0, err
    assert "machine bench" in out and "ref mm" in out
    for j in JOINTS:
        line = next(ln for ln in out.splitlines() if ln.startswith(j))
        numbers = [x for x in line.split()[1:] if x.lstrip("+-").replace(".", "", 1).isdigit()]
        assert len(numbers) >= 6, line
    assert "loop:" in out and "ECU:" in out


STALLED = r"""
import sys, time, zenoh
from exhil.telemetry.config import ZenohSettings, open_session
s = open_session(ZenohSettings(rendezvous=sys.argv[1]))
sub = s.declare_subscriber("excavator/**", zenoh.handlers.FifoChannel(1))   # never read
print("ready", flush=True)
try:
    time.sleep(120)
finally:
    s.close()
"""


def test_a_subscriber_that_never_reads_does_not_block_the_loop(tmp_path, rendezvous):
    # a shared machine stalls for milliseconds: no timing fault may end the run (the jitter figures are
    # the benchmark's business: python -m exhil.benchmarks.telemetry)
    cfg = RunConfig(scenario=short_scenario(tmp_path), mode="realtime",
                    timing_overrides={"sensor_timeout": 0.5, "valve_timeout": 0.5, "heartbeat_timeout": 1.0,
                                      "max_counter_delta": 15, "overrun_streak": 1_000_000})
    profile = resolve_profile(cfg)
    proc = subprocess.Popen([PY, "-c", STALLED, rendezvous], stdout=subprocess.PIPE, text=True, env=_env(), cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with Telemetry("bench", ZenohSettings(rendezvous=rendezvous)) as tel:
            time.sleep(0.5)
            # saturate the link first (10 MB: more than the socket buffers hold), so that the whole run
            # publishes into a full queue (from the publisher process, which holds the session)
            assert tel.flood("excavator/bench/junk", 4000, 2500)["ok"]
            t0 = time.monotonic()
            gw, clock, wall, _ = run_embedded_realtime(cfg, profile, telemetry=tel)
            elapsed = time.monotonic() - t0
        c = gw.telemetry.counters()                   # after the close: everything flushed
    finally:
        proc.kill()
        proc.wait()
    loop = gw.loop_summary(clock)
    assert gw.sequencer.cycle_done, gw.sequencer.cycle_aborted
    assert elapsed < 2.6 + 0.1 + 4.0                   # nothing waited for the subscriber
    assert c["dropped"] == 0 and c["offer_errors"] == 0 and c["offered"] == gw.stats.ticks
    assert c["rows"] == gw.stats.ticks                 # everything was handed to Zenoh (which may drop it)
    assert loop["ticks"] == gw.stats.ticks and "jitter_us" in loop


def _router(port: int, tmp_path: Path, config: str | None = None) -> subprocess.Popen:
    ready = tmp_path / f"router-{port}.ready"
    if ready.exists():
        ready.unlink()
    cmd = [PY, "-m", "exhil.telemetry.router", "--listen", f"tcp/127.0.0.1:{port}", "--ready-file", str(ready)]
    if config:
        cmd += ["--config", config]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=REPO)
    end = time.monotonic() + 30
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"router did not start: {proc.stdout.read()}")
        time.sleep(0.05)
    return proc


def test_a_router_that_goes_down_does_not_block_the_loop(tmp_path):
    port = free_tcp_port()
    router = _router(port, tmp_path)
    killed = {}

    def kill_router(t, plant, ecu, gw):
        if gw.tick == 1000 and not killed:
            router.kill()
            router.wait()
            killed["at"] = time.monotonic()
    try:
        with Telemetry("bench", ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])) as tel:
            t0 = time.monotonic()
            gw, clock, wall, _ = run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), telemetry=tel,
                                                       max_time=3.0, on_tick=kill_router)
            elapsed = time.monotonic() - t0
        c = gw.telemetry.counters()
    finally:
        router.kill()
    assert killed and gw.stats.ticks == 3001
    assert c["offered"] == c["rows"] + c["unwatched"] == gw.stats.ticks       # nobody subscribed: not built
    assert c["dropped"] == 0 and c["offer_errors"] == 0
    assert elapsed < 30


def test_no_zenoh_at_start_means_no_telemetry_not_no_run(caplog):
    port = free_tcp_port()                               # nobody listens there
    with Telemetry("bench", ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])) as tel:
        gw, *_ = run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), telemetry=tel, max_time=0.3)
    assert gw.telemetry is None and tel.error and gw.stats.ticks == 301
    assert any("telemetry is off" in r.getMessage() for r in caplog.records)
    with pytest.raises(ConnectionError):
        Telemetry("bench", ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"]), required=True).open()


# ---------------------------------------------------------------------------- access control
def _acl_router(tmp_path: Path, port: int) -> subprocess.Popen:
    """zenoh/router-acl.json5 as shipped, with this test's users and port."""
    users = tmp_path / "users.txt"
    users.write_text("machine:m-pw\noperator:o-pw\nviewer:v-pw\n")
    conf = tmp_path / "router.json5"
    text = (REPO / "zenoh" / "router-acl.json5").read_text().replace('"users.txt"', json.dumps(str(users)))
    conf.write_text(text)
    return _router(port, tmp_path, str(conf))


def _client_file(tmp_path: Path, who: str, password: str, port: int) -> str:
    """zenoh/client-<who>.json5 (client-viewer.json5 for a stranger) for this router and these credentials."""
    template = who if who in ("machine", "operator", "viewer") else "viewer"
    text = (REPO / "zenoh" / f"client-{template}.json5").read_text()
    text = text.replace("tcp/ROUTER_HOST:7447", f"tcp/127.0.0.1:{port}")
    text = text.replace(f'user: "{template}"', f'user: "{who}"')
    text = text.replace(f'password: "CHANGE-ME-{template}"', f'password: "{password}"')
    p = tmp_path / f"client-{who}-{password}.json5"
    p.write_text(text)
    return str(p)


def test_access_control_refuses_a_denied_identity(tmp_path):
    import can
    from dbc.codec import BusContract
    from exhil.running.run import ECU_READS, build_ecu, node_filters
    from exhil_lib.profile import load_profile

    port = free_tcp_port()
    router = _acl_router(tmp_path, port)
    try:
        profile = load_profile(None)
        contract = BusContract.from_profile(profile)
        bus = can.Bus(interface="virtual", channel=f"acl-{port}", can_filters=node_filters(contract, ECU_READS))
        machine = Telemetry("bench", ZenohSettings(config_file=_client_file(tmp_path, "machine", "m-pw", port)),
                            commands=True, status_period=0.1)
        stop = threading.Event()
        with machine:
            ecu = build_ecu(bus, profile, autostart=False, telemetry=machine)

            def tick():
                t = 0.0
                while not stop.is_set():
                    ecu.step(t)
                    t += 0.01
                    time.sleep(0.01)
            th = threading.Thread(target=tick)
            th.start()
            try:
                viewer = TelemetryClient("bench", ZenohSettings(config_file=_client_file(tmp_path, "viewer", "v-pw", port)),
                                         retry_for=5).open()
                operator = TelemetryClient("bench", ZenohSettings(config_file=_client_file(tmp_path, "operator", "o-pw", port)),
                                           retry_for=5).open()
                try:
                    # a viewer reads telemetry and info
                    end = time.monotonic() + 10
                    seen = False
                    while not seen and time.monotonic() < end:
                        m = viewer.get(timeout=0.2)
                        seen = m is not None and m.node == "ecu" and m.leaf == "status"
                    assert seen, "the viewer receives no telemetry"
                    assert viewer.query("ecu", "info")[0]["node"] == "ecu"
                    # ... but its request never reaches the ECU
                    assert viewer.query("ecu", "request", params="action=estop", timeout=1.5) == []
                    time.sleep(0.2)
                    assert ecu.mode == "OFF"
                    # an operator's is carried out
                    replies = operator.query("ecu", "request", params="action=estop", timeout=3.0)
                    assert replies and replies[0]["accepted"] is True and replies[0]["mode"] == "ESTOP", replies
                    assert ecu.mode == "ESTOP"
                    bad = operator.query("ecu", "request", params="action=launch", timeout=3.0)
                    assert bad and "error" in bad[0]
                finally:
                    viewer.close()
                    operator.close()
                # wrong password, unknown user: no session at all
                for who, pw in (("viewer", "wrong"), ("mallory", "x")):
                    with pytest.raises(ConnectionError):
                        TelemetryClient("bench", ZenohSettings(config_file=_client_file(tmp_path, who, pw, port)),
                                        retry_for=0).open()
            finally:
                stop.set()
                th.join(10)
        bus.shutdown()
    finally:
        router.terminate()
        router.wait(10)


# ---------------------------------------------------------------------------- the full cycle
@pytest.mark.slow
def test_full_s1_cycle_recorded_in_another_process(tmp_path, rendezvous):
    """exhil.running.run.run as `exhil run --telemetry` calls it; `exhil record` in another process; the report
    has the run's --json figures."""
    from exhil.running.run import run
    f = tmp_path / "s1.mcap"
    rec_proc = start_recorder(f, rendezvous)
    try:
        with Telemetry("bench", ZenohSettings(rendezvous=rendezvous)) as tel:
            time.sleep(0.3)
            result = run(RunConfig(scenario="s1"), telemetry=tel)
        out, _ = rec_proc.communicate(timeout=120)
    finally:
        rec_proc.kill()
    assert rec_proc.returncode == 0, out
    rec = load(f)
    g = rec.gateway
    assert g["tick"].tolist() == list(range(result["loop"]["ticks"]))          # all ticks, in order
    incycle = g["phase"] == schema.PHASE_CODE["cycle"]
    assert int(incycle.sum()) == result["samples"] >= 22000                   # the whole 22 s cycle
    rep = report(rec)
    for k in ("scenario", "controller", "mode", "bus", "processes", "profile", "feedforward", "joints",
              "average", "samples", "cycle_duration_s", "gains"):
        assert rep[k] == result[k], k
    for k in ("ticks", "compute_us", "overruns", "frames_in", "frames_out", "clock", "faults"):
        assert rep["loop"][k] == result["loop"][k], k
    for j in JOINTS:                                           # "to the last printed digit"
        assert f"{rep['joints'][j]['rmse_mm']:.3f}" == f"{result['joints'][j]['rmse_mm']:.3f}"
