"""What a lockstep tick on the embedded bus costs at the least: its frames alone, through python-can.

    python -m exhil.benchmarks.lockstep_floor [--repeat 3] [--json F]

One S1 run in lockstep on the embedded bus (`run_embedded_lockstep`, the three nodes in one process, as
`exhil run`), with every frame each node sends recorded (its identifier and bytes, at which tick). Then,
on three fresh buses of the same kind and the same filters, the same frames replayed tick for tick: each
built (CanFrame.build from the recorded bytes), sent by its node's bus, and taken off every receiving
node's inbox and handed to a handler that does nothing. No node logic, no encoding, no decoding, no
control: what any design that keeps real python-can frames between the three nodes pays per tick.

It prints, per repetition and as medians: the lockstep tick (wall time / ticks), the frames' floor per
tick, and the floor as a share of the tick. A lockstep run cannot get faster than tick / floor times
while its frames go through python-can (issue 24 asks for 2x: that needs the floor below half the tick).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from exhil.running.run import (ECU_READS, GATEWAY_READS, PLANT_READS, RunConfig, _embedded_channel,
                               open_node_bus, resolve_profile, run_embedded_lockstep)


def record_run(cfg: RunConfig, profile) -> tuple[float, int, list]:
    """One lockstep run: (wall s, ticks, [(tick, node index, id, extended, bytes)] in the order sent)."""
    sent, tick = [], [0]

    def on_start(plant, ecu, gateway):
        for index, node in enumerate((plant, ecu, gateway)):
            send = node.send             # every frame a node sends in its loop goes through its send

            def recording(msg, _send=send, _index=index):
                sent.append((tick[0], _index, msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))
                return _send(msg)
            node.send = recording

    def on_tick(t, plant, ecu, gateway):
        tick[0] += 1

    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, profile, on_start=on_start, on_tick=on_tick)
    sent_by_nodes = gateway.frames_out + nodes["plant"].frames_out + nodes["ecu"].frames_out
    if len(sent) < sent_by_nodes:
        print(f"  ({sent_by_nodes - len(sent)} of the {sent_by_nodes} frames the nodes sent went past their "
              f"send(): not replayed)", flush=True)
    return wall, tick[0], sent


def replay(profile, frames: list, ticks: int) -> float:
    """The recorded frames sent and taken off the three nodes' buses, tick for tick: wall s."""
    from dbc.codec import BusContract
    from exhil_lib.busio import Inbox
    from exhil_lib.frames import CanFrame
    from exhil_lib.node_runtime import frozen_heap
    profile = _embedded_channel(profile)
    contract = BusContract.from_profile(profile)
    buses = [open_node_bus(profile, r, contract) for r in (PLANT_READS, ECU_READS, GATEWAY_READS)]
    try:
        taken = [0]

        def handler(msg, now):
            taken[0] += 1
        inboxes = [Inbox(b, contract, lambda frame, msg, now: handler(msg, now)) for b in buses]
        for inbox in inboxes:
            for codec in contract.codecs.values():
                inbox.route(codec, handler)
        by_tick: list[list] = [[] for _ in range(ticks + 1)]
        for k, node, frame_id, ext, data in frames:
            by_tick[min(k, ticks)].append((buses[node].send, frame_id, ext, data))
        build = CanFrame.build
        with frozen_heap():
            t0 = time.perf_counter()
            for k, row in enumerate(by_tick):
                now = k * 0.001
                for send, frame_id, ext, data in row:
                    send(build(frame_id, bytearray(data), ext), 0.1)
                for inbox in inboxes:
                    inbox.drain(now)
            return time.perf_counter() - t0
    finally:
        for b in buses:
            b.shutdown()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exhil.benchmarks.lockstep_floor", description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="write the figures as JSON")
    args = ap.parse_args(argv)
    cfg = RunConfig()
    profile = resolve_profile(cfg)
    reps = []
    for r in range(args.repeat):
        wall, ticks, frames = record_run(cfg, profile)
        floor = replay(profile, frames, ticks)
        rep = {"ticks": ticks, "frames_sent_per_tick": len(frames) / ticks, "tick_us": 1e6 * wall / ticks,
               "floor_us": 1e6 * floor / ticks, "speed_x_realtime": ticks * profile.timing.period / wall}
        rep["floor_share"] = rep["floor_us"] / rep["tick_us"]
        reps.append(rep)
        print(f"repetition {r + 1}/{args.repeat}: lockstep tick {rep['tick_us']:.1f} us ({rep['speed_x_realtime']:.1f}x "
              f"real time), {rep['frames_sent_per_tick']:.2f} frames sent a tick; those frames alone through "
              f"python-can {rep['floor_us']:.1f} us a tick: {100 * rep['floor_share']:.0f} % of the tick", flush=True)
    med = {k: statistics.median(r[k] for r in reps) for k in reps[0]}
    print(f"median: tick {med['tick_us']:.1f} us, the frames' floor {med['floor_us']:.1f} us "
          f"({100 * med['floor_share']:.0f} %): lockstep on this bus can be at most {1 / med['floor_share']:.2f}x "
          f"as fast as today with the same frames", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"repetitions": reps, "median": med}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
