"""The gateway's own account of itself, for the shell, telemetry and the operator (never on the tick's
path): its status and configuration as telemetry shows them, its report of a run, and why a run has no
result. GatewayNode offers these as its methods."""

from __future__ import annotations

import math

from gateway.supervisor import Fault


def status(gw) -> dict:
    """The gateway's state, as its telemetry status shows it (ecu_mode: the ecu.mode value)."""
    sup, seq, meas = gw.supervisor, gw.sequencer, gw.measurements
    return {"state": gw.state, "phase": seq.phase,
            "fault": {"code": int(sup.fault), "name": sup.fault.name, "joint": sup.fault_joint,
                      "reason": sup.fault_reason},
            "ecu_mode": meas.ecu_mode, "ecu_enable": bool(meas.ecu_enable),
            "cycle": {"seq": gw.interlock.cycle_seq, "start": seq.cycle_start, "done": bool(seq.cycle_done),
                      "aborted": seq.cycle_aborted},
            "armed": gw.interlock.armed, "driving": bool(gw.command.driving),
            "tick": gw.tick, "overruns": int(gw.overruns)}


def config(gw) -> dict:
    """What the gateway is configured to do (static: telemetry's `info`)."""
    gains = gw.controller.gains
    return {"controller": getattr(gw.controller, "name", None),
            "gains": gains.get("source") if isinstance(gains, dict) else None,
            "period_s": gw.period, "profile": getattr(gw.profile, "name", None),
            "bus": {"interface": gw.profile.bus.interface, "channel": gw.profile.bus.channel},
            "cycle": {"samples": int(gw.table.n), "duration_s": float(gw.table.duration)},
            "start_delay_s": gw.start_delay}


def report(gw, clock) -> dict:
    """The gateway's own account of a run: phase, supervisor history, loop figures."""
    seq = gw.sequencer
    return {"phase": seq.phase, "cycle_aborted": seq.cycle_aborted, "cycle_done": seq.cycle_done,
            "armed": gw.interlock.armed, "cycle_seq": gw.interlock.cycle_seq,
            "state": gw.state, "loop": gw.loop_summary(clock)}


def why_no_result(gw) -> str | None:
    """None when a dig cycle ran to its end; otherwise, in one line, why there is no result."""
    seq, meas = gw.sequencer, gw.measurements
    if seq.cycle_done and not seq.cycle_aborted:
        return None
    if seq.cycle_aborted:
        return f"the dig cycle was aborted: {seq.cycle_aborted}"
    sup = gw.supervisor
    if sup.fault is not Fault.NONE:
        return f"the dig cycle never started: {sup.fault.name}: {sup.fault_reason}"
    if seq.moving:
        return (f"the dig cycle did not finish ({seq.phase}, {gw.record.samples} of {gw.table.n} "
                "samples)")
    if not sup.all_positions_seen:
        return "the dig cycle never started: no position frames from every sensor"
    if meas.ecu_time == -math.inf:
        return "the dig cycle never started: no ECU status on the bus"
    if meas.ecu_mode != gw.inputs.ecu_auto or not meas.ecu_enable:
        return "the dig cycle never started: the ECU never enabled the valves (not in AUTO)"
    return "the dig cycle never started: no START from the ECU (exhil ecu start)"


def metrics(gw) -> dict:
    """RMSE and MAXE of the cycle recorded (why_no_result() says whether it is a whole cycle)."""
    m = gw.record.metrics()
    if m is None:
        raise RuntimeError(gw.why_no_result() or "no dig cycle recorded")
    return m


def loop_summary(gw, clock) -> dict:
    """The loop's figures (ticks, compute and latency percentiles, frames, overruns) and the faults."""
    out = gw.stats.summary(clock, gw.inbox, gw.frames_out, gw.send_errors)
    out["faults"] = gw.supervisor.history_summary()
    return out


def recording(gw) -> dict:
    """The cycle as the gateway saw it: per tick reference, measured position and command."""
    return gw.record.as_dict()
