"""`exhil panel`: one page on localhost to watch a bench and press its buttons (a Bokeh server).

A Zenoh subscriber in its own process, outside the loop. It shows, per cylinder, the reference and the
measured position and the error below (a bounded window: `--window` s at `--points` points a second,
`ColumnDataSource.stream(..., rollover=N)`, redrawn `--refresh` times a second); the ECU's mode, the
gateway's state, fault and reason, the loop's overruns and compute time; and the operator requests as
buttons (MANUAL, AUTO, START, STOP, E-STOP, RESET), which go through the ECU's Zenoh request path
(requests.py: the exact key, under the identity of the panel's Zenoh configuration), never around it.

It is a bench convenience, not a safety function: the page says so, a machine whose profile does not
set `[live] panel = true` is refused (gate.py), and without an operator identity (a Zenoh configuration
with credentials) the command refuses to start unless told `--view-only` or `--zenoh-commands-unauthenticated-loopback`.

Served entirely from the installed packages (BokehJS comes from the bokeh wheel, `resources=server`):
no CDN, no internet. A page opened late gets the current window and state at once.
"""

from __future__ import annotations

import collections
import html
import signal
import sys
import threading
import time
from functools import partial

import numpy as np

from exhil_lib.errors import BadValue, NotFound, UserError

from exhil.live.foxglove_bridge import wait_for_machine
from exhil.live.requests import ACTIONS, request_key, send_request
from exhil.telemetry import schema
from exhil.telemetry.client import TelemetryClient
from exhil.telemetry.config import settings_from_args

JOINTS = schema.JOINT_ORDER
BUTTONS = (("manual", "MANUAL", "default"), ("auto", "AUTO", "primary"), ("start", "START", "success"),
           ("stop", "STOP", "warning"), ("estop", "E-STOP", "danger"), ("reset", "RESET", "default"))
NOTICE = ("A bench convenience, not a safety function. E-STOP here is a request over the network to the ECU's "
          "software (the same as `exhil ecu estop`); it is not an emergency-stop circuit. Keep the machine's "
          "own E-stop within reach.")


# ============================================================================ the operator's identity
def check_identity(settings, view_only: bool, loopback_bench: bool) -> str:
    """What identity the buttons' requests carry: refuse (one line, exit 2) a panel with buttons and none."""
    if view_only:
        return "view only (no buttons)"
    if not settings.config_file:
        if loopback_bench:
            return "loopback bench (no identity: only for an ECU that accepts unauthenticated loopback requests)"
        raise BadValue("the operator buttons need an operator identity: --zenoh-config FILE with credentials "
                       "(zenoh/client-operator.json5: user/password, or zenoh/client-tls.json5: a client "
                       "certificate); --view-only serves the page without buttons")
    import zenoh
    from pathlib import Path
    if not Path(settings.config_file).is_file():
        raise NotFound(f"no Zenoh configuration file {settings.config_file!r}")
    try:
        conf = zenoh.Config.from_file(str(settings.config_file))
    except Exception as exc:  # noqa: BLE001 - zenoh's own parse error
        raise BadValue(f"Zenoh configuration {settings.config_file}: {exc}") from None

    def get(key):
        import json
        try:
            return json.loads(conf.get_json(key))
        except Exception:  # noqa: BLE001
            return None
    user = get("transport/auth/usrpwd/user")
    cert = get("transport/link/tls/connect_certificate")
    if user and get("transport/auth/usrpwd/password"):
        return f"user {user!r}"
    if cert and get("transport/link/tls/enable_mtls"):
        return f"client certificate {cert}"
    if loopback_bench:
        return "loopback bench (no identity)"
    raise BadValue(f"the operator buttons need an operator identity, and {settings.config_file} gives none "
                   f"(no transport/auth/usrpwd user and password, no TLS client certificate): see "
                   f"zenoh/client-operator.json5; --view-only serves the page without buttons")


def check_machine_allows(info: dict, machine: str) -> str:
    """The gateway's info: its profile must allow the panel (`[live] panel = true`)."""
    run = info.get("run") or {}
    profile = run.get("profile", "?")
    if run.get("live_panel") is not True:
        raise UserError(f"machine {machine!r} runs profile {profile!r}, which does not allow the panel (a machine "
                        f"profile; `[live] panel = true` in a bench's profile allows it): refused")
    return profile


# ============================================================================ the data
class PanelHub:
    """The panel's one Zenoh subscriber (a thread of its own): the last window of every cylinder
    (decimated to `points_per_s`), and the machine's state. Sessions (pages) read from it."""

    def __init__(self, client: TelemetryClient, machine: str, *, window_s: float = 10.0, points_per_s: float = 100.0):
        self.client = client
        self.machine = machine
        self.capacity = max(10, int(round(window_s * points_per_s)))
        self.window_s = window_s
        self.step = 1.0 / points_per_s
        self.lock = threading.Lock()
        self.t = np.zeros(self.capacity)
        self.ref = np.zeros((self.capacity, 3))
        self.pos = np.zeros((self.capacity, 3))
        self.err = np.zeros((self.capacity, 3))
        self.count = 0                      # points ever appended
        self._next_t: float | None = None
        self.status: dict[str, dict] = {}
        self.loop: dict | None = None
        self.row: dict | None = None        # the gateway's last row's state columns
        self.info: dict[str, dict] = {}
        self.events: collections.deque = collections.deque(maxlen=6)
        self.alive: set[str] = set()
        self.version = 0                    # +1 whenever the state text may have changed
        self._stop = threading.Event()
        self._queried: set[str] = set()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- the subscriber thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="panel-hub", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.client.get(timeout=0.05)
            if m is None:
                continue
            self.handle(m)
            if m.kind == "alive" and m.node not in self._queried:
                self.query_info(m.node)

    def query_info(self, node: str) -> dict | None:
        try:
            replies = [r for r in self.client.query(node, "info", timeout=1.0) if "error" not in r]
        except Exception:  # noqa: BLE001 - asked again at the node's next token
            return None
        if not replies:
            return None
        self._queried.add(node)
        info = replies[0]
        with self.lock:
            self.info[node] = info
            if isinstance(info.get("status"), dict) and node not in self.status:
                self.status[node] = info["status"]          # a late joiner: the state at once
            self.version += 1
        return info

    def handle(self, m) -> None:
        if m.kind in ("alive", "gone"):
            with self.lock:
                (self.alive.add if m.kind == "alive" else self.alive.discard)(m.node)
                if m.kind == "gone":
                    self._queried.discard(m.node)
                self.version += 1
            return
        if m.kind == "batch" and m.node == "gateway" and m.leaf == "joints":
            self._add_rows(m.data)
        elif m.kind == "json":
            with self.lock:
                if m.leaf == "status":
                    self.status[m.node] = m.data
                elif m.leaf == "loop" and m.data.get("window_ticks"):
                    self.loop = m.data
                elif m.leaf == "events":
                    self.events.append(m.data)
                    if m.data.get("kind") == "end":
                        self._queried.discard(m.node)
                self.version += 1

    def _add_rows(self, b) -> None:
        if not b.n:
            return
        c = b.columns
        ts = c["t"]
        keep = []
        nxt = self._next_t
        for k in range(b.n):
            t = float(ts[k])
            if nxt is None or t >= nxt or t < nxt - 2 * self.window_s:      # the first, due, or a new run
                keep.append(k)
                nxt = t + self.step
        self._next_t = nxt
        last = b.n - 1
        with self.lock:
            for k in keep:
                i = self.count % self.capacity
                self.t[i] = ts[k]
                self.ref[i] = c["reference"][k] * 1e3
                self.pos[i] = c["position"][k] * 1e3
                self.err[i] = c["error"][k] * 1e3
                self.count += 1
            self.row = {"tick": int(c["tick"][last]), "t": float(ts[last]), "phase": int(c["phase"][last]),
                        "drive": int(c["drive"][last]), "fault": int(c["fault"][last]),
                        "ecu_mode": int(c["ecu_mode"][last]), "overruns": int(c["overruns"][last])}
            self.version += 1

    # ---------------------------------------------------------------- what a page reads
    def since(self, seen: int) -> tuple[int, dict | None]:
        """The points appended after `seen` (at most a window), as a ColumnDataSource's columns."""
        with self.lock:
            n = self.count
            start = max(seen, n - self.capacity)
            if start >= n:
                return n, None
            idx = np.arange(start, n) % self.capacity
            data = {"t": self.t[idx].tolist()}
            for i in range(3):
                data[f"ref{i}"] = self.ref[idx, i].tolist()
                data[f"pos{i}"] = self.pos[idx, i].tolist()
                data[f"err{i}"] = self.err[idx, i].tolist()
        return n, data

    def state_html(self) -> dict[str, str]:
        with self.lock:
            gs = dict(self.status.get("gateway") or {})
            es = dict(self.status.get("ecu") or {})
            loop = dict(self.loop or {})
            row = dict(self.row or {})
            alive = set(self.alive)
            events = list(self.events)
            ecu_info = dict(self.info.get("ecu") or {})
        return render_state(gs, es, loop, row, alive, events, ecu_info)


def _span(text: str, color: str | None = None, bold: bool = False) -> str:
    style = (f"color:{color};" if color else "") + ("font-weight:bold;" if bold else "")
    return f'<span style="{style}">{html.escape(str(text))}</span>'


def render_state(gs: dict, es: dict, loop: dict, row: dict, alive: set, events: list, ecu_info: dict) -> dict[str, str]:
    mode = es.get("mode") or (schema.ECU_MODES.get(row.get("ecu_mode")) if row else None) or "?"
    mode_color = {"AUTO": "#1a7f37", "MANUAL": "#9a6700", "ESTOP": "#cf222e"}.get(mode, "#57606a")
    ecu = (f"ECU mode {_span(mode, mode_color, True)}, enable {'on' if es.get('enable') else 'off'}, "
           f"E-stop {_span('ACTIVE', '#cf222e', True) if es.get('estop') else 'off'}")
    commands = (ecu_info.get("config") or {}).get("commands")
    if commands is False:
        ecu += "; " + _span("this ECU takes no requests over Zenoh (start it with --zenoh-commands)", "#cf222e")
    state = gs.get("state", "?")
    state_color = {"ACTIVE": "#1a7f37", "FAULT": "#cf222e", "STANDBY": "#9a6700"}.get(state, "#57606a")
    phase = gs.get("phase") or (schema.PHASES[row["phase"]] if row and row.get("phase", 99) < len(schema.PHASES) else "?")
    valves = "driven" if row.get("drive") else "neutral"
    gateway = f"gateway {_span(state, state_color, True)}, phase {html.escape(str(phase))}, valves {_span(valves, bold=True)}"
    fault = gs.get("fault") or {}
    if fault.get("code"):
        joint = JOINTS[fault["joint"] - 1] if fault.get("joint") in (1, 2, 3) else "machine"
        fault_html = (f"fault {_span(fault.get('name'), '#cf222e', True)} ({joint}): "
                      f"{html.escape(str(fault.get('reason') or ''))}")
    else:
        fault_html = f"fault {_span('none', '#1a7f37')}"
    c = loop.get("compute_us") or {}
    j = loop.get("jitter_us") or {}

    def us(x):
        return "-" if x is None else f"{x:.0f}"
    overruns = loop.get("overruns", row.get("overruns", "?"))
    loop_html = (f"loop {row.get('tick', '-')} ticks, overruns {_span(overruns, bold=True)}, compute p50 {us(c.get('p50'))} "
                 f"p99 {us(c.get('p99'))} us" + (f", jitter p99 {us(j.get('p99'))} us" if j else ""))
    nodes = ", ".join(f"{n} {'up' if n in alive else 'down'}" for n in schema.NODES)
    ev = "<br>".join(html.escape(f"{e.get('node')}: {e.get('text') or e.get('kind')}"
                                 + (f" ({e.get('reason')})" if e.get("reason") else "")) for e in events[-4:])
    return {"ecu": ecu, "gateway": gateway, "fault": fault_html, "loop": loop_html, "nodes": f"nodes: {nodes}",
            "events": ev or "no events yet"}


# ============================================================================ the page
def make_document(doc, hub: PanelHub, *, session, machine: str, buttons: bool, refresh_hz: float,
                  identity: str) -> None:
    from bokeh.layouts import column, gridplot, row
    from bokeh.models import Button, ColumnDataSource, Div, Range1d

    seen, data = hub.since(0)
    empty = {"t": []} | {f"{k}{i}": [] for i in range(3) for k in ("ref", "pos", "err")}
    source = ColumnDataSource(data=data or empty, name="joints")
    # one x range for the six plots, moved from here at each redraw (cheaper for the page than a range
    # that follows the data, which every plot would recompute from every point at every redraw)
    t_end = float(data["t"][-1]) if data and data["t"] else hub.window_s
    x_range = Range1d(t_end - hub.window_s, t_end)
    tops, bottoms = [], []
    from bokeh.plotting import figure

    def plain(fig):
        fig.xaxis.minor_tick_line_color = None
        fig.yaxis.minor_tick_line_color = None
        fig.title.text_font_size = "12px"
        return fig
    for i, j in enumerate(JOINTS):
        top = plain(figure(title=f"{j}: reference (dashed) and position (mm)", height=250, width=430, x_range=x_range,
                           tools="", toolbar_location=None, name=f"plot-{j}"))
        top.line("t", f"ref{i}", source=source, color="#8250df", line_dash="dashed", line_width=2)
        top.line("t", f"pos{i}", source=source, color="#0969da", line_width=2)
        bot = plain(figure(title=f"{j}: error (mm)", height=160, width=430, x_range=x_range, tools="",
                           toolbar_location=None, name=f"error-{j}"))
        bot.line("t", f"err{i}", source=source, color="#cf222e", line_width=1.5)
        bot.xaxis.axis_label = "t (s)"
        tops.append(top)
        bottoms.append(bot)
    divs = {k: Div(text="", name=f"state-{k}") for k in ("ecu", "gateway", "fault", "loop", "nodes", "events")}
    reply = Div(text="", name="reply", width=900)
    header = Div(text=f"<h2 style='margin:4px 0'>exhil panel: machine {html.escape(machine)}</h2>"
                      f"<div style='background:#fff8c5;border:1px solid #d4a72c;padding:6px 10px;max-width:1250px'>"
                      f"<b>{html.escape(NOTICE)}</b></div>", name="notice")
    controls = []
    if buttons:
        def click(action: str) -> None:
            # the query leaves from here, at once (no thread to hand it to); the answer comes on a Zenoh thread
            sent = time.time()

            def done(r: dict) -> None:
                text = (f"{action}: accepted, ECU mode {r.get('mode')}" if r.get("accepted")
                        else f"{action}: NOT accepted: {r.get('error') or r.get('result') or r}")
                # the console keeps every operator request and its answer (a bench's log of who pressed what)
                print(f"exhil panel: {time.strftime('%H:%M:%S', time.localtime(sent))}.{int(sent * 1000) % 1000:03d} "
                      f"{action} as {identity}: {text.split(': ', 1)[1]} ({1000 * (time.time() - sent):.0f} ms)",
                      flush=True)
                doc.add_next_tick_callback(partial(_set_text, reply, text, r.get("accepted")))
            try:
                send_request(session, machine, action, on_done=done)
            except Exception as exc:  # noqa: BLE001 - shown on the page, not raised into Bokeh
                done({"accepted": False, "error": f"{type(exc).__name__}: {exc}"})
                return
            reply.text = html.escape(f"{action}: sent to {request_key(machine)} as {identity} ...")
        for action, label, kind in BUTTONS:
            b = Button(label=label, button_type=kind, width=110, name=f"button-{action}")
            b.on_click(partial(click, action))
            controls.append(b)
    else:
        reply.text = "view only: no buttons (exhil panel --view-only)"
    layout = column(header, row(*controls) if controls else Div(text=""), reply,
                    row(divs["ecu"], divs["gateway"]), row(divs["fault"]), row(divs["loop"], divs["nodes"]),
                    gridplot([tops, bottoms], toolbar_location=None), divs["events"], name="panel")
    doc.add_root(layout)
    doc.title = f"exhil panel: {machine}"
    state = {"seen": seen, "version": -1, "texts_at": 0.0}

    def update() -> None:
        n, new = hub.since(state["seen"])
        state["seen"] = n
        if new is not None:
            source.stream(new, rollover=hub.capacity)
            t = new["t"][-1]
            x_range.update(start=t - hub.window_s, end=t)
        now = time.monotonic()
        # the state's text at most 4 times a second (a text that changes makes the page lay itself out)
        if hub.version != state["version"] and now - state["texts_at"] >= 0.25:
            state["version"] = hub.version
            state["texts_at"] = now
            for k, text in hub.state_html().items():
                if divs[k].text != text:
                    divs[k].text = text
    update()
    doc.add_periodic_callback(update, max(10, int(1000 / refresh_hz)))


def _set_text(div, text: str, ok) -> None:
    color = "#1a7f37" if ok else "#cf222e"
    div.text = f'<span style="color:{color};font-weight:bold">{html.escape(text)}</span>'


# ============================================================================ the command
def serve(args) -> int:
    # the page's server thread and the Zenoh subscriber's share the GIL: hand it over every 1 ms, not 5,
    # so that a button's request does not wait for a batch being decoded
    sys.setswitchinterval(0.001)
    from bokeh.settings import settings as bokeh_settings
    bokeh_settings.resources.set_value("server")         # BokehJS from the installed wheel, never a CDN
    settings = settings_from_args(args)
    settings.shared_memory = False      # a page left open for hours: no sender's pool mapped here (config.py)
    identity = check_identity(settings, args.view_only, args.loopback_bench)
    schema.valid_machine(args.machine)
    # the port first: a port in use is said before waiting for the machine
    import socket
    probe = socket.socket()
    try:
        probe.bind((args.host, args.port))
    except OSError as exc:
        raise BadValue(f"port {args.port} on {args.host} is in use ({exc.strerror}): --port picks another") from None
    finally:
        probe.close()
    client = TelemetryClient(args.machine, settings, retry_for=5.0)
    try:
        client.open()
    except ConnectionError as exc:
        raise NotFound(str(exc)) from None
    hub = PanelHub(client, args.machine, window_s=args.window, points_per_s=args.points)
    server = None
    try:
        wait_for_machine(client, args.machine, args.wait, settings.describe(), on_message=hub.handle)
        end = time.monotonic() + max(args.wait, 5.0)
        info = None
        while info is None:                                # the gateway says what its profile allows
            drain_until = time.monotonic() + 0.2           # bounded: a busy machine's stream never runs dry
            while time.monotonic() < drain_until and (m := client.get(timeout=0.05)) is not None:
                hub.handle(m)
            info = hub.query_info("gateway")
            if info is None and time.monotonic() > end:
                raise NotFound(f"machine {args.machine!r} is on the network but its gateway does not answer "
                               f"({schema.key(args.machine, 'gateway', 'info')}): the panel needs it to know "
                               f"whether the machine's profile allows the panel")
        profile = check_machine_allows(info, args.machine)
        for node in ("ecu", "plant"):
            hub.query_info(node)
        hub.start()
        server = _bokeh_server(args, partial(make_document, hub=hub, session=client.session, machine=args.machine,
                                             buttons=not args.view_only, refresh_hz=args.refresh,
                                             identity=identity))
        url = f"http://{args.host}:{server.port}/"
        print(f"exhil panel: machine {args.machine} (profile {profile}; {settings.describe()}; requests as "
              f"{identity}) on {url}", flush=True)
        stop = [False]

        def on_signal(signum, frame):
            stop[0] = True
            server.io_loop.add_callback(server.io_loop.stop)      # thread- and signal-safe (Tornado >= 6.4)
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        _memory_trace(server)
        server.io_loop.start()
    finally:
        if server is not None:
            server.stop()
        hub.stop()
        client.close()
    print("exhil panel: stopped", file=sys.stderr, flush=True)
    return 0


def _memory_trace(server) -> None:
    """EXHIL_PANEL_MEMTRACE=FILE (the soak's --trace): every 30 s, the server's Python allocations
    (tracemalloc) against the first after a minute, its RSS (of it shared memory), malloc's figures (then
    malloc_trim, and the RSS after it: what malloc kept but did not use), its threads, sessions and the
    bytes not yet written to the pages, appended to FILE. A diagnosis: tracemalloc slows the server."""
    import os
    path = os.environ.get("EXHIL_PANEL_MEMTRACE")
    if not path:
        return
    import ctypes
    import tracemalloc
    from tornado.ioloop import PeriodicCallback

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                          "fsmblks", "uordblks", "fordblks", "keepcost")]
    tracemalloc.start(12)
    started = time.monotonic()
    base = []

    def dump() -> None:
        snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
        if not base and time.monotonic() - started >= 60:
            base.append(snap)
        status = dict(line.split(":", 1) for line in open("/proc/self/status").read().splitlines() if ":" in line)
        cur, peak = tracemalloc.get_traced_memory()
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = MallInfo2
        mi = libc.mallinfo2()
        libc.malloc_trim(0)
        rss_trimmed = [line for line in open("/proc/self/status").read().splitlines() if line.startswith("VmRSS")][0]
        sessions, buffered = 0, 0
        for ctx in server._tornado._applications.values():
            for sess in ctx.sessions:
                sessions += 1
                for conn in getattr(sess, "_subscribed_connections", ()):
                    try:                            # what Tornado holds for the page, not yet written
                        buffered += len(conn._socket.ws_connection.stream._write_buffer)
                    except Exception:  # noqa: BLE001 - a connection closing
                        pass
        with open(path, "a") as f:
            f.write(f"=== {time.monotonic() - started:.0f} s: RSS {status['VmRSS'].strip()} (shared memory "
                    f"{status['RssShmem'].strip()}), threads "
                    f"{status['Threads'].strip()}, traced {cur / 1e6:.1f} MB (peak {peak / 1e6:.1f}), sessions {sessions}, "
                    f"unsent to pages {buffered / 1e6:.2f} MB; malloc in use {mi.uordblks / 1e6:.1f} MB + mmapped "
                    f"{mi.hblkhd / 1e6:.1f} MB, free in its heaps {mi.fordblks / 1e6:.1f} MB, RSS after malloc_trim "
                    f"{rss_trimmed.split(':')[1].strip()}, tracemalloc's own {tracemalloc.get_tracemalloc_memory() / 1e6:.1f} MB\n")
            if base:
                for st in snap.compare_to(base[0], "traceback")[:6]:
                    f.write(f"{st.size_diff / 1e6:+.2f} MB {st.count_diff:+d} blocks\n  "
                            + "\n  ".join(st.traceback.format()[-12:]) + "\n")
    PeriodicCallback(dump, 30_000).start()


def _bokeh_server(args, make_doc):
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server
    origins = [f"{args.host}:{args.port}", f"localhost:{args.port}", f"127.0.0.1:{args.port}"]
    try:
        server = Server({"/": Application(FunctionHandler(make_doc))}, address=args.host, port=args.port,
                        allow_websocket_origin=origins, unused_session_lifetime_milliseconds=10_000,
                        check_unused_sessions_milliseconds=5_000, keep_alive_milliseconds=10_000)
    except OSError as exc:
        raise BadValue(f"port {args.port} on {args.host} is in use ({exc.strerror}): --port picks another") from None
    server.start()
    return server


assert set(a for a, _, _ in BUTTONS) == set(ACTIONS)
