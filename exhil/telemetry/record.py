"""`exhil record FILE`: all telemetry of a machine into one MCAP file.

Why MCAP (and not Parquet): it is a stream format, written as the run goes (chunks of at most 256 kB,
so a crash or a power cut loses at most the last chunk and the rest reads back); one file holds every
channel (per-tick joints and plant state, loop, status, events, the nodes' info) each with its schema;
Foxglove opens it as it is (plots of any field over time); and `exhil report` reads it back. Parquet
suits one table that is complete when written: it would need a file (or a row group) per stream and
a clean close. For pandas, `exhil.telemetry.report.load(FILE)` gives the per-tick streams as column
arrays (`pandas.DataFrame(...)` of them is one line).

Channels: the Zenoh key expressions (excavator/<machine>/<node>/<leaf>), message encoding "json",
JSON Schema per channel. Per-tick batches are stored one message per tick (log time = the node's
epoch + t), the rest as received; and the channels a viewer derives from them (the 3D scene, the
events as a log, the bus load: excavator/<machine>/view/...). exhil/live/channels.py makes them all,
for this file and for `exhil foxglove` alike. Floats are written with Python's repr, which reads back to the same
float64: RMSE and MAXE recomputed from a recording are the gateway's to the last bit.

The recording ends when the gateway ends its stream (its "end" event, or its liveliness token goes)
and the other nodes seen have ended too (or --grace s later), or on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

from exhil.telemetry import schema
from exhil.telemetry.config import settings_from_args
from exhil.telemetry.client import TelemetryClient

CHUNK_SIZE = 256 * 1024


class Recorder:
    """Writes what exhil.live.channels.Translator makes of each message: the same channels, schemas and
    messages as `exhil foxglove` serves live (plus the derived ones: the 3D scene, the log, the bus load)."""

    def __init__(self, path: str | Path, machine: str):
        from mcap.writer import CompressionType, Writer
        from exhil.live.channels import Translator
        self.path = Path(path)
        self.machine = machine
        self.translator = Translator(machine)
        self._fh = open(self.path, "wb")
        self.writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"exhil-record (telemetry schema v{schema.SCHEMA_VERSION})")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.ticks: dict[str, int] = {}
        self.events = 0
        self._finished = False

    def _channel(self, spec) -> int:
        cid = self._channels.get(spec.topic)
        if cid is None:
            sid = self._schemas.get(spec.schema_name)
            if sid is None:
                sid = self.writer.register_schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                                  data=spec.schema_data)
                self._schemas[spec.schema_name] = sid
            meta = {"machine": self.machine, "schema_version": str(schema.SCHEMA_VERSION)}
            if tuple(spec.topic.split("/")[2:]) in schema.STREAM_BY_LEAF:
                meta["zenoh_encoding"] = schema.BATCH_ENCODING
            cid = self.writer.register_channel(topic=spec.topic, message_encoding=spec.message_encoding,
                                               schema_id=sid, metadata=meta)
            self._channels[spec.topic] = cid
        return cid

    def _add(self, cid: int, log_ns: int, data: bytes, recv_ns: int) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self.writer.add_message(channel_id=cid, log_time=max(0, int(log_ns)), data=data, publish_time=recv_ns,
                                sequence=seq & 0xFFFFFFFF)
        self.messages += 1

    def _write(self, outputs, recv_ns: int) -> None:
        for spec, log_ns, data in outputs:
            self._add(self._channel(spec), log_ns, data, recv_ns)

    def add(self, m) -> None:
        self._write(self.translator.translate(m), m.recv_ns)
        if m.kind == "batch":
            self.ticks[m.key] = self.ticks.get(m.key, 0) + m.data.n
        elif m.kind == "json" and m.leaf == "events":
            self.events += 1

    def add_info(self, node: str, info: dict) -> None:
        ns = time.time_ns()
        if node == "gateway" and isinstance(info.get("run"), dict):
            self.translator.set_machine_geometry(info["run"].get("machine_model"))
        self._write([self.translator.info(node, info, ns)], ns)

    def finish(self, metadata: dict | None = None) -> None:
        if self._finished:
            return
        self._finished = True
        if metadata:
            self.writer.add_metadata("exhil", {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()})
        self.writer.finish()
        self._fh.close()


def main(args) -> int:
    out_dir = Path(args.file).resolve().parent
    if not out_dir.is_dir():                 # before waiting for a machine: the recording needs a place
        from exhil_lib.errors import NotFound
        raise NotFound(f"cannot write {args.file}: no directory {str(out_dir)!r}")
    settings = settings_from_args(args)
    stop = [False]

    def on_signal(signum, frame):
        stop[0] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    rec = Recorder(args.file, args.machine)        # before subscribing: it builds the scene's linkage (numba)
    client = TelemetryClient(args.machine, settings, retry_for=args.wait if args.wait is not None else 3600.0,
                             on_wait=lambda e: print(f"exhil record: waiting for {', '.join(settings.connect)} ...",
                                                     file=sys.stderr, flush=True))
    try:
        client.open()
    except ConnectionError as exc:
        rec.finish()
        rec.path.unlink(missing_ok=True)
        print(f"exhil record: {exc}", file=sys.stderr)
        return 1
    print(f"exhil record: machine {args.machine} ({settings.describe()}) -> {args.file}", file=sys.stderr, flush=True)
    if args.ready_file:
        Path(args.ready_file).write_text("ready\n")
    t0 = time.monotonic()
    seen: set[str] = set()
    ended: set[str] = set()
    queried: set[str] = set()
    retry_at: dict[str, float] = {}
    gateway_end: float | None = None
    status = 0
    try:
        while not stop[0]:
            m = client.get(timeout=0.1)
            now = time.monotonic()
            if m is not None:
                rec.add(m)
                if m.kind == "alive":
                    seen.add(m.node)
                    ended.discard(m.node)
                elif m.kind == "gone" and m.node in seen:
                    ended.add(m.node)
                elif m.kind == "json" and m.leaf == "events" and m.data.get("kind") == "end":
                    ended.add(m.node)
                elif m.kind in ("batch", "json"):
                    seen.add(m.node)
                if m.node == "gateway" and m.node in ended and gateway_end is None:
                    gateway_end = now
            for node in sorted((seen & client.alive) - queried):
                if now < retry_at.get(node, 0.0):
                    continue
                try:
                    replies = client.query(node, "info", timeout=1.0)
                except Exception:  # noqa: BLE001
                    replies = []
                good = [r for r in replies if "error" not in r]
                for info in good:
                    rec.add_info(node, info)
                if good:
                    queried.add(node)
                else:
                    retry_at[node] = now + 0.5
            if gateway_end is not None and (seen <= ended or now - gateway_end > args.grace):
                # the rest of what is queued, then stop
                while (m := client.get(timeout=0.05)) is not None:
                    rec.add(m)
                break
            if args.wait is not None and "gateway" not in seen and now - t0 > args.wait:
                print(f"exhil record: no gateway of machine {args.machine!r} within {args.wait:.0f} s", file=sys.stderr)
                status = 1
                break
            if args.max_time is not None and now - t0 > args.max_time:
                break
    finally:
        checks = {k: c.summary() for k, c in client.checks.items()}
        rec.finish({"machine": args.machine, "schema_version": str(schema.SCHEMA_VERSION),
                    "zenoh": settings.describe(), "streams": checks, "decode_errors": client.decode_errors,
                    "recorded_wall_s": round(time.monotonic() - t0, 3)})
        client.close()
    parts = [f"{k}: {c['rows']} ticks (lost {c['lost_rows']}, dropped at source {c['source_dropped']})"
             for k, c in sorted(checks.items())]
    print(f"exhil record: {rec.messages} messages, {rec.events} events; " + "; ".join(parts) + f" -> {args.file}",
          file=sys.stderr, flush=True)
    return status
