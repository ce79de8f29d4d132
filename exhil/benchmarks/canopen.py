"""What the CANopen profile costs the gateway's tick, against the bench profile: `python -m exhil.benchmarks.canopen`.

Per tick, on each profile's own machine traffic (averaged over a 20 ms window, so that the 10 ms and 20 ms
frames count at their rates), through the gateway node's own parts (exhil/running/run.py `build_gateway`):
- read: every frame the gateway receives, handed over as its inbox does (exhil_lib/busio.py): positions on
  their compiled fast paths (gateway/inputs.py: E2E counter where it has one, the Supervisor's checks),
  every other frame decoded by the contract; on the CANopen profile the heartbeats, EMCY and valve status
  words go to the device supervision (the machine adapter's `on_frame`, gateway/canopen_loop.py, from the
  node's inputs), which the tick then polls once (`before_verdict`), as the node does;
- write: the node's valve frames (gateway/outputs.py) on an embedded bus with one receiver (bench: one
  frame for the three spools; CANopen: one shared set-point RPDO and a SYNC; canopen-cyclic: three
  RPDOs), and the gateway status every 10 ms.
bench:   3 positions / ms, ECU status / 10 ms, 3 valve status / 20 ms in; 1 valve command frame / ms out.
CANopen: 3 position TPDOs / ms, ECU status / 10 ms, 3 valve status TPDOs / 20 ms, 6 heartbeats / 10 ms in;
         1 RPDO + SYNC / ms out (canopen-cyclic: 3 RPDOs, no SYNC).
The incoming frames of a block are encoded before it is timed (each with its next E2E counter). The
profiles are measured in alternating blocks (the machine's drift hits all alike); medians are printed.
`--full-tick` also runs S1 on the bench profile in lockstep and prints the gateway's whole median tick,
to state the difference as a share of it (the issue's budget: at most 10 % dearer).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import uuid

import can

from dbc.canopen_map import canopen_config
from dbc.codec import BusContract
from exhil.running.run import RunConfig, build_gateway
from exhil_lib.frames import CanFrame
from exhil_lib.machine import JOINTS
from exhil_lib.profile import load_profile

WINDOW = 20          # ticks: the 10 ms and 20 ms frames come at their rates within it


class _Traffic:
    """The frames a profile's machine sends the gateway, tick by tick (positions ramp slowly: plausible)."""

    def __init__(self, contract: BusContract, cfg):
        self.contract, self.cfg = contract, cfg
        self.positions = [0.31, 0.42, 0.23]

    def tick(self, k: int) -> list[can.Message]:
        c, cfg = self.contract, self.cfg
        frames = []
        for i, j in enumerate(JOINTS):
            values = {f"{j}.position": self.positions[i] + 1e-6 * k}
            if c.has_role(f"{j}.sensor_status"):
                values[f"{j}.sensor_status"] = 0
            frames += c.encode_roles(values, CanFrame.build)
        if k % 10 == 0:
            frames += c.encode_roles({"ecu.mode": 2, "ecu.enable": 1, "ecu.estop": 0, "ecu.gateway_alive": 1,
                                      "ecu.reset_seq": 0, "ecu.cycle_seq": 1}, CanFrame.build)
        if k % 20 == 5:
            for j in JOINTS:
                if cfg is None:
                    frames += c.encode_roles({f"{j}.valve_state": 0, f"{j}.spool_feedback": 0.1}, CanFrame.build)
                else:
                    frames += c.encode_roles({f"{j}.valve_status_word": 0x000F, f"{j}.spool_feedback": 0.1},
                                             CanFrame.build)
        if cfg is not None and k % 10 == 3:
            for n in cfg.nodes:
                frames += c.encode_roles({f"{n.name}.nmt_state": 5}, CanFrame.build)
        return frames


class _Gateway:
    """The read and write of one gateway tick, with the node's own inbox, inputs, supervisor and outputs,
    without the controller."""

    def __init__(self, profile_name: str):
        channel = f"bench-canopen-{uuid.uuid4().hex[:8]}"
        self.bus = can.Bus(interface="embedded", channel=channel)
        self.peer = can.Bus(interface="embedded", channel=channel)
        self.profile = load_profile(profile_name)
        self.node = build_gateway(self.bus, self.profile, RunConfig(profile=profile_name))
        self.contract = self.node.contract
        cfg = canopen_config(self.profile)
        # the node's own machine adapter (gateway/machine_adapter.py): its inputs hand it the device
        # frames, it sends the SYNC after the set points
        self.adapter = self.node.adapter
        self.traffic = _Traffic(self.contract, cfg)
        self.handle = self.node.inbox.handle          # what drain() does with each frame it takes
        self.command = [0.1, 0.1, 0.1]
        self.k = 0
        self.block: list[list[can.Message]] = []

    def prepare(self) -> None:
        """The next WINDOW ticks' incoming frames, encoded before they are timed."""
        self.block = [self.traffic.tick(self.k + i) for i in range(WINDOW)]

    def tick(self, frames: list[can.Message]) -> None:
        t = self.k * self.node.period
        node, handle = self.node, self.handle
        for msg in frames:
            handle(msg, t)
        self.adapter.before_verdict(t, node.supervisor)
        send = node.send
        for msg in node.outputs.valves(self.command):
            send(msg)
        self.adapter.after_commands(t, send)            # the SYNC, on a profile that has one
        if self.k % 10 == 0:
            for msg in node.outputs.status("ACTIVE", 0, 0, 1.0, 0, 20.0, 0):
                send(msg)
        self.k += 1

    def drain_peer(self) -> None:
        self.peer.discard_received()

    def close(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()


def measure(blocks: int = 300, profiles=("bench", "canopen", "canopen-cyclic")) -> dict:
    gws = {name: _Gateway(name) for name in profiles}
    per_tick = {name: [] for name in gws}
    clock = time.perf_counter
    order = list(gws)
    try:
        for b in range(blocks):
            for name in (order if b % 2 == 0 else order[::-1]):
                gw = gws[name]
                gw.prepare()
                t0 = clock()
                for frames in gw.block:
                    gw.tick(frames)
                per_tick[name].append((clock() - t0) / WINDOW)
                gw.drain_peer()
    finally:
        for gw in gws.values():
            gw.close()
    med = {name: statistics.median(v) * 1e6 for name, v in per_tick.items()}
    return {"frame_path_us": med, "difference_us": {n: med[n] - med["bench"] for n in med if n != "bench"},
            "ratio": {n: med[n] / med["bench"] for n in med if n != "bench"}, "blocks": blocks,
            "faults": {name: gw.node.supervisor.fault.name for name, gw in gws.items()},
            "unknown_frames": {name: gw.node.inbox.unknown_frames for name, gw in gws.items()}}


def full_tick_us() -> float:
    """The gateway's whole median tick on the bench profile, S1 in lockstep on the embedded bus."""
    import numpy as np
    from exhil.running.run import resolve_profile, run_embedded_lockstep
    cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile="bench")
    gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg))
    n = gateway.stats.n
    return float(np.median(gateway.stats.compute[:n])) * 1e6


def whole_tick_against_bench(profile_name: str, repeat: int = 3, progress=print) -> dict:
    """The gateway's whole median tick (read, supervise, control, write: GatewayNode.step) in S1 lockstep
    runs on the embedded bus, on the bench profile and on `profile_name`, in alternation (the machine's
    drift hits both alike); the ratio of the medians over the repetitions is the issue's figure (<= 1.10)."""
    import numpy as np
    from exhil.running.run import resolve_profile, run_embedded_lockstep
    ticks: dict[str, list[float]] = {"bench": [], profile_name: []}
    for r in range(repeat):
        for name in (("bench", profile_name) if r % 2 == 0 else (profile_name, "bench")):
            cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile=name)
            gateway, *_ = run_embedded_lockstep(cfg, resolve_profile(cfg))
            n = gateway.stats.n
            ticks[name].append(float(np.median(gateway.stats.compute[:n])) * 1e6)
            progress(f"  {name:<15} whole gateway tick p50 {ticks[name][-1]:6.1f} us")
    med = {name: statistics.median(v) for name, v in ticks.items()}
    return {"tick_p50_us": ticks, "median_us": med, "ratio": med[profile_name] / med["bench"], "repeat": repeat}


def gateway_alone_against_bench(profile_name: str, pairs: int = 9, progress=print) -> dict:
    """The gateway's tick with no peer in its process: S1 logged once on each profile (lockstep, embedded
    bus), then replayed (exhil/judging/replay.py: each tick's frames handed to a fresh gateway, then its step)
    alternately, bench then `profile_name`, `pairs` times. In the one-process lockstep run the emulated
    CANopen devices (pure Python, between the gateway's ticks) also slow the gateway's own code down,
    the controller's update as much as the CANopen parts; here only the gateway runs. This VM switches
    between a fast and a slow mode for seconds at a time, so the figure is the median of the pairs'
    ratios (a pair runs within seconds), with the medians and minima beside it."""
    import tempfile
    from pathlib import Path

    from exhil.judging.replay import replay
    from exhil.running.run import resolve_profile, run_embedded_lockstep
    with tempfile.TemporaryDirectory() as tmp:
        logs = {}
        for name in ("bench", profile_name):
            logs[name] = str(Path(tmp) / f"{name}.log")
            cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile=name, log=[logs[name]])
            run_embedded_lockstep(cfg, resolve_profile(cfg))
        ticks: dict[str, list[float]] = {"bench": [], profile_name: []}
        ratios = []
        for _ in range(pairs):
            for name in ("bench", profile_name):
                r = replay(logs[name])
                if not r.identical:
                    raise RuntimeError(f"the replay of {name} differs from its run: {r.mismatches[0]}")
                ticks[name].append(r.tick_p50_us)
            ratios.append(ticks[profile_name][-1] / ticks["bench"][-1])
            progress(f"  bench {ticks['bench'][-1]:6.1f} us, {profile_name} {ticks[profile_name][-1]:6.1f} us: "
                     f"x{ratios[-1]:.3f}")
    return {"tick_p50_us": ticks, "median_us": {k: statistics.median(v) for k, v in ticks.items()},
            "min_us": {k: min(v) for k, v in ticks.items()}, "pair_ratios": ratios,
            "ratio": statistics.median(ratios), "pairs": pairs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exhil.benchmarks.canopen", description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=300, help="blocks of 20 ticks per profile")
    ap.add_argument("--full-tick", action="store_true", help="also run S1 (bench, lockstep) for the whole tick's median")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    out = measure(args.blocks)
    med = out["frame_path_us"]
    print(f"gateway frame path per tick (read + supervise frames + write), median of {args.blocks} blocks of {WINDOW} ticks:")
    print(f"  {'bench':<15}{med['bench']:7.1f} us")
    for n, d in out["difference_us"].items():
        print(f"  {n:<15}{med[n]:7.1f} us   ({d:+.1f} us, x{out['ratio'][n]:.2f})")
    print("  latched faults: " + ", ".join(f"{n} {f}" for n, f in out["faults"].items()))
    if args.full_tick:
        full = full_tick_us()
        out["bench_full_tick_us"] = full
        out["extra_share_of_bench_tick"] = {n: d / full for n, d in out["difference_us"].items()}
        print(f"  the bench gateway's whole tick (S1, lockstep): {full:.1f} us median; against it: " +
              ", ".join(f"{n} {100 * x:+.1f} %" for n, x in out["extra_share_of_bench_tick"].items()) +
              " (budget: +10 %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
