"""How soon an E-stop leaves a long-open client: `python -m exhil.benchmarks.estop [--open-for 120] [--repeat 5]`.

A benchmark, not a test (hil_tests/test_requests.py checks the order with a bound far from both figures).
Over udp_multicast on a group of its own: a traffic process sends what a running bench puts on the bus
(three position frames a millisecond, the ECU's and the gateway's status every 10 ms), an EcuClient is
opened and left unread for `--open-for` s (its socket fills up, as a terminal's that has been open for
minutes), then `request("estop")` is called; a listener process stamps the E-stop frame with the
kernel's receive time. The figure is that time minus the wall-clock time of the call: how long the
E-stop took to leave. The same is measured for the order the client used before (drain the receive
buffer, then send) on the same backlog, for comparison. No ECU answers: the request's wait is short,
and only the frame's departure is measured.

Prints the median and the worst of the repetitions for both, the backlog the client held (bytes in its
socket), and one line per repetition; `--json F` writes them.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import statistics
import sys
import time


def _traffic(channel: str, port: int, stop) -> None:
    """What a running bench sends, at its rates (frames of the contract, by role)."""
    from dbc.codec import BusContract
    from exhil_lib.busio import open_bus
    from exhil_lib.frames import CanFrame
    from exhil_lib.profile import BusSpec, load_profile
    profile = load_profile("bench").with_bus(BusSpec.parse(f"udp_multicast:{channel}:{port}"))
    contract = BusContract.from_profile(profile)
    bus = open_bus(profile.bus)
    pos = [contract.encode_roles({f"{j}.position": 0.1, f"{j}.sensor_status": 0}, CanFrame.build)[0] for j in ("boom", "arm", "bucket")]
    ecu = contract.encode_roles({"ecu.mode": 0}, CanFrame.build)[0]
    gw = contract.encode_roles({"gateway.state": 1}, CanFrame.build)[0]
    k = 0
    next_t = time.monotonic()
    try:
        while not stop.is_set():
            for m in pos:
                bus.send(m)
            if k % 10 == 0:
                bus.send(ecu)
                bus.send(gw)
            k += 1
            next_t += 0.001
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:
                next_t = time.monotonic()          # fell behind: no burst
    finally:
        bus.shutdown()


def _listener(channel: str, port: int, request_id: int, out, ready, stop) -> None:
    """The kernel receive time of every request frame on the group."""
    import can
    bus = can.Bus(interface="udp_multicast", channel=channel, port=port)
    ready.set()
    try:
        while not stop.is_set():
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id == request_id:
                out.put(m.timestamp)
    finally:
        bus.shutdown()


def measure(open_for: float, repeat: int, channel: str, port: int) -> dict:
    from dbc.codec import BusContract
    from ecu_sim.client import EcuClient
    from exhil_lib.profile import BusSpec, load_profile
    profile = load_profile("bench").with_bus(BusSpec.parse(f"udp_multicast:{channel}:{port}"))
    request_id = BusContract.from_profile(profile).frame_id("bench.request")
    ctx = mp.get_context("spawn")
    stop, ready, stamps = ctx.Event(), ctx.Event(), ctx.Queue()
    listener = ctx.Process(target=_listener, args=(channel, port, request_id, stamps, ready, stop), daemon=True)
    traffic = ctx.Process(target=_traffic, args=(channel, port, stop), daemon=True)
    listener.start()
    ready.wait(30)
    traffic.start()
    rows = []
    try:
        for k in range(repeat):
            for order in ("send first (now)", "drain first (before)"):
                client = EcuClient(profile)
                try:
                    time.sleep(open_for)                   # open, unread: its socket fills up
                    backlog = _queued(client.bus)
                    t_call = time.time()
                    if order.startswith("send"):
                        client.request("estop", wait=0.05)
                    else:
                        client._discard_backlog()
                        client.send("estop")
                    stamp = stamps.get(timeout=10)
                finally:
                    client.close()
                rows.append({"repetition": k, "order": order, "leaves_ms": (stamp - t_call) * 1000,
                             "backlog_bytes": backlog})
                print(f"  {order:22s} repetition {k}: E-stop left {rows[-1]['leaves_ms']:7.2f} ms after the call "
                      f"(its socket held {backlog} bytes)", flush=True)
    finally:
        stop.set()
        traffic.join(10)
        listener.join(10)
    out = {"open_for_s": open_for, "repeat": repeat, "rows": rows}
    for order in ("send first (now)", "drain first (before)"):
        v = [r["leaves_ms"] for r in rows if r["order"] == order]
        out[order] = {"median_ms": statistics.median(v), "max_ms": max(v)}
    return out


def _queued(bus) -> int | None:
    """Bytes waiting on a udp_multicast bus's socket, as the kernel accounts them (/proc/net/udp's
    rx_queue; FIONREAD gives the first datagram's size only)."""
    try:
        fd = bus.fileno()                      # python-can's public fileno(): the bus's socket
        sock = socket.socket(fileno=os.dup(fd))
    except (OSError, NotImplementedError, ValueError):
        return None
    with sock:
        port = sock.getsockname()[1]
    inode = os.fstat(fd).st_ino
    try:
        with open("/proc/net/udp") as f:
            for line in f.readlines()[1:]:
                parts = line.split()
                if int(parts[1].split(":")[1], 16) == port and int(parts[9]) == inode:
                    return int(parts[4].split(":")[1], 16)      # bytes queued (rx_queue)
    except OSError:
        return None
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m exhil.benchmarks.estop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--open-for", type=float, default=120.0, help="s the client stays open, unread (default 120)")
    p.add_argument("--repeat", type=int, default=3, help="repetitions of each order (default 3)")
    p.add_argument("--group", default="239.74.163.77:43977", help="udp_multicast GROUP:PORT of its own")
    p.add_argument("--json", help="write the figures as JSON")
    args = p.parse_args(argv)
    channel, _, port = args.group.partition(":")
    out = measure(args.open_for, args.repeat, channel, int(port or 43977))
    for order in ("send first (now)", "drain first (before)"):
        f = out[order]
        print(f"{order:22s}: the E-stop leaves {f['median_ms']:.2f} ms after the call (median of {args.repeat}), "
              f"{f['max_ms']:.2f} ms at worst, after {args.open_for:.0f} s open")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
