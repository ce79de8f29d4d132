"""`exhil foxglove`: a machine's telemetry, live, over the Foxglove WebSocket protocol (foxglove-sdk).

One more Zenoh subscriber, in its own process (nothing of it runs in the loop's): it decodes what the
publisher sends and logs it on the channels exhil/live/channels.py defines, the ones `exhil record`
writes to MCAP, so one layout (docs/foxglove-layout.json) shows a live run and a recording. The
per-tick streams go out one message per tick, in the publisher's batches (every 10 ms); the 3D scene
at 30 Hz of node time (at most 60 Hz of wall time).

- A viewer that stalls or goes away costs nothing to the loop or to the other viewers: the SDK keeps a
  backlog per client (`--backlog` messages) and drops that client's oldest when it is full.
- A viewer that joins late gets the current state at once: when it subscribes to a state channel
  (status, loop, info, alive, bus, scene, tf) its last message is logged again; the per-tick streams
  follow with the next batch (10 ms).
- Bad input is one line and exit 2: a port in use, no Zenoh router to connect to, no machine of that
  name on the network within `--wait` s.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from exhil_lib.errors import BadValue, NotFound

from exhil.live.channels import ChannelSpec, Translator, known_specs, view_topic
from exhil.telemetry import schema
from exhil.telemetry.client import TelemetryClient
from exhil.telemetry.config import settings_from_args

STATE_LEAVES = ("status", "loop", "info", "alive")       # per node: its last message again for a late joiner
STATE_VIEWS = ("bus", "scene", "tf")
SCENE_WALL_PERIOD = 1.0 / 60.0          # s: in lockstep (faster than real time) no more than 60 frames/s


def wait_for_machine(client: TelemetryClient, machine: str, wait: float, where: str, on_message=None) -> None:
    """Until a node of `machine` is on the network (its liveliness token), or raise NotFound after `wait` s."""
    end = time.monotonic() + wait
    while not client.alive:
        m = client.get(timeout=0.1)
        if m is not None and on_message is not None:
            on_message(m)
        if not client.alive and time.monotonic() > end:
            raise NotFound(f"no machine {machine!r} on the Zenoh network ({where}) within {wait:g} s: is its run "
                           f"started with --telemetry (and --machine {machine})?")


class _Listener:
    """foxglove ServerListener: a subscription to a state channel asks for its last message again."""

    def __init__(self):
        self.lock = threading.Lock()
        self.subscribed: list[str] = []
        self.clients = 0

    def on_subscribe(self, client, channel) -> None:          # the SDK's thread: note it, nothing more
        with self.lock:
            self.subscribed.append(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None

    def take(self) -> list[str]:
        with self.lock:
            out, self.subscribed = self.subscribed, []
        return out


class FoxgloveBridge:
    def __init__(self, machine: str, settings, *, host: str = "127.0.0.1", port: int = 8765, backlog: int = 4096):
        import foxglove
        self.machine = schema.valid_machine(machine)
        self.settings = settings
        self.translator = Translator(machine)          # before subscribing (see Translator)
        self._foxglove = foxglove
        self.listener = _Listener()
        try:
            self.server = foxglove.start_server(name=f"exhil {machine}", host=host, port=port,
                                                server_listener=self.listener, message_backlog_size=backlog)
        except RuntimeError as exc:
            text = str(exc)
            if "in use" in text:
                raise BadValue(f"port {port} on {host} is in use: another `exhil foxglove` (or another server) "
                               f"listens there; --port 0 picks a free one") from None
            raise BadValue(f"cannot serve on {host}:{port}: {text}") from None
        self.port = self.server.port
        self.host = host
        self.channels: dict[str, object] = {}
        self.latest: dict[str, tuple[int, bytes]] = {}
        self._state_topics = ({schema.key(machine, n, leaf) for n in schema.NODES for leaf in STATE_LEAVES}
                              | {view_topic(machine, leaf) for leaf in STATE_VIEWS})
        for spec in known_specs(machine):
            self._channel(spec)
        self.logged = 0
        self._last_scene_wall = 0.0
        self.client: TelemetryClient | None = None
        self._queried: set[str] = set()

    def _channel(self, spec: ChannelSpec):
        ch = self.channels.get(spec.topic)
        if ch is None:
            fg = self._foxglove
            ch = fg.Channel(spec.topic, schema=fg.Schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                                         data=spec.schema_data),
                            message_encoding=spec.message_encoding, metadata={"machine": self.machine})
            self.channels[spec.topic] = ch
        return ch

    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ---------------------------------------------------------------- the loop
    def open(self, retry_for: float = 5.0) -> None:
        self.client = TelemetryClient(self.machine, self.settings, retry_for=retry_for)
        try:
            self.client.open()
        except ConnectionError as exc:
            self.close()
            raise NotFound(str(exc)) from None

    def handle(self, m) -> None:
        outputs = self.translator.translate(m)
        now = time.monotonic()
        drop_frame = False
        for spec, log_ns, data in outputs:
            if spec.topic.endswith("/view/tf"):        # a frame: its transforms, then its scene
                drop_frame = now - self._last_scene_wall < SCENE_WALL_PERIOD
                if not drop_frame:
                    self._last_scene_wall = now
            if drop_frame and spec.topic.endswith(("/view/tf", "/view/scene")):
                continue
            self._log(spec, log_ns, data)
        if m.kind == "alive" and m.node not in self._queried:
            self._query_info(m.node)
        elif m.kind == "gone" or (m.kind == "json" and m.leaf == "events" and m.data.get("kind") == "end"):
            self._queried.discard(m.node)                # a new run of that node: ask again

    def _log(self, spec: ChannelSpec, log_ns: int, data: bytes) -> None:
        self._channel(spec).log(data, log_time=max(0, int(log_ns)))
        self.logged += 1
        if spec.topic in self._state_topics:
            self.latest[spec.topic] = (log_ns, data)

    def _query_info(self, node: str) -> None:
        try:
            replies = self.client.query(node, "info", timeout=1.0)
        except Exception:  # noqa: BLE001 - descriptive only; asked again at the node's next token
            return
        good = [r for r in replies if "error" not in r]
        if not good:
            return
        self._queried.add(node)
        info = good[0]
        if node == "gateway" and isinstance(info.get("run"), dict):
            self.translator.set_machine_geometry(info["run"].get("machine_model"))
        spec, log_ns, data = self.translator.info(node, info, time.time_ns())
        self._log(spec, log_ns, data)

    def replay_for_late_joiners(self) -> None:
        for topic in self.listener.take():
            last = self.latest.get(topic)
            if last is not None:
                self.channels[topic].log(last[1], log_time=max(0, int(last[0])))

    def run(self, stop, *, wait: float = 30.0, where: str = "") -> None:
        wait_for_machine(self.client, self.machine, wait, where, on_message=self.handle)
        while not stop():
            m = self.client.get(timeout=0.05)
            if m is not None:
                self.handle(m)
                while (m := self.client.get(timeout=0)) is not None:
                    self.handle(m)
            self.replay_for_late_joiners()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.server is not None:
            self.server.stop()
            self.server = None


def main(args) -> int:
    settings = settings_from_args(args)
    settings.shared_memory = False      # a long-lived viewer: no sender's pool mapped here (config.py)
    bridge = FoxgloveBridge(args.machine, settings, host=args.host, port=args.port, backlog=args.backlog)
    stop = [False]

    def on_signal(signum, frame):
        stop[0] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        bridge.open()
        print(f"exhil foxglove: machine {args.machine} ({settings.describe()}) on {bridge.url()}: in Foxglove or "
              f"Lichtblick, Open connection > Foxglove WebSocket > {bridge.url()}; layout docs/foxglove-layout.json",
              flush=True)
        bridge.run(lambda: stop[0], wait=args.wait, where=settings.describe())
    finally:
        bridge.close()
    print(f"exhil foxglove: {bridge.logged} messages logged", file=sys.stderr, flush=True)
    return 0
