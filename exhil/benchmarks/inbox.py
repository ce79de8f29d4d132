"""What the node's inbox costs per frame it reads: `python -m exhil.benchmarks.inbox`.

On each bus (the embedded bus, udp_multicast on a group of its own): a second socket sends a batch of
the gateway's own position frames (the bench profile's, encoded beforehand), then the receiving node's
inbox (exhil_lib/busio.py `Inbox.drain`) reads the batch, each frame handed to a route that does
nothing (what remains is the inbox's own cost: taking the frame off the bus, its filter check, the
routing). Beside it, python-can alone: `bus.recv(0)` over the next batch, and the inbox's cost over it
(batch by batch: the host's drift cancels). Medians over the batches, in µs per frame, with the garbage
collector off as in the nodes' loops. Run it in a network namespace of
its own or on a quiet host: other traffic on the group counts.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time

BATCH = 200        # frames: what a 1 MB receive buffer holds many times over, and under Inbox.max_frames


def _frames(contract, n: int) -> list:
    from exhil_lib.frames import CanFrame
    from exhil_lib.machine import JOINTS
    out = []
    for k in range(n):
        j = JOINTS[k % len(JOINTS)]
        out += contract.encode_roles({f"{j}.position": 0.3 + 1e-6 * k}, CanFrame.build)
    return out[:n]


def measure(bus_text: str, batches: int = 300, batch: int = BATCH) -> dict:
    from dbc.codec import BusContract
    from exhil_lib.busio import Inbox, open_bus
    from exhil_lib.machine import JOINTS
    from exhil_lib.profile import BusSpec, load_profile
    spec = BusSpec.parse(bus_text)
    profile = load_profile("bench").with_bus(spec)
    contract = BusContract.from_profile(profile)
    rx, tx = open_bus(spec), open_bus(spec)
    frames = _frames(contract, batch)
    inbox = Inbox(rx, contract, lambda frame, msg, now: None, max_frames_per_drain=batch)
    for j in JOINTS:
        inbox.route(contract.codec_for_role(f"{j}.position"), lambda msg, now: None)
    clock = time.perf_counter
    inbox_us, recv_us, lost = [], [], 0

    def send_batch() -> None:
        for msg in frames:
            tx.send(msg, 0.01)
        while tx.recv(0.0) is not None:     # udp_multicast hands the sender its own frames back
            pass

    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for b in range(batches):
            send_batch()
            t0 = clock()
            n = inbox.drain(0.0)
            inbox_us.append((clock() - t0) / max(n, 1) * 1e6)
            lost += batch - n
            send_batch()
            t0 = clock()
            n = 0
            while rx.recv(0.0) is not None:
                n += 1
            recv_us.append((clock() - t0) / max(n, 1) * 1e6)
            lost += batch - n
    finally:
        if was_enabled:
            gc.enable()
        rx.shutdown()
        tx.shutdown()
    return {"bus": bus_text, "batch": batch, "batches": batches, "frames_lost": lost,
            "inbox_drain_us_per_frame": statistics.median(inbox_us),
            "python_can_recv_us_per_frame": statistics.median(recv_us),
            # each batch against the recv batch right after it: the host's drift (the socket's cost
            # changes by x2 within minutes here) cancels
            "inbox_over_recv_us_per_frame": statistics.median(a - b for a, b in zip(inbox_us, recv_us))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exhil.benchmarks.inbox", description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", default=f"239.74.163.{60 + os.getpid() % 30}:{43160 + os.getpid() % 30}",
                    help="udp_multicast GROUP:PORT of its own")
    ap.add_argument("--batches", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3, help="rounds, the buses alternating")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    buses = [f"embedded:bench-inbox-{os.getpid()}", f"udp_multicast:{args.group}"]
    rounds = []
    for r in range(args.repeat):
        for bus in (buses if r % 2 == 0 else buses[::-1]):
            row = measure(bus, args.batches)
            rounds.append(row)
            print(f"{bus:<40} inbox {row['inbox_drain_us_per_frame']:6.2f} us/frame, python-can recv alone "
                  f"{row['python_can_recv_us_per_frame']:6.2f} us/frame, inbox over recv "
                  f"{row['inbox_over_recv_us_per_frame']:+.2f} us/frame ({row['frames_lost']} frames lost)",
                  flush=True)
    summary = {}
    for bus in buses:
        rows = [r for r in rounds if r["bus"] == bus]
        summary[bus.split(":")[0]] = {k: statistics.median(r[k] for r in rows)
                                      for k in ("inbox_drain_us_per_frame", "python_can_recv_us_per_frame",
                                                "inbox_over_recv_us_per_frame")}
    for name, s in summary.items():
        print(f"median of {args.repeat}: {name:<14} inbox {s['inbox_drain_us_per_frame']:.2f} us/frame, "
              f"python-can recv {s['python_can_recv_us_per_frame']:.2f} us/frame, inbox over recv "
              f"{s['inbox_over_recv_us_per_frame']:+.2f} us/frame")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rounds": rounds, "median": summary}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
