"""The panel's memory over a long run: `python -m exhil.live.soak [--minutes 10] [--json out.json]`
(a benchmark, not a test).

It starts a bench (exhil/live/rig.py: a router with the shipped access control, the plant, the ECU
and the gateway in real time on udp_multicast), `exhil panel` as the operator, and a headless
Chromium on the page; presses AUTO and START (and START again every minute, so the machine keeps
moving), and every `--every` s samples the page's JS heap (after a forced garbage collection, over
Chrome's DevTools protocol), the panel server's resident memory (with its heaps and the shared memory
it has touched apart), and the points in the page's data source. The criterion: from the first sample
after the warm-up to the last, each grows by less than 20 %. `--trace FILE`: the server also writes
what holds its memory every 30 s (tracemalloc against the first snapshot after a minute, malloc's
figures, threads, bytes not yet sent to the page): how the cause of issue 22's growth was found.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def rss_bytes(pid: int, field: str = "VmRSS") -> int:
    """A process's resident memory (VmRSS), or a part of it: RssAnon (its heaps), RssFile (its code and
    mapped files), RssShmem (shared memory it has touched, e.g. Zenoh's senders' pools)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return 0


def _stop_on_sigterm() -> None:
    """SIGTERM ends the soak as Ctrl-C does: the rig's processes are stopped on the way out."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, handler)


def main(argv=None) -> int:
    _stop_on_sigterm()
    p = argparse.ArgumentParser(prog="python -m exhil.live.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--every", type=float, default=30.0, help="s between samples (default 30)")
    p.add_argument("--warmup", type=float, default=60.0, help="s before the first sample that counts (default 60)")
    p.add_argument("--json")
    p.add_argument("--screenshot", metavar="PNG",
                   help="instead: the picture of docs/ (docs/panel.png): the nodes under SCHED_FIFO (chrt), AUTO "
                        "and START as bench requests, the page 8 s into the cycle")
    p.add_argument("--trace", metavar="FILE", help="the panel server writes its Python allocations (tracemalloc, "
                   "against the first after a minute), RSS, threads and unsent bytes to FILE every 30 s")
    args = p.parse_args(argv)
    if args.trace:
        import os
        os.environ["EXHIL_PANEL_MEMTRACE"] = str(Path(args.trace).resolve())
    if args.screenshot:
        return screenshot(Path(args.screenshot))
    from playwright.sync_api import sync_playwright

    from exhil.live.rig import Rig
    samples = []
    with tempfile.TemporaryDirectory(prefix="exhil-soak-") as tmp, Rig(Path(tmp)) as rig:
        rig.start_nodes()
        url = rig.start_panel()
        print(f"soak: panel on {url}, {args.minutes:g} min", flush=True)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url, timeout=180_000)
            page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0", timeout=180_000)
            cdp = page.context.new_cdp_session(page)

            def press(label):
                page.get_by_role("button", name=label, exact=True).click(timeout=180_000)
            press("AUTO")
            time.sleep(2)
            press("START")
            t0 = time.monotonic()
            last_start = t0
            end = t0 + args.minutes * 60
            next_sample = t0 + args.warmup
            while time.monotonic() < end:
                now = time.monotonic()
                if now - last_start >= 60:
                    press("START")
                    last_start = now
                if now >= next_sample:
                    # what the page keeps: the least of three readings, each after a forced collection
                    # (one reading can catch a redraw's garbage: +-20 % from one sample to the next)
                    heap = None
                    for _ in range(3):
                        cdp.send("HeapProfiler.collectGarbage")
                        used = cdp.send("Runtime.getHeapUsage")["usedSize"]
                        heap = used if heap is None else min(heap, used)
                        time.sleep(0.3)
                    points = page.evaluate("() => Bokeh.documents[0].get_model_by_name('joints').data.t.length")
                    pid = rig.pid("panel")
                    s = {"t_s": round(now - t0, 1), "js_heap_bytes": heap, "server_rss_bytes": rss_bytes(pid),
                         "server_rss_shmem_bytes": rss_bytes(pid, "RssShmem"),
                         "server_rss_anon_bytes": rss_bytes(pid, "RssAnon"), "points": points}
                    samples.append(s)
                    print(f"  {s['t_s']:7.1f} s: JS heap {heap / 1e6:7.2f} MB, panel server RSS "
                          f"{s['server_rss_bytes'] / 1e6:7.1f} MB (heaps {s['server_rss_anon_bytes'] / 1e6:.1f}, "
                          f"shared memory {s['server_rss_shmem_bytes'] / 1e6:.1f}), points {points}", flush=True)
                    next_sample += args.every
                time.sleep(0.5)
            browser.close()
    if len(samples) < 2:
        print("soak: too short for two samples", file=sys.stderr)
        return 1
    first, last = samples[0], samples[-1]
    growth = {k: (last[k] - first[k]) / first[k] for k in ("js_heap_bytes", "server_rss_bytes")}
    peak = {k: (max(s[k] for s in samples) - first[k]) / first[k] for k in ("js_heap_bytes", "server_rss_bytes")}
    ok = all(v < 0.20 for v in growth.values())
    print(f"soak: JS heap {100 * growth['js_heap_bytes']:+.1f} % (peak {100 * peak['js_heap_bytes']:+.1f} %), panel "
          f"server RSS {100 * growth['server_rss_bytes']:+.1f} % (peak {100 * peak['server_rss_bytes']:+.1f} %) from "
          f"{first['t_s']:.0f} s to {last['t_s']:.0f} s: {'holds (< 20 %)' if ok else 'GROWS'}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"minutes": args.minutes, "samples": samples, "growth": growth,
                                               "peak_growth": peak, "holds": ok}, indent=2) + "\n")
    return 0 if ok else 1


def screenshot(path: Path, seconds_into_cycle: float = 8.0, fifo: int = 20) -> int:
    """docs/panel.png: a real-time run whose nodes run SCHED_FIFO (as on a bench PC set up for it), so
    that a loaded computer does not show a starved loop; RESET, AUTO and START as bench requests on the
    bus (`exhil ecu ...`) once the page is up, and the page seconds_into_cycle s after it shows the
    gateway in the dig cycle (phase cycle; exit 1 if it never does, or no longer does at the picture)."""
    import subprocess

    from playwright.sync_api import sync_playwright

    from exhil.live.rig import Rig, _env, exhil_cmd
    with tempfile.TemporaryDirectory(prefix="exhil-shot-") as tmp, Rig(Path(tmp)) as rig:
        rig.start_nodes(fifo=fifo)
        url = rig.start_panel("--refresh", "5", timeout=600)      # the same picture, a lighter page
        # the browser ahead of the other jobs of a loaded computer (a page starved of CPU shows an old frame)
        wrapper = Path(tmp) / "chromium"
        wrapper.write_text(f"#!/bin/sh\nexec nice -n -10 {CHROMIUM} \"$@\"\n")
        wrapper.chmod(0o755)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(wrapper), args=CHROMIUM_FLAGS, headless=True)
            page = browser.new_page(viewport={"width": 1400, "height": 930})
            page.goto(url, timeout=300_000)
            page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0", timeout=300_000)
            for action in ("reset", "auto", "start"):
                r = subprocess.run(exhil_cmd("ecu", action, "--bus", rig.bus, "--timeout", "5"), env=_env(),
                                   capture_output=True, text=True, timeout=120)
                print(f"exhil ecu {action}: {(r.stdout + r.stderr).strip()}", flush=True)
                time.sleep(1.0)
            # the page, not the bus, says when the cycle runs: a loaded computer's page can lag seconds
            # behind the run, and a picture taken by the clock alone showed STANDBY
            gateway = "() => Bokeh.documents[0].get_model_by_name('state-gateway').text"
            try:
                page.wait_for_function(f"() => ({gateway})().includes('phase cycle')", timeout=180_000, polling=500)
            except Exception:  # noqa: BLE001 - playwright's TimeoutError
                print(f"soak: the page never showed the dig cycle ({page.evaluate(gateway)!r}): no picture",
                      file=sys.stderr)
                return 1
            time.sleep(seconds_into_cycle)
            page.screenshot(path=str(path), timeout=600_000)     # waits for a frame drawn now
            shown = page.evaluate(gateway)
            browser.close()
    if "phase cycle" not in shown:
        print(f"soak: the cycle ended before the picture ({shown!r}): {path} does not show a running cycle",
              file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
