"""`exhil replay LOG`: feed a recorded gateway log back through the gateway, offline, deterministically.

The log (exhil/judging/framelog.py) holds, in the gateway's own order, every frame it handled (Rx) and sent
(Tx), stamped with the gateway's clock. A tick is the Rx frames up to the gateway's next group of
Tx frames. The replay builds the same gateway from the log's sidecar: the same profile, controller,
gains and scenario. It hands each tick's frames to it at the same clock times, and compares the frames
it would send with the ones it sent, byte for byte.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import can

from exhil_lib.errors import BadValue, NotFound
from exhil.judging.framelog import read_log, read_sidecar


@dataclass
class ReplayResult:
    ticks: int
    frames_compared: int
    mismatches: list[dict]
    first_mismatch_tick: int | None
    tick_p50_us: float | None = None    # a tick's median cost here: handling its frames + GatewayNode.step

    @property
    def identical(self) -> bool:
        return not self.mismatches


def _runs(frames: list[can.Message]):
    """The log as (rx frames, run of tx frames) pairs, in order."""
    rx, tx = [], []
    for msg in frames:
        if msg.is_rx:
            if tx:
                yield rx, tx
                rx, tx = [], []
            rx.append(msg)
        else:
            tx.append(msg)
    if rx or tx:
        yield rx, tx


def replay(path, *, limit_ticks: int | None = None) -> ReplayResult:
    from exhil.running.run import RunConfig, build_gateway
    from exhil_lib.profile import BusSpec, Timing, load_profile
    frames, meta = read_log(path)
    if not meta:
        raise NotFound(f"{path}.json (the log's sidecar) is missing: replay needs the gateway's settings")
    read_sidecar(path, for_replay=True)
    if isinstance(meta.get("frames"), int) and len(frames) < meta["frames"]:
        raise BadValue(f"{path}: cut short: it holds {len(frames)} of the {meta['frames']} frames its sidecar counts")
    profile = load_profile(meta["profile"])
    profile = dataclasses.replace(profile, timing=Timing(**meta["timing"]))
    profile = profile.with_bus(BusSpec.parse(f"virtual:replay-{uuid.uuid4().hex[:8]}"))
    cfg = RunConfig(scenario=meta["scenario"], controller=meta["controller"], gains=meta["gains"],
                    feedforward=meta["feedforward"])
    bus = can.Bus(interface="virtual", channel=profile.bus.channel)
    try:
        gw = build_gateway(bus, profile, cfg)
        period = profile.timing.period
        t0_stamp = frames[0].timestamp if frames else 0.0
        first_t = meta.get("first_t") or 0.0
        clock_offset = meta.get("clock_offset") or 0.0    # a real-time log: where the node's time 0 is

        def node_time(msg) -> float:
            # stamps are base + node time (+ clock_offset), and node times are on the k * period grid
            return round((msg.timestamp - t0_stamp + first_t - clock_offset) / period) * period

        produced: list[can.Message] = []
        gw.send = lambda msg: produced.append(msg) or True    # nothing leaves: collect what would be sent
        valve_ids = {c.frame_id for c, _, _ in gw.outputs.valve_frames}
        if not any(not m.is_rx and m.arbitration_id in valve_ids for m in frames):
            raise BadValue(f"{path}: no tick of the gateway in it (no valve command frame it sent): not a log "
                           f"written by `exhil run --log` or `exhil gateway --log`")
        overruns = {int(k): int(v) for k, v in meta.get("overrun_log", [])}
        mismatches, compared, ticks = [], 0, 0
        # the log's own count of ticks: what follows the last one is the gateway's goodbye (its last
        # status and a neutral valve frame, sent on the way out, not by a tick)
        logged = meta.get("ticks")
        limit = min(x for x in (limit_ticks, logged) if x is not None) if (limit_ticks, logged) != (None, None) else None
        tick_s, clock = [], time.perf_counter
        for rx, tx in _runs(frames):
            if limit is not None and ticks >= limit:
                break
            t_rx = clock()
            for msg in rx:
                gw.inbox.handle(msg, node_time(msg))
            if not tx:
                break                                          # the log ended inside a tick
            produced.clear()
            if any(m.arbitration_id in valve_ids for m in tx):  # a tick: its output ends with the valves
                if gw._tick in overruns:
                    gw.overruns = overruns[gw._tick]
                gw.step(node_time(tx[0]))
                tick_s.append(clock() - t_rx)                  # the gateway alone: no peer in this process
                ticks += 1
            else:                                              # announcements before the first tick
                for _ in tx:
                    gw.start()
            for want, got in zip(tx, produced):
                if want.arbitration_id != got.arbitration_id:
                    mismatches.append({"tick": ticks, "logged_id": want.arbitration_id, "replayed_id": got.arbitration_id})
                elif want.arbitration_id in valve_ids:
                    # the commands, bit for bit (the status frames also carry the measured compute
                    # time of the tick, which no replay can reproduce)
                    compared += 1
                    if bytes(want.data) != bytes(got.data):
                        mismatches.append({"tick": ticks, "id": want.arbitration_id, "logged": bytes(want.data).hex(),
                                           "replayed": bytes(got.data).hex()})
            if limit is not None and ticks == limit and any(m.arbitration_id in valve_ids for m in tx):
                tx = tx[:len(produced)]                        # the last tick, then the goodbye frames
            if len(tx) != len(produced):
                mismatches.append({"tick": ticks, "logged_frames": len(tx), "replayed_frames": len(produced)})
        first = mismatches[0]["tick"] if mismatches else None
        return ReplayResult(ticks, compared, mismatches[:50], first,
                            statistics.median(tick_s) * 1e6 if tick_s else None)
    finally:
        bus.shutdown()


def main(args) -> int:
    r = replay(args.log)
    print(f"replayed {r.ticks} ticks of {args.log}: {r.frames_compared} valve command frames compared, "
          f"{len(r.mismatches)} mismatches")
    if r.identical:
        print("the replayed gateway sent the recorded commands bit for bit")
    else:
        print(f"first mismatch at tick {r.first_mismatch_tick}: {r.mismatches[0]}")
    if args.json:
        Path(args.json).write_text(json.dumps(dataclasses.asdict(r) | {"identical": r.identical}, indent=2) + "\n")
    return 0 if r.identical else 1
