"""The live views (issue 22), tested as a user sees them.

- the layout reads only channels the recorder and the bridge write, and only fields their schemas
  have; a recording has the bridge's channels with the same schemas (one layout serves both);
- Foxglove: the @foxglove/ws-protocol client from npm, under Node (not this project's code), against
  `exhil foxglove` (the viewer identity, through a router with zenoh/router-acl.json5) during a
  real-time S1 run of `exhil run` (the machine identity): every advertised channel, every schema,
  every tick (no gap, no repeat), the run's RMSE from the joints' messages within 1e-6 mm, the 3D
  scene's transforms equal to the plant's joint angles, a second, stalled viewer changes nothing;
- the panel: headless Chromium (Debian's) driven by Playwright, during a real-time run of the three
  node processes on udp_multicast: the plots fill, START moves the boom (a bus listener sees the valve
  commands leave neutral within 0.5 s of the click), E-STOP puts every valve command at neutral within
  100 ms, RESET clears it; nothing is fetched from anywhere but the panel's own server; the panel's
  server maps none of Zenoh's shared memory (what made its RSS grow in 18 MB steps);
- every new command's bad input: one line, exit 2.

Node (and hil_tests/js's packages) and Chromium are installed by hil_tests/run; a test that finds
them missing fails, it does not skip. Costs, measured on the 2-core shared VM while other jobs loaded it
(load average 15-25): the five fast tests about 50 s together (most of it starting `exhil` processes);
the Foxglove test 33 s (a 22 s real-time S1 run); the panel test 3.5-8 min (three node processes, a
router, the panel and Chromium, and a page that answers slowly on a loaded host); the panel's shared
memory 1.5-2.2 min (the rig, the panel, 40 s of rows): all three `slow`.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from exhil.live import layout as layout_mod
from exhil.live.channels import known_specs
from exhil.live.rig import REPO, Rig, exhil_cmd, _env
from exhil.telemetry.config import ZenohSettings, free_tcp_port

JS = REPO / "hil_tests" / "js"
CHROMIUM = "/usr/bin/chromium"
# the flags of a headless Chromium on a closed network (docs/live-views.md)
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.fail("Node is not installed: hil_tests/run installs it (apt-get install nodejs npm)")
    if not (JS / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        pytest.fail("hil_tests/js has no node_modules: hil_tests/run installs them (npm ci in hil_tests/js)")
    return node


def _chromium() -> str:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"no {CHROMIUM}: hil_tests/run installs it (apt-get install chromium)")
    try:
        import playwright  # noqa: F401
    except ImportError:
        pytest.fail("the playwright package is not installed: pip install -e '.[test]' (hil_tests/run does)")
    return CHROMIUM


# ---------------------------------------------------------------------------- the layout and the channels
def _schema_fields(spec) -> dict:
    return json.loads(spec.schema_data)


def _check_path(path: str, specs: dict) -> None:
    """topic.field[.sub][index]: the topic is a channel, the fields are in its JSON Schema."""
    if path.startswith('"'):
        end = path.index('"', 1)
        topic, rest = json.loads(path[: end + 1]), path[end + 1:]
    else:
        topic, _, rest = path.partition(".")
        rest = "." + rest if rest else ""
    assert topic in specs, f"layout path {path}: no channel {topic}"
    spec = specs[topic]
    if not rest:
        return
    assert spec.schema_encoding == "jsonschema", path
    node = _schema_fields(spec)
    for part in rest.lstrip(".").split("."):
        name, _, index = part.partition("[")
        props = node.get("properties") or {}
        assert name in props, f"layout path {path}: {name!r} is not in {spec.schema_name} ({sorted(props)})"
        node = props[name]
        if index:
            i = int(index.rstrip("]"))
            assert node.get("type") == "array" and i < node.get("maxItems", 0), f"layout path {path}: index {i}"
            node = node.get("items", {})


def test_the_shipped_layout_reads_only_what_the_bridge_and_the_recorder_write():
    shipped = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    assert shipped == layout_mod.build("bench"), "docs/foxglove-layout.json is stale: python -m exhil.live.layout"
    specs = {s.topic: s for s in known_specs("bench")}
    for topic in layout_mod.topics(shipped):
        assert topic in specs, f"the layout reads {topic}, which no viewer writes"
    for path in layout_mod.paths(shipped):
        _check_path(path, specs)
    # the 3D panel shows the scene; the log panel reads foxglove.Log
    assert specs["excavator/bench/view/scene"].schema_name == "foxglove.SceneUpdate"
    assert specs["excavator/bench/view/tf"].schema_name == "foxglove.FrameTransforms"
    assert specs["excavator/bench/view/log"].schema_name == "foxglove.Log"
    # another machine's: the same panels, its topics
    other = layout_mod.build("m1")
    assert all(t.startswith("excavator/m1/") for t in layout_mod.topics(other))


def test_the_scene_puts_the_links_and_cylinders_where_the_linkage_does():
    """The 3D scene's pins: the tip where the paper's forward kinematics puts it, each cylinder as long as
    the linkage says for those joint angles; the transforms chain the same angles."""
    import math
    import numpy as np
    from exhil.live.scene import Scene
    from exhil_lib.linkage import cylinder_lengths, tip_pose
    scene = Scene.for_machine(None)
    g = scene.g
    for theta in ([0.39, -1.12, 0.11], [0.05, -0.80, 0.20], [0.60, -1.40, -0.30]):
        pins = scene.pins(theta)
        x, z, _ = tip_pose(g, *theta)
        assert np.allclose(pins["tip"], (x, z), atol=1e-12)
        lengths = cylinder_lengths(g, *theta)
        for name, length in zip(("boom_cylinder", "arm_cylinder", "bucket_cylinder"), lengths):
            (x0, z0), (x1, z1) = pins[name]
            assert math.hypot(x1 - x0, z1 - z0) == pytest.approx(length, abs=1e-9), name
        tf, update = scene.frame(theta, scene.linkage.cylinder_positions(theta), 1_000_000_000)
        # the transforms round-trip through their protobuf encoding (the bytes a viewer gets)
        assert len(tf.encode()) > 0 and len(update.encode()) > 0


def test_a_recording_has_the_bridges_channels_and_schemas(tmp_path):
    """`exhil record` writes what the bridge serves: the same topics, schemas and messages."""
    from mcap.reader import make_reader
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_realtime
    from exhil.telemetry.publish.publisher import Telemetry
    rv = f"tcp/127.0.0.1:{free_tcp_port()}"
    f, ready = tmp_path / "r.mcap", tmp_path / "r.ready"
    rec = subprocess.Popen([sys.executable, "-m", "exhil.telemetry", "record", str(f), "--zenoh-rendezvous", rv,
                            "--ready-file", str(ready), "--wait", "60"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, env=_env(), cwd=REPO)
    try:
        end = time.monotonic() + 60
        while not ready.exists():
            assert rec.poll() is None and time.monotonic() < end, rec.stdout.read()
            time.sleep(0.05)
        # the bus view is made from two loop summaries in a row: at the default 0.1 s of wall time a 1.5 s
        # lockstep run (0.2 s of wall time when the host is quiet) gave one, now and then, and no view/bus
        # in real time, as a recording is made: a lockstep run publishes its 1.5 s in 0.2 s, faster than a
        # machine ever does, and Zenoh's congestion control (drop) lost half of it now and then (680-800 of
        # 1501 ticks in 2 of 10 runs)
        with Telemetry("bench", ZenohSettings(rendezvous=rv), loop_period=0.02) as tel:
            time.sleep(0.3)
            gw, *_ = run_embedded_realtime(RunConfig(mode="realtime"), resolve_profile(RunConfig()), telemetry=tel,
                                           max_time=1.5)
        out, _ = rec.communicate(timeout=60)
    finally:
        rec.kill()
    assert rec.returncode == 0, out
    specs = {s.topic: s for s in known_specs("bench")}
    seen, counts = {}, {}
    with open(f, "rb") as fh:
        for sch, ch, msg in make_reader(fh).iter_messages():
            seen[ch.topic] = (ch.message_encoding, sch.name, sch.encoding, bytes(sch.data))
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    assert set(seen) == set(specs), (set(seen) ^ set(specs))
    for topic, (enc, name, sch_enc, data) in seen.items():
        s = specs[topic]
        assert (enc, name, sch_enc, data) == (s.message_encoding, s.schema_name, s.schema_encoding, s.schema_data), topic
    assert counts["excavator/bench/gateway/joints"] == gw.stats.ticks
    # the scene at 30 Hz of node time
    assert abs(counts["excavator/bench/view/scene"] - 30 * 1.5) <= 2


# ---------------------------------------------------------------------------- Foxglove, live
@pytest.mark.slow
def test_foxglove_client_from_npm_sees_every_tick_of_a_realtime_s1_run(tmp_path):
    node = _node()
    with Rig(tmp_path) as rig:
        rig.start_router()
        url = rig.start_foxglove()
        out, ready = tmp_path / "client.json", tmp_path / "client.ready"
        client = subprocess.Popen([node, str(JS / "foxglove_client.mjs"), "--url", url, "--out", str(out),
                                   "--timeout", "240", "--stall", "--late", "8", "--ready", str(ready)],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=JS)
        try:
            end = time.monotonic() + 60
            while not ready.exists():
                assert client.poll() is None and time.monotonic() < end, client.stdout.read()
                time.sleep(0.05)
            run_json = tmp_path / "run.json"
            run = subprocess.run(exhil_cmd("run", "--mode", "realtime", "--telemetry", *rig.zenoh_args("machine"),
                                           "--timing", "overrun_streak=1000000", "--timing", "sensor_timeout=0.5",
                                           "--timing", "valve_timeout=0.5", "--timing", "heartbeat_timeout=1.0",
                                           "--timing", "max_counter_delta=15", "--json", str(run_json)),
                                 capture_output=True, text=True, env=_env(), cwd=REPO, timeout=300)
            assert run.returncode == 0, run.stdout + run.stderr
            client.wait(120)
        finally:
            if client.poll() is None:
                client.terminate()
                client.wait(10)
        assert client.returncode == 0, client.stdout.read()
        r = json.loads(out.read_text())
        res = json.loads(run_json.read_text())
        bridge_log = rig.log("foxglove")
    assert r["why"] == "end", r["why"]
    # every channel the bridge advertises, each with a schema that parses; every message fits its schema
    channels = {c["topic"]: c for c in r["channels"]}
    expected = {s.topic for s in known_specs("bench")}
    assert expected <= set(channels), expected - set(channels)
    for topic, c in channels.items():
        assert c["messages"] > 0, f"{topic}: nothing received"
        assert c["schemaProblems"] == [] and c["invalid"] == 0, (topic, c["schemaProblems"], c["problems"])
    joint_schema = channels["excavator/bench/gateway/joints"]
    assert {"tick", "reference", "position", "error", "command", "phase"} <= set(joint_schema["properties"])
    assert set(channels["excavator/bench/view/scene"]["entities"]) >= {"boom", "arm", "bucket", "cylinders"}
    # every tick, in order, none missing, none twice, over the whole run: more than the 10 s asked for (in
    # real time a tick is a deadline met: a loaded host skips some, the tick counter does not)
    j = r["joints"]
    assert j["gaps"] == 0 and j["duplicates"] == 0, j
    assert j["rows"] == j["last_tick"] - j["first_tick"] + 1 and j["last_t"] - j["first_t"] >= 10.0, j
    assert j["cycle_rows"] == res["samples"], (j["cycle_rows"], res["samples"])
    # the run's RMSE, recomputed from the joints' messages
    assert abs(j["average_rmse_mm"] - res["average"]["rmse_mm"]) <= 1e-6, (j, res["average"])
    for i, name in enumerate(("boom", "arm", "bucket")):
        assert abs(j["rmse_mm"][i] - res["joints"][name]["rmse_mm"]) <= 1e-6, name
    # the scene: from the plant's joint angles (the same log time), 30 Hz of node time (at most 60 of wall)
    tf = r["tf_vs_plant"]
    assert tf["compared"] > 300 and tf["worst"] < 1e-9, tf
    n_scene = channels["excavator/bench/view/scene"]["messages"]
    seconds = j["last_t"] - j["first_t"]
    assert 20 * seconds <= n_scene <= 61 * seconds, (n_scene, seconds)
    # the stalled viewer: connected and subscribed, then read nothing; the other got everything (above)
    assert r["stalled"]["opened"] and r["stalled"]["subscribed"] >= len(expected) and r["stalled"]["paused"], r["stalled"]
    # a viewer that joins 8 s into the run: the state at once (the gateway's info is published once, when
    # its token appears: only the bridge's replay can give it to a late joiner), the ticks with the next batch
    first = r["late"]["firstMs"]
    for leaf in ("gateway/info", "gateway/status", "ecu/status", "gateway/loop", "view/scene", "view/tf"):
        assert f"excavator/bench/{leaf}" in first, (leaf, sorted(first))
        assert first[f"excavator/bench/{leaf}"] < 500, (leaf, first[f"excavator/bench/{leaf}"])
    assert first["excavator/bench/gateway/joints"] < 1000, first
    assert "Traceback" not in bridge_log, bridge_log[-3000:]


# ---------------------------------------------------------------------------- the panel, in a browser
def _launch(p):
    return p.chromium.launch(executable_path=_chromium(), args=CHROMIUM_FLAGS, headless=True)


def _model_text(page, name: str) -> str:
    return page.evaluate("(n) => Bokeh.documents[0].get_model_by_name(n).text", name)


def _points(page) -> int:
    return page.evaluate("() => Bokeh.documents[0].get_model_by_name('joints').data.t.length")


def _click(page, label: str) -> float:
    """Click a button as a user does; the click's time as the page saw it (wall clock, s)."""
    before = page.evaluate("() => window.__clicks.length")
    # generous: on a loaded host a page that redraws 20 times a second answers Playwright slowly
    page.get_by_role("button", name=label, exact=True).click(timeout=180_000)
    page.wait_for_function(f"() => window.__clicks.length > {before}", timeout=180_000)
    return page.evaluate("() => window.__clicks[window.__clicks.length - 1]") / 1000.0


def _wait_text(page, name: str, text: str, timeout: float = 120.0) -> str:
    end = time.monotonic() + timeout
    while True:
        t = _model_text(page, name)
        if text in t:
            return t
        if time.monotonic() > end:
            raise AssertionError(f"{name}: {text!r} not shown within {timeout} s: {t!r}")
        time.sleep(0.1)


@pytest.mark.slow
def test_the_panel_in_headless_chromium_starts_and_estops_the_machine(tmp_path):
    _chromium()
    from playwright.sync_api import sync_playwright
    shot = Path(os.environ.get("EXHIL_PANEL_SCREENSHOT", tmp_path / "panel.png"))
    with Rig(tmp_path) as rig:
        rig.start_nodes()
        url = rig.start_panel()
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                foreign = []
                page.on("request", lambda req: foreign.append(req.url) if not req.url.startswith(url[:-1]) else None)
                page.add_init_script("window.__clicks = []; document.addEventListener('click', "
                                     "() => window.__clicks.push(Date.now()), true);")
                page.goto(url, timeout=120_000)
                page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0 && "
                                       "Bokeh.documents[0].get_model_by_name('joints') !== null", timeout=120_000)
                notice = _model_text(page, "notice")
                assert "not a safety function" in notice
                # the plots fill: the page's data source grows, bounded by its window
                n0 = _points(page)
                time.sleep(1.0)
                assert _points(page) > n0 or n0 >= 1000, (n0, _points(page))
                # an operator's start: a gateway that latched a fault before anyone pressed anything (a
                # host stalled longer than the relaxed timeouts) is reset first, from the panel
                for _ in range(3):
                    if "FAULT" not in _model_text(page, "state-gateway"):
                        break
                    print("panel: gateway in FAULT before the test:", _model_text(page, "state-fault"))
                    _click(page, "RESET")
                    time.sleep(1.0)
                _wait_text(page, "state-gateway", "STANDBY")
                # AUTO, then START: the boom moves
                t_auto = _click(page, "AUTO")
                _wait_text(page, "reply", "auto: accepted")
                assert all(not en for _, _, en in rig.listener.since(t_auto + 0.2)), "valves driven before START"
                t_start = _click(page, "START")
                _wait_text(page, "reply", "start: accepted")
                moving = [f for f in rig.listener.since(t_start) if f[2] and any(c != 0.0 for c in f[1])]
                assert moving, "no valve command left neutral after START"
                assert moving[0][0] - t_start <= 0.5, f"valves driven {moving[0][0] - t_start:.3f} s after START"
                time.sleep(2.0)
                _wait_text(page, "state-gateway", "driven")
                page.screenshot(path=str(shot), timeout=120_000)
                # E-STOP: every valve command at neutral within 100 ms of the click, and from then on
                t_stop = _click(page, "E-STOP")
                _wait_text(page, "reply", "estop: accepted")
                time.sleep(0.5)
                after = rig.listener.since(t_stop)
                neutral_at = next(f[0] for f in after if not f[2] and f[1] == (0.0, 0.0, 0.0))
                with rig.listener.lock:
                    ecu_at = next((t for t, v in rig.listener.ecu if t >= t_stop and v.get("ecu.estop")), None)
                assert neutral_at - t_stop <= 0.100, (
                    f"neutral {1000 * (neutral_at - t_stop):.0f} ms after E-STOP (the ECU's status said E-stop "
                    f"{'never' if ecu_at is None else f'{1000 * (ecu_at - t_stop):.0f} ms'} after it); the panel's "
                    f"log: {rig.log('panel')[-600:]}")
                assert all(not en and cmd == (0.0, 0.0, 0.0) for t, cmd, en in after if t >= neutral_at), "valves moved after E-STOP"
                print(f"panel: START -> valves driven {1000 * (moving[0][0] - t_start):.0f} ms, "
                      f"E-STOP -> neutral {1000 * (neutral_at - t_stop):.0f} ms")
                _wait_text(page, "state-ecu", "ACTIVE")            # E-stop ACTIVE
                # RESET clears it
                _click(page, "RESET")
                _wait_text(page, "reply", "reset: accepted")
                text = _wait_text(page, "state-ecu", "E-stop off")
                assert "ESTOP" not in text
                assert foreign == [], f"the page fetched from elsewhere: {foreign[:5]}"
            finally:
                browser.close()
        panel_log = rig.log("panel")
    assert shot.stat().st_size > 20_000
    assert "Traceback" not in panel_log, panel_log[-3000:]


# ---------------------------------------------------------------------------- bad input
class _Stop(Exception):
    pass


def _exhil(*args, timeout=120):
    return subprocess.run(exhil_cmd(*args), capture_output=True, text=True, env=_env(), cwd=REPO, timeout=timeout)


def _one_line_exit_2(r, text: str):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and text in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_the_panel_server_holds_no_senders_shared_memory(tmp_path):
    """Issue 22's memory: the panel's server grew by 18 MB steps (RssShmem): its Zenoh session mapped
    the 16 MB shared-memory pool of every session that sent it data (Zenoh's default for messages over
    3 KB: a batch of a publisher that woke late) and kept each page it read resident. It receives over its socket
    (config.py, shared_memory): after 40 s of the machine's rows through a page's document, it maps no
    Zenoh segment and holds under 2 MB of shared memory. (Without that: 18.1 MB, four segments.)"""
    from bokeh.client import pull_session

    from exhil.live.soak import rss_bytes

    def window(url):
        session = pull_session(url=url)                  # a page's document, as Bokeh's own client gets it
        try:
            t = session.document.get_model_by_name("joints").data["t"]
            return (float(t[-1]) if len(t) else None), len(t)
        finally:
            session.close()
    with Rig(tmp_path) as rig:
        rig.start_nodes()
        url = rig.start_panel()
        pid = rig.pid("panel")
        end = time.monotonic() + 120
        while (first := window(url))[0] is None:
            assert time.monotonic() < end, "the panel's window stayed empty for 120 s"
            time.sleep(1.0)
        time.sleep(40)
        last = window(url)
        assert last[0] - first[0] > 20, f"the machine's rows did not reach the panel: {first} -> {last}"
        mapped = [line.split()[-1] for line in Path(f"/proc/{pid}/maps").read_text().splitlines()
                  if line.rstrip().endswith(".zenoh")]
        shmem = rss_bytes(pid, "RssShmem")
        print(f"panel: window {first} -> {last}, RSS {rss_bytes(pid) / 1e6:.1f} MB, of it shared memory "
              f"{shmem / 1e6:.1f} MB, Zenoh segments mapped: {len(mapped)}")
        assert not mapped and shmem < 2e6, f"the panel maps Zenoh's shared memory: {shmem / 1e6:.1f} MB, {mapped}"


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    rv = ["--zenoh-rendezvous", f"tcp/127.0.0.1:{free_tcp_port()}"]
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = str(busy.getsockname()[1])
        _one_line_exit_2(_exhil("foxglove", "--port", port, *rv, "--wait", "1"), "in use")
        _one_line_exit_2(_exhil("panel", "--port", port, "--view-only", *rv, "--wait", "1"), "in use")
    # no such machine on the network
    _one_line_exit_2(_exhil("foxglove", "--port", "0", *rv, "--wait", "1", "--machine", "nobody"), "no machine 'nobody'")
    _one_line_exit_2(_exhil("panel", "--port", str(free_tcp_port()), "--view-only", *rv, "--wait", "1"), "no machine 'bench'")
    # no credentials for the request path
    _one_line_exit_2(_exhil("panel", *rv, "--wait", "1"), "operator identity")
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    _one_line_exit_2(_exhil("panel", "--zenoh-config", str(bare), "--wait", "1"), "gives none")
    _one_line_exit_2(_exhil("panel", "--zenoh-config", str(tmp_path / "none.json5")), "no Zenoh configuration")
    _one_line_exit_2(_exhil("foxglove", "--write-layout", "/nonexistent-dir/l.json"), "/nonexistent-dir")
    _one_line_exit_2(_exhil("foxglove", "--port", "70000"), "not a port number")


def test_wrong_credentials_and_a_machine_profile_are_refused(tmp_path):
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    from exhil.telemetry.publish.publisher import Telemetry
    with Rig(tmp_path) as rig:
        rig.start_router()
        # wrong password: no session, one line
        r = _exhil("panel", "--zenoh-config", rig.client_config("operator", "wrong"), "--wait", "1")
        _one_line_exit_2(r, "cannot open a Zenoh session")
        # a machine profile (foreign-j1939: no [live] panel = true) refuses the panel, even view-only
        stop = threading.Event()

        def slow(*a):
            time.sleep(0.001)                       # about real time, until the panel has asked
            if stop.is_set():
                raise _Stop

        def runner(tel):
            cfg = RunConfig(profile="foreign-j1939")
            try:
                run_embedded_lockstep(cfg, resolve_profile(cfg), telemetry=tel, max_time=60.0, on_tick=slow)
            except _Stop:
                pass
        with Telemetry("bench", ZenohSettings(config_file=rig.client_config("machine"))) as tel:
            th = threading.Thread(target=runner, args=(tel,))
            th.start()
            try:
                r = _exhil("panel", "--zenoh-config", rig.client_config("operator"), "--wait", "60",
                           "--port", str(free_tcp_port()))
            finally:
                stop.set()
                th.join(60)
        _one_line_exit_2(r, "does not allow the panel")
        assert "foreign-j1939" in r.stderr
