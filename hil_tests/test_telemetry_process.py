"""Telemetry and frame logs out of the loop's process (issue 10, item 2).

- the loop's process runs no other Python thread and never imports Zenoh, with telemetry and a frame
  log on (a run in a process of its own);
- the row layout covers every column of the schema (stored, or computed exactly by the publisher);
  a note longer than one record comes back whole;
- the publisher and the frame-log writer die with their parent (SIGKILL: nothing is left running);
- lockstep: a publisher (or a frame-log writer) that stops for a while costs no row (no frame): the
  loop waits for it; real time: the loop never waits, and what found the ring full is counted;
- the ECU's operator requests through the mailbox: carried out in the ECU's tick, and a request the
  ECU did not take within 2 s is refused ("ECU not running") and never carried out later.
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
import numpy as np
import pytest

pytest.importorskip("zenoh")

from exhil.judging.framelog import FrameLog, read_log  # noqa: E402
from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep, run_embedded_realtime  # noqa: E402
from exhil.telemetry import schema  # noqa: E402
from exhil.telemetry.publish import sinks  # noqa: E402
from exhil.telemetry.config import ZenohSettings, free_tcp_port  # noqa: E402
from exhil.telemetry.publish.publisher import Telemetry  # noqa: E402
from exhil.telemetry.ring import Ring  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def settings() -> ZenohSettings:
    return ZenohSettings(rendezvous=f"tcp/127.0.0.1:{free_tcp_port()}")


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _gone(pid: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:                                      # a zombie of ours counts as gone
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return True
        except ChildProcessError:
            pass
        time.sleep(0.05)
    return False


def _resume_later(pid: int, after: float) -> subprocess.Popen:
    """SIGCONT `pid` in `after` s, from another process (the test's own is the loop's)."""
    return subprocess.Popen(["sh", "-c", f"sleep {after}; kill -CONT {pid}"])


# ---------------------------------------------------------------------------- the loop's process
THREADS = r"""
import json, sys, threading
from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
from exhil.telemetry.config import ZenohSettings
from exhil.telemetry.publish.publisher import Telemetry
seen = {"threads": set(), "zenoh": False, "ticks": 0}
def on_tick(t, plant, ecu, gw):
    seen["threads"].update(th.name for th in threading.enumerate())
    seen["zenoh"] = seen["zenoh"] or "zenoh" in sys.modules
    seen["ticks"] += 1
cfg = RunConfig(log=[sys.argv[2]])
with Telemetry("bench", ZenohSettings(rendezvous=sys.argv[1])) as tel:
    gw, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), telemetry=tel, on_tick=on_tick, max_time=1.0)
    counters = gw.telemetry.counters()
print(json.dumps({"threads": sorted(seen["threads"]), "zenoh": seen["zenoh"], "ticks": seen["ticks"],
                  "offered": counters["offered"]}))
"""


def test_the_loop_process_runs_no_other_thread_and_no_zenoh(tmp_path):
    log = tmp_path / "run.log"
    r = subprocess.run([PY, "-c", THREADS, f"tcp/127.0.0.1:{free_tcp_port()}", str(log)], capture_output=True,
                       text=True, env=_env(), cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["threads"] == ["MainThread"], out      # no publisher thread, no frame-log writer thread
    assert out["zenoh"] is False                       # the Zenoh session lives in the publisher process
    assert out["ticks"] == 1001 and out["offered"] == 1001
    frames, meta = read_log(log)
    assert len(frames) == meta["frames"] > 1001 and meta["lost"] == 0


def test_with_telemetry_and_a_frame_log_the_loop_retains_no_memory(tmp_path):
    """As hil_tests/test_loop_memory.py, with both on: their per-tick work keeps nothing (rows and
    frames go to shared memory) and makes no cyclic garbage."""
    import gc
    import tracemalloc
    warm, ticks = 2000, 10000
    marks = {}

    def on_tick(t, plant, ecu, gw):
        k = gw.stats.ticks
        if k == warm:
            marks["start"] = tracemalloc.get_traced_memory()[0]
        elif k == warm + ticks:
            marks["end"] = tracemalloc.get_traced_memory()[0]
            marks["cycles"] = gc.collect()
    cfg = RunConfig(log=[str(tmp_path / "m.log")])
    with Telemetry("bench", settings()) as tel:
        tracemalloc.start()
        try:
            gw, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg), telemetry=tel, on_tick=on_tick,
                                           max_time=(warm + ticks + 10) * 0.001)
        finally:
            tracemalloc.stop()
        c = gw.telemetry.counters()
    assert c["offered"] == gw.stats.ticks and c["offer_errors"] == 0
    grown = marks["end"] - marks["start"]
    assert grown < 8 * 1024, f"the loop retained {grown} bytes over {ticks} ticks"
    assert marks["cycles"] < 100, f"{marks['cycles']} objects in reference cycles after {ticks} ticks"


# ---------------------------------------------------------------------------- layout
def test_the_row_holds_every_column_or_what_computes_it_exactly():
    for stream, row, computed in ((schema.GATEWAY_JOINTS, sinks.GATEWAY_ROW, sinks.GATEWAY_DERIVED + sinks.STATE_COLUMNS),
                                  (schema.PLANT_STATE, sinks.PLANT_ROW, ())):
        stored = {name: (code, width) for name, code, width in row}
        for c in stream.columns:
            if c.name in computed:
                assert c.name not in stored, c.name
                continue
            code, width = stored[c.name]
            assert width == c.width, c.name
            # the row's type holds every value of the column's (f4 columns are stored as f8)
            assert np.can_cast(np.dtype(c.dtype), Ring([("x", code, 1)], 2).dtype["x"]), c.name
    # what the gateway's publisher computes: the error from the reference and the position it stores,
    # the compute time from the next row, the state from the notes
    assert {"reference", "position", "compute_prev"} <= {f[0] for f in sinks.GATEWAY_ROW}


def test_a_note_longer_than_a_record_comes_back_whole():
    ring = Ring(sinks.NOTE_FIELDS, 16)
    text = {"reason": "x" * 2500 + "\0end", "n": 1}
    sinks.write_note(ring, sinks.NOTE_STATUS, 7, 0.25, schema.encode_json(text))
    sinks.write_note(ring, sinks.NOTE_STATE, 8, 0.5, b"\x02\x01\x00\x00")   # trailing NULs are data, not padding
    assert ring.head == 3 + 1
    notes, partial = sinks.read_notes(ring)
    assert partial is None
    assert [(k, tick, t) for k, tick, t, _ in notes] == [(sinks.NOTE_STATUS, 7, 0.25), (sinks.NOTE_STATE, 8, 0.5)]
    assert schema.decode_json(notes[0][3]) == text and notes[1][3] == b"\x02\x01\x00\x00"
    # a note whose start was overwritten (the publisher fell a turn behind) is skipped, not misread
    for k in range(5):
        sinks.write_note(ring, sinks.NOTE_STATUS, 10 + k, 0.0, schema.encode_json({"k": k, "pad": "y" * 1500}))
    notes, partial = sinks.read_notes(ring)                  # 10 records written, 15 readable: none lost
    assert [schema.decode_json(p)["k"] for _, _, _, p in notes] == list(range(5)) and partial is None
    for k in range(9):
        sinks.write_note(ring, sinks.NOTE_STATUS, 20 + k, 0.0, schema.encode_json({"k": k, "pad": "y" * 1500}))
    notes, partial = sinks.read_notes(ring)                  # 18 records: the first 3 are gone
    assert ring.dropped == 3
    assert [schema.decode_json(p)["k"] for _, _, _, p in notes] == list(range(2, 9))


# ---------------------------------------------------------------------------- helper processes
PARENT = r"""
import sys, time
from exhil.judging.framelog import FrameLog
from exhil.telemetry.config import ZenohSettings
from exhil.telemetry.publish.publisher import Telemetry
tel = Telemetry("bench", ZenohSettings(rendezvous=sys.argv[1])).open()
log = FrameLog([sys.argv[2]])
print(tel._helper.proc.pid, log._helper.proc.pid, flush=True)
time.sleep(60)
"""


def test_the_helper_processes_die_with_their_parent(tmp_path):
    parent = subprocess.Popen([PY, "-c", PARENT, f"tcp/127.0.0.1:{free_tcp_port()}", str(tmp_path / "x.log")],
                              stdout=subprocess.PIPE, text=True, env=_env(), cwd=REPO)
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2 and all(not _gone(p, 0.2) for p in pids)
        parent.kill()                                     # SIGKILL: no clean-up of its own
        parent.wait()
        for pid in pids:
            assert _gone(pid, 10), f"helper {pid} outlived its parent"
    finally:
        parent.kill()


def test_a_helper_closes_with_its_owner():
    tel = Telemetry("bench", settings()).open()
    pid = tel._helper.proc.pid
    tel.close()
    assert _gone(pid, 10)


# ---------------------------------------------------------------------------- full rings
def test_lockstep_waits_for_a_stopped_publisher_and_loses_no_row():
    tel = Telemetry("bench", settings(), ring_capacity=256)
    stopped = {}

    def stop_publisher(t, plant, ecu, gw):
        if gw.tick == 300 and not stopped:
            pid = tel._helper.proc.pid
            os.kill(pid, signal.SIGSTOP)
            stopped["resume"] = _resume_later(pid, 0.5)
    with tel:
        gw, *_ = run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), telemetry=tel, max_time=2.0,
                                       on_tick=stop_publisher)
    stopped["resume"].wait()
    c = gw.telemetry.counters()
    assert c["waits"] >= 1                                # the ring filled: the loop waited, it did not overwrite
    assert c["dropped"] == 0 and c["offer_errors"] == 0
    assert c["offered"] == c["rows"] + c["unwatched"] == gw.stats.ticks == 2001


def test_real_time_never_waits_for_a_stopped_publisher(tmp_path):
    cfg = RunConfig(mode="realtime", timing_overrides={"sensor_timeout": 0.5, "valve_timeout": 0.5,
                                                       "heartbeat_timeout": 1.0, "max_counter_delta": 15,
                                                       "overrun_streak": 1_000_000})
    tel = Telemetry("bench", settings(), ring_capacity=256)
    with tel:
        pid = tel._helper.proc.pid
        started = {}

        def stop_publisher(t, plant, ecu, gw):
            if gw.tick == 100 and not started:
                os.kill(pid, signal.SIGSTOP)
                started["t"] = time.monotonic()
        try:
            gw, *_ = run_embedded_realtime(cfg, resolve_profile(cfg), telemetry=tel, max_time=1.5,
                                           on_tick=stop_publisher)
            ran = time.monotonic() - started["t"]
        finally:
            os.kill(pid, signal.SIGCONT)
    c = gw.telemetry.counters()
    assert ran < 3.0                                      # 1.4 s of ticks with the publisher stopped: no wait
    assert c["waits"] == 0 and c["offer_errors"] == 0
    assert c["offered"] == gw.stats.ticks
    assert c["dropped"] > 0                               # what did not fit is counted ...
    assert c["rows"] + c["unwatched"] + c["dropped"] == c["offered"]      # ... and everything else was taken


def _frames(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x100 + (k % 7), data=bytes([k & 0xFF, 0, 0, k >> 8]), is_extended_id=k % 5 == 0)
            for k in range(n)]


def test_a_lockstep_frame_log_waits_for_its_writer_and_loses_no_frame(tmp_path):
    path = tmp_path / "l.log"
    log = FrameLog([path], base=1000.0, lossless=True, capacity=16)
    os.kill(log._helper.proc.pid, signal.SIGSTOP)
    resume = _resume_later(log._helper.proc.pid, 0.3)
    frames = _frames(200)
    for k, msg in enumerate(frames):
        (log.rx if k % 2 else log.tx)(msg, k * 0.001)
    log.close(ticks=200)
    resume.wait()
    got, meta = read_log(path)
    assert log.waits >= 1 and log.lost == 0 and meta["lost"] == 0 and meta["frames"] == 200
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_rx) for m in got] == \
        [(m.arbitration_id, bytes(m.data), m.is_extended_id, bool(k % 2)) for k, m in enumerate(frames)]
    assert [round(m.timestamp - 1000.0, 6) for m in got] == [round(k * 0.001, 6) for k in range(200)]


def test_a_real_time_frame_log_never_waits_and_counts_what_it_could_not_keep(tmp_path):
    path = tmp_path / "r.log"
    log = FrameLog([path], base=1000.0, lossless=False, capacity=16)
    pid = log._helper.proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        for k, msg in enumerate(_frames(200)):
            log.tx(msg, k * 0.001)
        assert time.monotonic() - t0 < 0.5
    finally:
        os.kill(pid, signal.SIGCONT)
    log.close()
    got, meta = read_log(path)
    assert log.waits == 0 and log.lost == 200 - 15 == meta["lost"]
    assert len(got) == meta["frames"] == 15                # the first 15: the ring holds capacity - 1
    assert [m.data[0] for m in got] == list(range(15))


# ---------------------------------------------------------------------------- ECU requests
def test_an_ecu_request_is_carried_out_in_the_ecu_tick_or_refused_if_it_does_not_tick():
    from dbc.codec import BusContract
    from exhil_lib.profile import load_profile
    from exhil.running.run import ECU_READS, build_ecu, node_filters
    from exhil.telemetry.client import TelemetryClient

    s = settings()
    profile = load_profile(None)
    bus = can.Bus(interface="virtual", channel=f"ecu-req-{free_tcp_port()}",
                  can_filters=node_filters(BusContract.from_profile(profile), ECU_READS))
    ticking = threading.Event()
    stop = threading.Event()
    try:
        with Telemetry("bench", s, unauthenticated_loopback=True, status_period=0.1) as tel, \
                TelemetryClient("bench", s, retry_for=5) as client:
            ecu = build_ecu(bus, profile, autostart=False, telemetry=tel)

            def tick():              # the ECU's loop (a thread of the test: the test is not a loop)
                t = 0.0
                while not stop.is_set():
                    if ticking.is_set():
                        ecu.step(t)
                        t += 0.01
                    time.sleep(0.01)
            th = threading.Thread(target=tick)
            th.start()
            try:
                ticking.set()
                end = time.monotonic() + 10
                while "ecu" not in client.alive and time.monotonic() < end:
                    client.get(timeout=0.1)
                replies = client.query("ecu", "request", params="action=estop", timeout=3.0)
                assert replies and replies[0]["accepted"] is True and replies[0]["mode"] == "ESTOP", replies
                assert ecu.mode == "ESTOP"
                # the same rules as a bench request frame: too soon after the E-stop, then latched
                replies = client.query("ecu", "request", params="action=auto", timeout=3.0)
                assert replies and replies[0]["accepted"] is False and replies[0]["result"] == "REFUSED_TOO_SOON", replies
                time.sleep(0.15)
                replies = client.query("ecu", "request", params="action=auto", timeout=3.0)
                assert replies and replies[0]["accepted"] is False and replies[0]["mode"] == "ESTOP", replies
                assert replies[0]["result"] == "REFUSED_ESTOP_LATCHED", replies
                assert client.request("start")["result"] == "REFUSED_TOO_SOON"       # the client's API: the same
                # echoed on the bus as any request, with client 0 (not a bus tool's)
                assert ecu.last_request[2:] == (0, "REFUSED_TOO_SOON")
                # the ECU stops ticking: a request is refused after 2 s, and not carried out when it resumes
                ticking.clear()
                time.sleep(0.1)
                t0 = time.monotonic()
                replies = client.query("ecu", "request", params="action=reset", timeout=5.0)
                assert 1.5 < time.monotonic() - t0 < 4.5
                # (an error reply: the client hands it over as {"error": the reply})
                assert replies and replies[0]["error"] == {"accepted": False, "action": "reset",
                                                           "error": "ECU not running"}, replies
                ticking.set()
                time.sleep(0.3)
                assert ecu.mode == "ESTOP" and ecu.reset_seq == 0       # the withdrawn RESET never happened
                time.sleep(0.15)
                replies = client.query("ecu", "request", params="action=reset", timeout=3.0)
                assert replies and replies[0]["accepted"] is True and replies[0]["mode"] == "OFF", replies
                assert ecu.reset_seq == 1
            finally:
                stop.set()
                th.join(10)
            c = ecu.telemetry.counters()
        assert c["offer_errors"] == 0
    finally:
        bus.shutdown()
