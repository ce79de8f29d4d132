"""What telemetry costs the 1 kHz loop. `python -m exhil.benchmarks.telemetry [--json out.json]`

The loop's process only writes rows into shared memory (sinks.py); the publisher is another process.
So what the loop pays is the tick's own call (`GatewaySink.offer`), and whatever the publisher and
the subscribers take from a shared machine's CPUs.

1. offer_us: `GatewaySink.offer` alone, timed over many calls on a real gateway after a run, with its
   real arrays (a hot loop: the best case): median, p99.
2. realtime: the criterion. The gateway in real time (embedded layout: plant, ECU and gateway at each
   deadline in one thread), one S1 cycle per subscriber kind, its telemetry switched on and off every
   200 ticks (`gw.telemetry = None`: the code path of a run without telemetry). Each "on" block's median
   tick compute is compared with the "off" blocks either side of it (blocks 200 ms apart share the
   machine's load, which separate runs a minute apart do not): the median of those differences. Kinds:
      reader     a subscriber process that reads and decodes everything (every batch built and sent);
      stalled    a subscriber process that never reads (a Zenoh FIFO of 1, never drained), whose link is
                 flooded before the run (its socket buffers full: every put is dropped).
      viewers    (--viewers) the live views connected: `exhil foxglove` with the npm Foxglove client and
                 `exhil panel` with a headless Chromium on its page (exhil/live); what they add is
                 their difference less the reader's (target: 3 us at most).
   Must be: reader <= 3 us; stalled: no more than reader (nothing measurable of its own). Also the same
   on the tick's CPU time (thread_time: what the tick executed, without the time the OS gave others),
   on the time from the tick's deadline to its valve frame (LoopStats.to_valves: the actuation, which
   telemetry follows), offer() timed in place, and the publisher's CPU time per gateway tick.
3. lockstep: the same interleaved A/B in lockstep (the loop never sleeps), and pairs of separate runs.
4. jitter_us (`--jitter`): separate real-time runs of each kind and without telemetry: p50 / p99 of
   |period - T| per run, medians of the runs, and the ratio stalled / reader of the p99s.

The machine is shared and noisy: read the medians and the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from exhil.running import launch
from exhil.telemetry.config import free_tcp_port

STALLED_SUBSCRIBER = r"""
import sys, time, zenoh
from exhil.telemetry.config import ZenohSettings, open_session
s = open_session(ZenohSettings(rendezvous=sys.argv[1]))
sub = s.declare_subscriber("excavator/**", zenoh.handlers.FifoChannel(1))   # never read
print("stalled subscriber ready", flush=True)
try:
    time.sleep(float(sys.argv[2]))
finally:
    s.close()
"""


READER = r"""
import sys, time
from exhil.telemetry.client import TelemetryClient
from exhil.telemetry.config import ZenohSettings
with TelemetryClient(sys.argv[1], ZenohSettings(rendezvous=sys.argv[2])) as c:
    print("reader ready", flush=True)
    end = time.monotonic() + float(sys.argv[3])
    while time.monotonic() < end:
        c.get(timeout=0.2)                       # decodes every batch, checks order and loss
"""

RELAXED = {"sensor_timeout": 0.5, "valve_timeout": 0.5, "heartbeat_timeout": 1.0, "max_counter_delta": 15,
           "overrun_streak": 1_000_000}        # a shared machine stalls for ms: no timing fault ends a run


def start_reader(machine: str, rendezvous: str, seconds: float = 3600) -> subprocess.Popen:
    """A subscriber process that reads and decodes everything (so the publisher builds every batch)."""
    proc = launch.python("-c", READER, machine, rendezvous, str(seconds), name="reader", session=False,
                         die_with_parent=False, stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()
    return proc


def start_stalled(rendezvous: str, seconds: float = 3600) -> subprocess.Popen:
    proc = launch.python("-c", STALLED_SUBSCRIBER, rendezvous, str(seconds), name="stalled subscriber",
                         session=False, die_with_parent=False, stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()
    return proc


class _Subscribed:
    """A Telemetry with a subscriber process of one kind (reader, stalled) on its own rendezvous."""

    def __init__(self, kind: str, machine: str):
        from exhil.telemetry.config import ZenohSettings
        from exhil.telemetry.publish.publisher import Telemetry
        rv = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.tel = Telemetry(machine, ZenohSettings(rendezvous=rv)).open()
        self.proc = start_reader(machine, rv) if kind == "reader" else start_stalled(rv)
        time.sleep(1.0)
        self.flood = None
        if kind == "stalled":      # its receive queue, then this side's socket buffer: 10 MB
            self.flood = self.tel.flood(f"excavator/{machine}/junk", 4000, 2500)

    def close(self) -> None:
        self.tel.close()
        self.proc.kill()
        self.proc.wait()


class _Viewers:
    """`exhil foxglove` with the npm Foxglove client subscribed to every channel, and `exhil panel` with a
    headless Chromium on its page: the live views (exhil/live), connected, each in its own processes.
    A short lockstep run first lets them find the machine and the page load before the measured run."""

    def __init__(self, machine: str):
        import shutil
        import tempfile
        from exhil.live.rig import REPO, exhil_cmd
        from exhil.telemetry.config import ZenohSettings
        from exhil.telemetry.publish.publisher import Telemetry
        self.dir = Path(tempfile.mkdtemp(prefix="exhil-bench-viewers-"))
        rv = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.tel = Telemetry(machine, ZenohSettings(rendezvous=rv)).open()
        self.procs: list[subprocess.Popen] = []
        self.flood = None
        zen = ["--zenoh-rendezvous", rv, "--machine", machine, "--wait", "600"]
        fx_port, panel_port = free_tcp_port(), free_tcp_port()

        def start(cmd, name, cwd=REPO):
            log = open(self.dir / f"{name}.log", "w")
            self.procs.append(launch.spawn(cmd, name=name, session=False, die_with_parent=False, stdout=log,
                                           stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd))
            log.close()
        start(exhil_cmd("foxglove", "--port", str(fx_port), *zen), "foxglove")
        start(exhil_cmd("panel", "--port", str(panel_port), "--view-only", *zen), "panel")
        self._wait_log("foxglove", " on ws://")
        node, js = shutil.which("node"), REPO / "hil_tests" / "js"
        if node is None or not (js / "node_modules").is_dir():
            raise RuntimeError("the viewers' benchmark needs Node and hil_tests/js's packages (hil_tests/run installs them)")
        start([node, str(js / "foxglove_client.mjs"), "--url", f"ws://127.0.0.1:{fx_port}", "--out",
               str(self.dir / "client.json"), "--timeout", "100000"], "node-client", cwd=js)
        from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
        cfg = RunConfig()
        run_embedded_lockstep(cfg, resolve_profile(cfg), telemetry=self.tel, max_time=3.0,
                              on_tick=lambda *a: time.sleep(0.0005))     # the machine appears to them
        self._wait_log("panel", "on http://")
        from playwright.sync_api import sync_playwright
        from exhil.live.soak import CHROMIUM, CHROMIUM_FLAGS
        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
        self.page = self.browser.new_page(viewport={"width": 1400, "height": 1000})
        self.page.goto(f"http://127.0.0.1:{panel_port}/", timeout=180_000)
        self.page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0", timeout=180_000)

    def _wait_log(self, name: str, text: str, timeout: float = 180.0) -> None:
        end = time.monotonic() + timeout
        while text not in (self.dir / f"{name}.log").read_text():
            if time.monotonic() > end:
                raise RuntimeError(f"{name} not up: {(self.dir / f'{name}.log').read_text()[-1000:]}")
            time.sleep(0.2)

    def close(self) -> None:
        try:
            self.browser.close()
            self._pw.stop()
        except Exception:  # noqa: BLE001
            pass
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        self.tel.close()


def measure_offer(calls: int = 20000, *, max_time: float = 1.0) -> dict:
    """The cost of `GatewaySink.offer` alone, on a real gateway (median, p99 in us)."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    from exhil.telemetry.config import ZenohSettings
    from exhil.telemetry.publish.publisher import Telemetry
    cfg = RunConfig()
    profile = resolve_profile(cfg)
    with Telemetry("bench-offer", ZenohSettings(rendezvous=f"tcp/127.0.0.1:{free_tcp_port()}"),
                   ring_capacity=1 << 15) as tel:
        gw, *_ = run_embedded_lockstep(cfg, profile, telemetry=tel, max_time=max_time)
        sink = gw.telemetry
        sink._blocking = False                  # not a run: nobody needs every row
        ref = gw.table.position[100].copy()
        vel = gw.table.velocity[100].tolist()       # what the drive hands over: a list of 3 floats
        cmd = np.array(gw.command.command, dtype=float)
        clock = time.perf_counter
        times = np.empty(calls)
        offer = sink.offer
        for k in range(calls):
            t0 = clock()
            offer(gw, 0.1, t0, 0.0, ref, vel, cmd, True)
            times[k] = clock() - t0
        empty = np.empty(calls)                 # the empty timing, to subtract the timer itself
        for k in range(calls):
            t0 = clock()
            empty[k] = clock() - t0
    net = float(np.median(times) - np.median(empty))
    return {"median_us": float(np.median(times) * 1e6), "p99_us": float(np.percentile(times, 99) * 1e6),
            "timer_us": float(np.median(empty) * 1e6), "net_median_us": net * 1e6, "calls": calls}


def _interleaved(cfg, profile, tel, runner, block: int, max_time: float | None) -> dict:
    """One run; the gateway's telemetry on in odd blocks of `block` ticks, off in even ones."""
    from gateway.node import GatewayNode
    state = {"sink": None, "cpu0": None}
    cpu: list[float] = []
    step = GatewayNode.step
    tt = time.thread_time

    def step_cpu(self, t):
        c0 = tt()
        step(self, t)
        cpu.append(tt() - c0)

    def toggle(t, plant, ecu, gw):
        if state["sink"] is None:
            state["sink"] = gw.telemetry
            state["cpu0"] = tel.publisher_cpu()
        if gw.tick % block == 0:
            gw.telemetry = state["sink"] if (gw.tick // block) % 2 == 1 else None
    GatewayNode.step = step_cpu
    try:
        gw, clock, *_ = runner(cfg, profile, telemetry=tel, on_tick=toggle, max_time=max_time)
        cpu1 = tel.publisher_cpu()
    finally:
        GatewayNode.step = step
    out = {}
    st = gw.stats
    for name, series in (("compute", st.compute[: st.n] * 1e6), ("cpu", np.array(cpu) * 1e6),
                         ("to_valves", st.to_valves[: st.n] * 1e6)):
        nb = len(series) // block
        # tick k ran with telemetry if block (k - 1) // block was on (the toggle acts after tick k - 1)
        med = [float(np.median(series[b * block + 1:(b + 1) * block])) for b in range(nb)]
        diffs = [med[b] - 0.5 * (med[b - 1] + med[b + 1]) for b in range(1, nb - 1, 2)]
        out[name] = {"on_median_us": float(np.median(med[1::2])), "off_median_us": float(np.median(med[0::2])),
                     "difference_us": float(np.median(diffs)) if diffs else float("nan"),
                     "spread_us": [float(np.percentile(diffs, 10)), float(np.percentile(diffs, 90))] if diffs else None,
                     "blocks": nb}
    on_ticks = sum(1 for k in range(gw.stats.ticks) if ((k - 1) // block) % 2 == 1)
    if state["cpu0"] is not None:
        out["publisher_cpu_per_on_tick_us"] = (cpu1[0] - state["cpu0"][0]) / max(on_ticks, 1) * 1e6
    out["ticks"] = int(gw.stats.ticks)
    out["dropped"] = int(state["sink"].counters()["dropped"]) if state["sink"] is not None else None
    return out


def _offer_in_place(cfg, profile, tel, runner, max_time: float) -> dict:
    """offer() timed where it runs (a wrapper around the real call: its own ~1 us is included)."""
    from exhil.telemetry.publish.sinks import GatewaySink
    offer = GatewaySink.offer
    pc = time.perf_counter
    samples: list[float] = []

    def timed(self, *a):
        t0 = pc()
        offer(self, *a)
        samples.append(pc() - t0)
    GatewaySink.offer = timed
    try:
        runner(cfg, profile, telemetry=tel, max_time=max_time)
    finally:
        GatewaySink.offer = offer
    d = np.array(samples) * 1e6
    return {"p50": float(np.median(d)), "p90": float(np.percentile(d, 90))}


def measure_realtime(kinds=("reader", "stalled"), block: int = 200, max_time: float | None = None) -> dict:
    """The criterion (see the module docstring): real time, telemetry on and off every `block` ticks."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep, run_embedded_realtime
    cfg = RunConfig(mode="realtime", timing_overrides=RELAXED)
    profile = resolve_profile(cfg)
    run_embedded_lockstep(RunConfig(), resolve_profile(RunConfig()), max_time=0.5)     # warm-up (numba cache)
    out = {}
    for kind in kinds:
        sub = _Viewers(f"bench-rt-{kind}") if kind == "viewers" else _Subscribed(kind, f"bench-rt-{kind}")
        try:
            r = _interleaved(cfg, profile, sub.tel, run_embedded_realtime, block, max_time)
            r["offer_in_place_us"] = _offer_in_place(cfg, profile, sub.tel, run_embedded_realtime, 3.0)
            if sub.flood:
                r["flood"] = sub.flood
        finally:
            sub.close()
        out[kind] = r
    return out


def measure_lockstep(block: int = 200, pairs: int = 4, max_time: float = 4.0) -> dict:
    """Lockstep: the interleaved A/B over one S1 cycle (a reader subscribed), and pairs of separate
    runs without / with telemetry (order alternating): the median of the pair differences."""
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_lockstep
    cfg = RunConfig()
    profile = resolve_profile(cfg)
    run_embedded_lockstep(cfg, profile, max_time=0.5)
    sub = _Subscribed("reader", "bench-lockstep")
    try:
        r = _interleaved(cfg, profile, sub.tel, run_embedded_lockstep, block, None)
        r["offer_in_place_us"] = _offer_in_place(cfg, profile, sub.tel, run_embedded_lockstep, 3.0)
        diffs, med = [], {"with": [], "without": []}
        for k in range(pairs):
            pair = {}
            for what in ("without", "with") if k % 2 == 0 else ("with", "without"):
                gw, *_ = run_embedded_lockstep(cfg, profile, telemetry=sub.tel if what == "with" else None,
                                               max_time=max_time)
                pair[what] = float(np.median(gw.stats.compute[: gw.stats.n]) * 1e6)
                med[what].append(pair[what])
            diffs.append(pair["with"] - pair["without"])
        r["pairs"] = {"difference_us": float(np.median(diffs)), "pair_differences_us": diffs, "runs": med,
                      "max_time_s": max_time}
    finally:
        sub.close()
    return r


def measure_jitter(runs: int = 3, include_off: bool = True, layout: str = "embedded") -> dict:
    """p50/p99 period jitter of the gateway in real time, separate runs of each kind, interleaved:
      reader     telemetry on, a subscriber process reading and decoding everything;
      stalled    telemetry on, a subscriber process that never reads, its link flooded first;
      off        no telemetry.
    layout "multi": the plant and the ECU in their own processes on udp_multicast (as `exhil run --bus
    udp_multicast:...`), the gateway in this one; only the gateway publishes."""
    import random
    from exhil.running.run import RunConfig, resolve_profile, run_embedded_realtime, run_multiprocess
    if layout == "multi":
        bus = f"udp_multicast:239.74.{random.randint(160, 250)}.{random.randint(1, 250)}"
        cfg = RunConfig(mode="realtime", bus=bus, processes="multi", timing_overrides=RELAXED)
    else:
        cfg = RunConfig(mode="realtime", timing_overrides=RELAXED)
    profile = resolve_profile(cfg)

    def one_run(tel):
        if layout == "multi":
            if tel is not None:
                tel.child_args = lambda: []             # the children without telemetry
            gw, clock, wall, _ = run_multiprocess(cfg, profile, telemetry=tel)
        else:
            gw, clock, wall, _ = run_embedded_realtime(cfg, profile, telemetry=tel)
        return gw, clock
    kinds = ["reader", "stalled"] + (["off"] if include_off else [])
    res: dict = {k: [] for k in kinds}
    subs = {}
    try:
        for kind in ("reader", "stalled"):
            subs[kind] = _Subscribed(kind, f"bench-{kind}")
        for r in range(runs):
            order = kinds if r % 2 == 0 else list(reversed(kinds))
            for kind in order:
                tel = subs[kind].tel if kind in subs else None
                gw, clock = one_run(tel)
                loop = gw.loop_summary(clock)
                j = loop["jitter_us"]
                row = {"p50": j["p50"], "p99": j["p99"], "p999": j["p999"], "overruns": loop["overruns"],
                       "ticks": loop["ticks"], "compute_p50": loop["compute_us"]["p50"]}
                if tel is not None:
                    c = gw.telemetry.counters()
                    row.update({"ring_dropped": c["dropped"], "put_errors": c["put_errors"],
                                "unwatched_rows": c["unwatched"]})
                res[kind].append(row)
                print(f"    {kind:<10} run {r + 1}: jitter p50 {j['p50']:.0f} us, p99 {j['p99']:.0f} us, "
                      f"overruns {loop['overruns']}, tick compute p50 {row['compute_p50']:.1f} us", flush=True)
    finally:
        for s in subs.values():
            s.close()
    summary = {k: {"p99_median_us": float(np.median([x["p99"] for x in v])),
                   "p50_median_us": float(np.median([x["p50"] for x in v])),
                   "compute_p50_median_us": float(np.median([x["compute_p50"] for x in v]))} for k, v in res.items()}
    ratio = summary["stalled"]["p99_median_us"] / summary["reader"]["p99_median_us"]
    return {"layout": layout, "runs": res, "summary": summary, "stalled_over_reader_p99": ratio}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m exhil.benchmarks.telemetry", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--block", type=int, default=200, help="ticks per on / off block (default 200)")
    p.add_argument("--rt-time", type=float, default=None,
                   help="real-time A/B: simulated s per kind (default: the whole S1 cycle, 22 s)")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep part")
    p.add_argument("--pairs", type=int, default=4, help="lockstep: pairs of separate runs (default 4)")
    p.add_argument("--jitter", action="store_true", help="also the separate real-time runs (about 25 s each)")
    p.add_argument("--runs", type=int, default=3, help="--jitter: runs of each kind (default 3)")
    p.add_argument("--layout", choices=["embedded", "multi"], default="embedded", help="--jitter: the layout")
    p.add_argument("--viewers", action="store_true",
                   help="also the live views connected (exhil foxglove with a Foxglove client, exhil panel with a "
                        "browser): their tick difference against the reader's is what they add")
    p.add_argument("--kinds", default=None, help="real-time kinds, comma-separated (default reader,stalled)")
    p.add_argument("--json")
    args = p.parse_args(argv)
    out = {"cpus": os.cpu_count(), "load_before": os.getloadavg()}
    print("offer() alone, hot loop ...", flush=True)
    out["offer"] = o = measure_offer()
    print(f"  median {o['median_us']:.2f} us (timer {o['timer_us']:.2f} us: net {o['net_median_us']:.2f} us), "
          f"p99 {o['p99_us']:.2f} us", flush=True)
    print(f"gateway tick, real time, telemetry on / off every {args.block} ticks of one S1 cycle, "
          f"a reader, then a stalled subscriber ...", flush=True)
    kinds = tuple(args.kinds.split(",")) if args.kinds else ("reader", "stalled")
    if args.viewers and "viewers" not in kinds:
        kinds = kinds + ("viewers",)
    out["realtime"] = rt = measure_realtime(kinds, block=args.block, max_time=args.rt_time)
    for kind, r in rt.items():
        if not isinstance(r, dict):
            continue
        c, u = r["compute"], r["cpu"]
        print(f"  {kind:<8} tick compute p50: on {c['on_median_us']:.1f} us, off {c['off_median_us']:.1f} us, "
              f"median of {c['blocks'] // 2} block differences {c['difference_us']:+.1f} us "
              f"(10-90 % {c['spread_us'][0]:+.1f} .. {c['spread_us'][1]:+.1f}); CPU time "
              f"{u['difference_us']:+.1f} us; deadline to valve frame {r['to_valves']['difference_us']:+.1f} us; "
              f"offer() in place p50 {r['offer_in_place_us']['p50']:.1f} us; "
              f"publisher CPU {r.get('publisher_cpu_per_on_tick_us', float('nan')):.1f} us per tick; "
              f"dropped {r['dropped']}", flush=True)
    if "viewers" in rt and "reader" in rt:
        extra = rt["viewers"]["compute"]["difference_us"] - rt["reader"]["compute"]["difference_us"]
        rt["viewers_over_reader_us"] = extra
        print(f"  the live views connected add {extra:+.1f} us to the tick compute p50 over a reader's (target <= 3 us)",
              flush=True)
    if not args.no_lockstep:
        print("gateway tick, lockstep, the same interleaved, and pairs of separate runs ...", flush=True)
        out["lockstep"] = ls = measure_lockstep(args.block, args.pairs)
        c = ls["compute"]
        print(f"  interleaved: on {c['on_median_us']:.1f} us, off {c['off_median_us']:.1f} us, median of "
              f"{c['blocks'] // 2} block differences {c['difference_us']:+.1f} us; CPU time "
              f"{ls['cpu']['difference_us']:+.1f} us; offer() in place p50 {ls['offer_in_place_us']['p50']:.1f} us; "
              f"pairs of runs: {ls['pairs']['difference_us']:+.1f} us "
              f"({', '.join(f'{d:+.1f}' for d in ls['pairs']['pair_differences_us'])})", flush=True)
    if args.jitter:
        print(f"real time ({args.layout}), {args.runs} separate runs each: a reader / a stalled subscriber / "
              f"no telemetry ...", flush=True)
        out["jitter"] = jt = measure_jitter(args.runs, layout=args.layout)
        for k, v in jt["summary"].items():
            print(f"  {k:<10} jitter p50 {v['p50_median_us']:.0f} us, p99 {v['p99_median_us']:.0f} us, tick compute "
                  f"p50 {v['compute_p50_median_us']:.1f} us (medians of runs)")
        print(f"  stalled / reader p99 = {jt['stalled_over_reader_p99']:.2f}", flush=True)
    out["load_after"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
