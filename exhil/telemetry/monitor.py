"""`exhil monitor`: a live terminal view of one machine's telemetry, from any host of the Zenoh network.

Per joint: reference, measured position, error, feedback / feedforward / valve command, and the plant's
true position (bench); the loop's compute time and jitter; the gateway's state and phase; the ECU's
mode; faults and the latest events; what this subscriber received and lost. Redrawn with ANSI escapes
at --rate Hz; `--once` / `--frames N` print plain snapshots (scripts, tests, logs).
"""

from __future__ import annotations

import collections
import json
import shutil
import sys
import time

from exhil.telemetry import schema
from exhil.telemetry.config import settings_from_args
from exhil.telemetry.client import TelemetryClient

JOINTS = schema.JOINT_ORDER


class MonitorState:
    def __init__(self, machine: str):
        self.machine = machine
        self.joint = None           # last gateway/joints row (dict)
        self.plant = None           # last plant/state row
        self.loop = None
        self.status: dict[str, dict] = {}
        self.info: dict[str, dict] = {}
        self.events = collections.deque(maxlen=64)
        self.alive: set[str] = set()
        self.ended: set[str] = set()
        self.final: dict[str, dict] = {}    # a node's `end` event: what it says of the node's end
        self.samples = 0
        self.last_data = None

    def update(self, m) -> None:
        self.samples += 1
        if m.kind in ("alive", "gone"):
            (self.alive.add if m.kind == "alive" else self.alive.discard)(m.node)
            if m.kind == "alive":
                self.ended.discard(m.node)
            return
        self.last_data = time.monotonic()
        if m.kind == "batch":
            rows = m.data
            if not rows.n:
                return
            last = {name: (a[-1].tolist() if hasattr(a[-1], "tolist") else a[-1]) for name, a in rows.columns.items()}
            if m.node == "gateway":
                self.joint = last
            elif m.node == "plant":
                self.plant = last
        elif m.kind == "json":
            d = m.data
            if m.leaf == "loop":
                if not d.get("window_ticks") and self.loop:      # a last message with no new ticks
                    d = {**d, "compute_us": self.loop.get("compute_us"), "jitter_us": self.loop.get("jitter_us")}
                self.loop = d
            elif m.leaf == "status":
                self.status[m.node] = d
            elif m.leaf == "events":
                self.events.append(d)
                if d.get("kind") == "end":
                    self.ended.add(m.node)
                    self.final[m.node] = d

    def has_data(self) -> bool:
        return self.joint is not None

    def events_in_order(self) -> list[dict]:
        """The events by when they happened, not by when they arrived (the nodes publish in batches, each
        on its own schedule). Nodes of one process share the run's clock (t); nodes in their own
        processes in real time each count t from their own start, so there the wall time of the event
        is t plus the node's epoch."""
        run = (self.info.get("gateway") or {}).get("run") or {}
        shared_clock = run.get("mode") == "lockstep" or run.get("processes", "single") == "single"

        def when(e):
            t, epoch = e.get("t"), e.get("epoch_ns")
            if isinstance(t, (int, float)) and t == t:
                if shared_clock or not isinstance(epoch, (int, float)):
                    return (0, float(t), e.get("seq", 0))
                return (0, epoch * 1e-9 + float(t), e.get("seq", 0))
            return (1, float(e.get("wall") or 0.0), e.get("seq", 0))
        return sorted(self.events, key=when)


def _f(x, fmt="{:+9.3f}", scale=1.0, none="        -"):
    if x is None or (isinstance(x, float) and x != x):
        return none
    try:
        return fmt.format(x * scale)
    except (TypeError, ValueError):
        return none


def render(st: MonitorState, client: TelemetryClient | None, where: str, width: int = 120) -> str:
    L = []
    now = time.strftime("%H:%M:%S")
    L.append(f"exhil monitor — machine {st.machine}   ({where})   {now}")
    nodes = "  ".join(f"{n} {'up' if n in st.alive else ('ended' if n in st.ended else '--')}"
                      for n in schema.NODES)
    L.append(f"nodes: {nodes}")
    gs = st.status.get("gateway", {})
    es = st.status.get("ecu", {})
    j = st.joint
    info = st.info.get("gateway", {})
    run = info.get("run", {}) if info else {}
    cfg = info.get("config", {}) if info else {}
    if run or cfg:
        L.append(f"run: scenario {run.get('scenario', '?')}, controller {cfg.get('controller') or run.get('controller', '?')}, "
                 f"{run.get('mode', '?')}, bus {(cfg.get('bus') or {}).get('interface', '?')}:"
                 f"{(cfg.get('bus') or {}).get('channel', '?')}")
    ended = "gateway" in st.ended
    if j is not None:
        phase = schema.PHASES[j["phase"]] if j["phase"] < len(schema.PHASES) else j["phase"]
        dur = (cfg.get("cycle") or {}).get("duration_s")
        ct = f"cycle {j['cycle_time']:7.3f}" + (f" / {dur:.3f} s" if dur else " s")
        if ended:
            # its last row is from before it ended: as it ends the gateway sets the valves neutral
            cycle = gs.get("cycle") or {}
            how = ("cycle done" if cycle.get("done") else f"cycle aborted: {cycle['aborted']}" if cycle.get("aborted")
                   else "no whole cycle")
            L.append(f"gateway: ENDED    ({how}; last state {gs.get('state', '?')}, phase {phase}, tick {j['tick']}, "
                     f"t {j['t']:.3f} s)   valves neutral")
        else:
            L.append(f"gateway: {gs.get('state', '?'):<8} phase {phase:<8} tick {j['tick']:>8}  t {j['t']:9.3f} s  "
                     f"{ct}   valves {'DRIVEN' if j['drive'] else 'neutral'}")
    else:
        L.append(f"gateway: {'ENDED' if ended else gs.get('state', 'no data yet')}")
    ecu_mode = es.get("mode") or (schema.ECU_MODES.get(j["ecu_mode"]) if j else None) or "?"
    L.append(f"ECU: {ecu_mode:<7} enable {'on' if es.get('enable') else 'off'}   cycle request {es.get('cycle_seq', '?')}"
             f"   gateway heartbeat {'ok' if es.get('gateway_alive') else ('lost' if es else '?')}")
    fault = gs.get("fault") or {}
    latched = ((st.final.get("gateway") or {}).get("faults") or {}).get("latched") if ended else None
    if ended and latched and latched != "NONE" and not fault.get("code"):
        fault = {"code": -1, "name": latched, "joint": 0,
                 "reason": ((st.final.get("gateway") or {}).get("faults") or {}).get("reason", "")}
    if fault.get("code"):
        L.append(f"FAULT: {fault.get('name')} ({JOINTS[fault['joint'] - 1] if fault.get('joint') else 'machine'}): "
                 f"{fault.get('reason')}")
    else:
        L.append("fault: none")
    L.append("")
    L.append(f"{'joint':<8}{'ref mm':>11}{'pos mm':>11}{'err mm':>10}{'u_fb':>9}{'u_ff':>9}{'command':>9}{'true mm':>11}")
    for i, name in enumerate(JOINTS):
        if j is None:
            L.append(f"{name:<8}{'-':>11}")
            continue
        true = st.plant["position"][i] if st.plant else None
        L.append(f"{name:<8}{_f(j['reference'][i], '{:11.3f}', 1e3)}{_f(j['position'][i], '{:11.3f}', 1e3)}"
                 f"{_f(j['error'][i], '{:+10.3f}', 1e3)}{_f(j['feedback'][i], '{:+9.3f}')}"
                 f"{_f(j['feedforward'][i], '{:+9.3f}')}{_f(j['command'][i], '{:+9.3f}')}"
                 f"{_f(true, '{:11.3f}', 1e3, '          -')}")
    L.append("")
    lp = st.loop
    if lp:
        c = lp.get("compute_us") or {}
        jt = lp.get("jitter_us") or None
        jtxt = (f"jitter |T-1ms| p50 {_f(jt.get('p50'), '{:.0f}')} p99 {_f(jt.get('p99'), '{:.0f}')} "
                f"max {_f(jt.get('max'), '{:.0f}')} us") if jt else f"jitter: n/a ({lp.get('clock')} clock)"
        L.append(f"loop: {lp.get('ticks')} ticks  compute p50 {_f(c.get('p50'), '{:.1f}')} p99 {_f(c.get('p99'), '{:.1f}')} us"
                 f"   {jtxt}   overruns {lp.get('overruns')}")
        tel = lp.get("telemetry") or {}
        L.append(f"      frames in {lp.get('frames_in')} / out {lp.get('frames_out')}, send errors {lp.get('send_errors')};"
                 f" telemetry offered {tel.get('offered')}, dropped at source {tel.get('dropped')}, "
                 f"put errors {tel.get('put_errors')}")
    else:
        L.append("loop: no data yet")
    if client is not None:
        parts = []
        for k, c in sorted(client.checks.items()):
            parts.append(f"{k}: {c.rows} rows, lost {c.lost_rows}, dropped at source {c.source_dropped}")
        L.append("received: " + ("; ".join(parts) if parts else "nothing yet"))
    L.append("")
    L.append("events:")
    for e in st.events_in_order()[-6:]:
        t = e.get("t")
        what = {k: v for k, v in e.items() if k not in ("seq", "node", "machine", "kind", "t", "epoch_ns", "wall",
                                                        "telemetry", "loop", "faults", "info")}
        L.append(f"  {('%9.3f' % t) if isinstance(t, (int, float)) else '        -'}  {e.get('node'):<8}"
                 f"{e.get('kind'):<15}{json.dumps(what)[:width - 36]}")
    return "\n".join(line[:width] for line in L)


def main(args) -> int:
    if getattr(args, "schema", False):
        print(json.dumps(schema.describe(), indent=2))
        return 0
    settings = settings_from_args(args)
    where = settings.describe()
    snapshots = args.frames if args.frames else (1 if args.once else None)
    interactive = snapshots is None and sys.stdout.isatty() and not args.plain
    st = MonitorState(args.machine)

    def waiting(exc):
        print(f"waiting for {', '.join(settings.connect) or 'the Zenoh network'} ...", file=sys.stderr, flush=True)

    client = TelemetryClient(args.machine, settings, retry_for=args.timeout if snapshots else 3600.0, on_wait=waiting)
    try:
        client.open()
    except ConnectionError as exc:
        print(f"exhil monitor: {exc}", file=sys.stderr)
        return 1
    period = 1.0 / max(args.rate, 0.5)
    printed = 0
    t_start = time.monotonic()
    queried: set[str] = set()
    first_data = None
    if interactive:
        sys.stdout.write("\x1b[?25l\x1b[2J")
    try:
        while True:
            end = time.monotonic() + period
            while True:
                m = client.get(timeout=max(0.0, end - time.monotonic()))
                if m is None:
                    break
                st.update(m)
                if m.kind == "gone" or (m.leaf == "events" and isinstance(m.data, dict) and m.data.get("kind") == "end"):
                    queried.discard(m.node)             # a new run of that node: ask again
                if time.monotonic() >= end:
                    break
            for node in list(st.alive - queried):
                queried.add(node)
                try:
                    replies = client.query(node, "info", timeout=1.0)
                    if replies and "error" not in replies[0]:
                        st.info[node] = replies[0]
                except Exception:  # noqa: BLE001 - cosmetic
                    pass
            if snapshots is not None:
                if st.has_data() and first_data is None:
                    first_data = time.monotonic()
                if st.has_data() and st.loop is None and time.monotonic() - first_data < 1.0:
                    continue                    # the first snapshot: give the loop statistics a moment
                if not st.has_data():
                    if time.monotonic() - t_start > args.timeout:
                        print(f"exhil monitor: no telemetry from machine {args.machine!r} within {args.timeout:.0f} s "
                              f"({where})", file=sys.stderr)
                        return 1
                    continue
                if printed:
                    print("-" * 40)
                print(render(st, client, where), flush=True)
                printed += 1
                if printed >= snapshots:
                    return 0
            elif interactive:
                text = render(st, client, where, max(80, shutil.get_terminal_size((120, 40)).columns - 1))
                sys.stdout.write("\x1b[H" + text.replace("\n", "\x1b[K\n") + "\x1b[K\x1b[J")
                sys.stdout.flush()
            else:
                print(render(st, client, where), flush=True)
                print("-" * 40)
    except KeyboardInterrupt:
        return 0
    finally:
        if interactive:
            sys.stdout.write("\x1b[?25h\n")
            sys.stdout.flush()
        client.close()
