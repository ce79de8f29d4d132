"""What one python-can udp_multicast send costs, with 0, 1 and 3 receivers blocked in select() on the
group (each a process of its own), one frame a millisecond, the sender sleeping or spinning between.

    python -m exhil.benchmarks.udp_send [--channel 239.74.163.9] [--count 2000]

A receiver blocked on its socket is woken by each frame, inside the sender's send(): why only the gateway
waits on the bus between ticks (docs/performance.md). Run it in a network namespace of its own, or on a
quiet host: other traffic on the group counts.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np


def _receiver(channel: str, ready, stop) -> None:
    import can
    bus = can.Bus(interface="udp_multicast", channel=channel, receive_own_messages=False)
    ready.set()
    while not stop.is_set():
        bus.recv(0.1)
    bus.shutdown()


def measure(channel: str, receivers: int, spin: bool, count: int) -> dict:
    import can
    from can.interfaces.udp_multicast.utils import pack_message
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    readies = [ctx.Event() for _ in range(receivers)]
    procs = [ctx.Process(target=_receiver, args=(channel, r, stop)) for r in readies]
    for p in procs:
        p.start()
    for r in readies:
        r.wait(30)
    time.sleep(0.5)
    bus = can.Bus(interface="udp_multicast", channel=channel)
    msg = can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False)
    send, pack = np.zeros(count), np.zeros(count)
    deadline = time.perf_counter()
    try:
        for i in range(count):
            deadline += 0.001
            if spin:
                while time.perf_counter() < deadline:
                    pass
            else:
                d = deadline - time.perf_counter()
                if d > 0:
                    time.sleep(d)
            a = time.perf_counter()
            pack_message(msg)
            b = time.perf_counter()
            bus.send(msg)
            send[i], pack[i] = time.perf_counter() - b, b - a
    finally:
        stop.set()
        for p in procs:
            p.join(10)
        bus.shutdown()
    return {"receivers": receivers, "spin": spin, "send_p50_us": float(np.median(send) * 1e6),
            "send_p99_us": float(np.percentile(send, 99) * 1e6), "pack_p50_us": float(np.median(pack) * 1e6)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exhil.benchmarks.udp_send", description=__doc__.split("\n\n")[0])
    ap.add_argument("--channel", default="239.74.163.9")
    ap.add_argument("--count", type=int, default=2000)
    args = ap.parse_args(argv)
    for n in (0, 1, 3):
        for spin in (False, True):
            r = measure(args.channel, n, spin, args.count)
            print(f"receivers {n}, sender {'spinning' if spin else 'sleeping'}: send p50 {r['send_p50_us']:.1f} us, "
                  f"p99 {r['send_p99_us']:.1f} us; of which msgpack packing p50 {r['pack_p50_us']:.1f} us", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
