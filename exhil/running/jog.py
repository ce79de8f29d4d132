"""`exhil jog`: bring-up, one cylinder, a small bounded command, a dead man's handle on the terminal."""

from __future__ import annotations

import sys
import time

from exhil.running.run_result import live_view


def jog(args, cfg, profile) -> int:
    """`exhil jog` (args: its parsed request; cfg checked into profile, on a bus that crosses processes):
    the request run against the machine's ECU enable, and what it moved."""
    from exhil_lib.clock import RealTimeClock
    from exhil.running.run import GATEWAY_READS, build_gateway, open_node_bus
    from gateway.jog import JogRequest
    where = f"--bus {profile.bus}" + (f" --profile {args.profile}" if args.profile else "")
    bus = open_node_bus(profile, GATEWAY_READS)
    state = {"enabled": False, "said": -10.0}

    def view(gw, t):
        # while the ECU has not enabled the gateway: what it says, every 5 s; a live line while it jogs
        if gw.drive.jog.started is None and not state["enabled"]:
            if t - state["said"] >= 5.0:
                from dbc.codec import choice_table
                modes = {v: k for k, v in choice_table(gw.contract, "ecu.mode").items()}
                heard = gw.measurements.ecu_mode is not None and gw.measurements.ecu_mode in modes
                print(f"  waiting for AUTO: " + (f"the ECU is in {modes[gw.measurements.ecu_mode]}" if heard else
                                                 "no ECU heard on the bus yet")
                      + f", {max(0.0, args.wait - t):.0f} s left", flush=True)
                state["said"] = t
            return
        live_view(gw, t)

    def stop():
        if gw.drive.jog.started is not None and not state["enabled"]:
            state["enabled"] = True
            print(f"ECU enabled: jogging {args.joint} at {gw.drive.jog.value:+.3f}", flush=True)
        return gw.supervisor.fault_code != 0           # a latched fault ends the jog at once

    try:
        gw = build_gateway(bus, profile, cfg)
        alive = None
        if args.deadman and sys.stdin.isatty():
            alive = _deadman_keyboard(args.deadman)
            print(f"hold Enter (repeatedly) to keep jogging; let go for {args.deadman} s and it stops", flush=True)
        gw.drive.jog = JogRequest(args.joint, args.command, args.duration, limit=args.limit, alive=alive)
        print(f"jog {args.joint} {gw.drive.jog.value:+.3f} for at most {gw.drive.jog.duration:g} s: waiting up to {args.wait:g} s "
              f"for the ECU's enable (AUTO). The ECU accepts AUTO only while it hears this gateway: switch it "
              f"now, from a second terminal (`exhil ecu auto {where}` on a bench, the machine's AUTO switch on "
              f"a machine)", flush=True)
        clock = RealTimeClock(profile.timing.period)
        gw.run(clock, until_cycle_done=False, max_time=args.duration + args.wait, stop=stop, every=view, every_s=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    j, sup = gw.drive.jog, gw.supervisor
    if sup.fault_code:
        print(f"jog stopped: fault {sup.fault.name} latched: {sup.fault_reason}. The valves are at neutral. Find the cause (`exhil preflight {where}`), "
              f"then jog again: a new jog starts with no fault; a gateway that keeps running clears a latched "
              f"fault only on an ECU reset (`exhil ecu reset {where}`)")
        return 1
    if j.started is None:
        print(f"jog did not run: no enable from the ECU within {args.wait:g} s (is it in AUTO? `exhil ecu status "
              f"{where}`; switch it with `exhil ecu auto {where}` while the jog waits)")
        return 1
    summary = (f"jog {args.joint} at {j.value:+.3f} stopped: {j.why}; it drove {j.elapsed:.2f} s and the "
               f"{args.joint} cylinder moved {j.moved * 1000:+.2f} mm ({j.start_position * 1000:.2f} -> "
               f"{j.position * 1000:.2f} mm)")
    print(summary)
    d = profile.valves[args.joint].deadband
    if d > 0:
        from gateway.feedforward import ValveOutputStage
        u = [0.0, 0.0, 0.0]
        u[j.index] = j.value
        on_bus = float(ValveOutputStage(profile.valves).apply(u, [0.0, 0.0, 0.0])[j.index])
        print(f"on the bus the command was {on_bus:+.3f}, not {j.value:+.3f}: the valve stage adds its dead-band "
              f"compensation, (1 - d) u + d tanh(u / (d / 4)) with d = {d:g} (deadband in [valves.{args.joint}] "
              f"of profile {profile.name}), so that the spool opens as far as a valve without a dead zone would")
    return 0


def _deadman_keyboard(timeout: float):
    """A dead man's handle on the terminal: alive while Enter was pressed within `timeout` s."""
    import select
    import threading
    last = [time.monotonic()]

    def reader():
        while True:
            r, _, _ = select.select([sys.stdin], [], [], 0.1)
            if r:
                sys.stdin.readline()
                last[0] = time.monotonic()
    threading.Thread(target=reader, daemon=True).start()
    return lambda: time.monotonic() - last[0] <= timeout
