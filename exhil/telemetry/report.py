"""`exhil report FILE`: RMSE, MAXE, loop statistics and plots recomputed from a recording.

    rec = load("run.mcap")                 # per-tick streams as numpy columns, events, status, info
    result = report(rec)                   # the keys of `exhil run --json`
    import pandas as pd; df = pd.DataFrame({k: list(v) if v.ndim > 1 else v for k, v in rec.gateway.items()})

The tracking figures use the ticks of the dig cycle (phase = cycle) and the same reference and measured
position (float64) the gateway used, through the same function (exhil_lib.metrics.tracking_metrics): they
equal the gateway's own. The loop statistics are recomputed from the per-tick compute times and wake-up
times; the bus counters and faults come from the gateway's final account (its "end" event).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exhil_lib.metrics import format_table, percentiles_us, tracking_metrics
from exhil.telemetry import schema


@dataclass
class Recording:
    path: str
    machine: str | None = None
    gateway: dict = field(default_factory=dict)       # column -> ndarray (n,) or (n, 3)
    plant: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    status: dict = field(default_factory=dict)        # node -> last status
    info: dict = field(default_factory=dict)          # node -> info reply
    loop: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)


def _columns(rows: list[dict], stream: schema.Stream) -> dict:
    out = {}
    n = len(rows)
    for c in stream.columns:
        vals = [r.get(c.name) for r in rows]
        if c.dtype[1] == "f":
            a = np.array([[np.nan if x is None else x for x in v] if c.width > 1 else (np.nan if v is None else v)
                          for v in vals], dtype=np.float64) if n else np.zeros((0, c.width) if c.width > 1 else 0)
        else:
            a = np.array(vals, dtype=np.int64) if n else np.zeros(0, dtype=np.int64)
        out[c.name] = a
    return out


def load(path: str | Path) -> Recording:
    from mcap.reader import make_reader
    rec = Recording(str(path))
    rows: dict[str, list] = {"gateway": [], "plant": []}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        try:
            for md in reader.iter_metadata():
                if md.name == "exhil":
                    rec.metadata = {k: _maybe_json(v) for k, v in md.metadata.items()}
        except Exception:  # noqa: BLE001 - a recording cut short has no summary section
            pass
        fh.seek(0)
        reader = make_reader(fh)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            parts = channel.topic.split("/")
            if len(parts) < 4 or channel.message_encoding != "json" or parts[2] not in schema.NODES:
                continue                    # the viewer's derived channels (view/scene, view/log, ...)
            rec.machine = rec.machine or parts[1]
            node, leaf = parts[2], "/".join(parts[3:])
            d = json.loads(message.data)
            if (node, leaf) in schema.STREAM_BY_LEAF:
                rows[node].append(d)
            elif leaf == "events":
                rec.events.append(d)
            elif leaf == "status":
                rec.status[node] = d
            elif leaf == "info":
                rec.info[node] = d
            elif leaf == "loop":
                rec.loop.append(d)
    for node, stream in (("gateway", schema.GATEWAY_JOINTS), ("plant", schema.PLANT_STATE)):
        rs = sorted(rows[node], key=lambda r: r["tick"])
        rec.__dict__[node] = _columns(rs, stream) if rs else {}
    rec.events.sort(key=lambda e: (e.get("node", ""), e.get("seq", 0)))
    return rec


def _maybe_json(v: str):
    try:
        return json.loads(v)
    except (TypeError, ValueError):
        return v


def cycles(g: dict) -> list[np.ndarray]:
    """Row indices of each dig cycle in the recording (runs of phase = cycle), in order."""
    if not g:
        return []
    inc = g["phase"] == schema.PHASE_CODE["cycle"]
    idx = np.flatnonzero(inc)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero((np.diff(idx) != 1) | (np.diff(g["cycle_seq"][idx]) != 0)
                            | (np.diff(g["tick"][idx]) != 1)) + 1
    return np.split(idx, breaks)


def _end_event(rec: Recording, node: str) -> dict:
    for e in reversed(rec.events):
        if e.get("node") == node and e.get("kind") == "end":
            return e
    return {}


def report(rec: Recording, cycle: int = -1) -> dict:
    g = rec.gateway
    if not g:
        raise ValueError(f"{rec.path}: no gateway telemetry in this recording")
    cyc = cycles(g)
    if not cyc:
        raise ValueError(f"{rec.path}: the recording holds no tick of a dig cycle (phase = cycle)")
    if not -len(cyc) <= cycle < len(cyc):
        raise ValueError(f"{rec.path}: --cycle {cycle}: the recording holds {len(cyc)} dig cycle"
                         f"{'s' if len(cyc) > 1 else ''} (0 .. {len(cyc) - 1}, or -1 for the last)")
    sel = cyc[cycle]
    metrics = tracking_metrics(g["reference"][sel], g["position"][sel])
    end = _end_event(rec, "gateway")
    info = rec.info.get("gateway") or end.get("info") or {}
    run, cfg = info.get("run", {}), info.get("config", {})
    final_loop = end.get("loop") or {}
    period = cfg.get("period_s") or final_loop.get("period_s") or 0.001
    clock = final_loop.get("clock") or ("realtime" if run.get("mode") == "realtime" else run.get("mode", "lockstep"))
    compute = g["compute"][np.isfinite(g["compute"])]
    loop = {"ticks": int(g["tick"].size), "period_s": period, "compute_us": percentiles_us(compute),
            "overruns": int(g["overruns"][-1]), "clock": clock}
    for k in ("skipped_deadlines", "frames_in", "frames_out", "unknown_frames", "send_errors", "receive_errors"):
        if k in final_loop:
            loop[k] = final_loop[k]
    loop["neutral_ticks"] = int(np.count_nonzero(g["drive"] == 0))
    if clock == "realtime" and g["wake"].size > 1:
        from exhil_lib.clock import jitter_stats_us
        periods = np.diff(g["wake"])
        loop["period_us"] = {"mean": float(periods.mean() * 1e6), "min": float(periods.min() * 1e6),
                             "max": float(periods.max() * 1e6)}
        loop["jitter_us"] = jitter_stats_us(periods, period)
    loop["faults"] = end.get("faults") or _faults_from_events(rec)
    ticks = g["tick"]
    lost = int(np.sum(np.diff(ticks) - 1)) if ticks.size > 1 else 0
    loop["telemetry"] = {"rows": int(ticks.size), "first_tick": int(ticks[0]), "last_tick": int(ticks[-1]),
                         "lost_rows": lost, "ended": bool(end),
                         "source_dropped": (end.get("telemetry") or {}).get("dropped")}
    bus = run.get("bus") or cfg.get("bus") or {}
    out = {
        "scenario": run.get("scenario"),
        "controller": cfg.get("controller") or run.get("controller"),
        "mode": run.get("mode") or clock,
        "bus": {"interface": bus.get("interface"), "channel": bus.get("channel")},
        "processes": run.get("processes"),
        "profile": run.get("profile") or cfg.get("profile"),
        "feedforward": run.get("feedforward"),
        "joints": metrics["joints"],
        "average": metrics["average"],
        "samples": metrics["samples"],
        "loop": loop,
        "cycle_duration_s": (cfg.get("cycle") or {}).get("duration_s"),
        "gains": run.get("gains") or cfg.get("controller"),
        "source": {"recording": rec.path, "machine": rec.machine, "cycles_in_recording": len(cyc),
                   "cycle": cycle if cycle >= 0 else len(cyc) + cycle,
                   "first_tick": int(g["tick"][sel[0]]), "last_tick": int(g["tick"][sel[-1]])},
    }
    return out


def _faults_from_events(rec: Recording) -> dict:
    ev = [e for e in rec.events if e.get("node") == "gateway" and e.get("kind") == "fault"]
    return {"latched": ev[-1]["fault"] if ev else "NONE",
            "events": [{"t": e.get("t"), "fault": e.get("fault"), "joint": e.get("joint"), "reason": e.get("reason")}
                       for e in ev]}


# ---------------------------------------------------------------------------- plots
def plots(rec: Recording, out_dir: Path, stem: str, cycle: int = -1) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    g = rec.gateway
    sel = cycles(g)[cycle]
    ct = g["cycle_time"][sel]
    names = schema.JOINT_ORDER
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    truth = None
    p = rec.plant
    if p and p["t"].size:
        truth = np.stack([np.interp(g["t"][sel], p["t"], p["position"][:, i]) for i in range(3)], axis=1)

    fig, ax = plt.subplots(3, 2, figsize=(13, 9), sharex=True)
    for i, name in enumerate(names):
        a = ax[i, 0]
        a.plot(ct, g["reference"][sel, i] * 1e3, label="reference", lw=1.2)
        a.plot(ct, g["position"][sel, i] * 1e3, label="measured (bus)", lw=1.0)
        if truth is not None:
            a.plot(ct, truth[:, i] * 1e3, label="plant (true)", lw=0.8, ls="--")
        a.set_ylabel(f"{name} y (mm)")
        a.grid(alpha=0.3)
        e = g["error"][sel, i] * 1e3
        ax[i, 1].plot(ct, e, lw=0.8, color="C3")
        rms = float(np.sqrt(np.mean(e**2)))
        ax[i, 1].set_ylabel(f"{name} error (mm)")
        ax[i, 1].set_title(f"RMSE {rms:.3f} mm, MAXE {float(np.max(np.abs(e))):.3f} mm", fontsize=9)
        ax[i, 1].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    for a in ax[-1]:
        a.set_xlabel("cycle time (s)")
    info = rec.info.get("gateway", {})
    fig.suptitle(f"{rec.machine}: {info.get('run', {}).get('scenario', '')} "
                 f"{info.get('config', {}).get('controller', '')} — tracking ({Path(rec.path).name})")
    fig.tight_layout()
    f = out_dir / f"{stem}-tracking.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)

    fig, ax = plt.subplots(3, 1, figsize=(13, 8), sharex=True)
    for i, name in enumerate(names):
        ax[i].plot(ct, g["command"][sel, i], label="valve command", lw=1.0)
        ax[i].plot(ct, g["feedforward"][sel, i], label="feedforward", lw=0.8)
        ax[i].plot(ct, g["feedback"][sel, i], label="feedback", lw=0.8)
        ax[i].set_ylabel(f"{name} (normalised)")
        ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[-1].set_xlabel("cycle time (s)")
    fig.tight_layout()
    f = out_dir / f"{stem}-commands.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)

    fig, ax = plt.subplots(1, 2, figsize=(13, 4))
    ax[0].plot(g["t"], g["compute"] * 1e6, lw=0.5)
    ax[0].set_xlabel("t (s)")
    ax[0].set_ylabel("tick compute (us)")
    ax[0].grid(alpha=0.3)
    realtime = info.get("run", {}).get("mode") == "realtime"
    if g["wake"].size > 1 and realtime:
        period = info.get("config", {}).get("period_s") or 0.001
        jit = np.abs(np.diff(g["wake"]) - period) * 1e6
        ax[1].hist(jit, bins=100, log=True)
        ax[1].set_xlabel("period jitter |T_k - T| (us)")
        ax[1].set_ylabel("ticks")
    else:
        ax[1].text(0.5, 0.5, "lockstep: simulated time, no period jitter", ha="center", va="center")
        ax[1].set_axis_off()
    fig.tight_layout()
    f = out_dir / f"{stem}-loop.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)
    return files


def main(args) -> int:
    try:
        rec = load(args.file)
    except Exception as exc:  # noqa: BLE001 - whatever the MCAP reader says of a file it cannot read
        print(f"exhil report: {args.file}: not a recording exhil report can read: "
              f"{' '.join(str(exc).split())[:200] or type(exc).__name__}", file=sys.stderr)
        return 2
    try:
        result = report(rec, args.cycle)
    except ValueError as exc:
        print(f"exhil report: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(format_table(result, f"{(result['scenario'] or '?').upper()} with {result['controller']} over "
                               f"{result['bus']['interface']}:{result['bus']['channel']} ({result['mode']}), "
                               f"from {args.file}"))
    loop = result["loop"]
    c = loop["compute_us"]
    print()
    print(f"loop: {loop['ticks']} ticks, compute p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us, overruns {loop['overruns']}")
    if "jitter_us" in loop:
        j = loop["jitter_us"]
        print(f"period jitter |T - 1 ms|: p50 {j['p50']:.0f} us, p99 {j['p99']:.0f} us, p99.9 {j['p999']:.0f} us")
    tel = loop["telemetry"]
    print(f"telemetry: {tel['rows']} ticks recorded, {tel['lost_rows']} lost, dropped at source {tel['source_dropped']}")
    faults = loop.get("faults") or {}
    if faults.get("latched", "NONE") != "NONE":
        print(f"fault latched: {faults['latched']}: {faults.get('reason', '')}")
    if not args.no_plots:
        out_dir = Path(args.plots) if args.plots else Path(args.file).resolve().parent
        try:
            for f in plots(rec, out_dir, Path(args.file).stem, args.cycle):
                print(f"plot: {f}")
        except ImportError as exc:
            print(f"exhil report: no plots ({exc}); pip install matplotlib", file=sys.stderr)
    if args.json:
        from exhil.running.run_result import write_json
        write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0
