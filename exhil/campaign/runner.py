"""One campaign sample: a job (plain data, sent to a worker) and the run that turns it into a row.

    job = make_job(campaign, k, scenarios, gains, over_bus=False)    # on the client
    row = run_sample(job)                                            # on a worker, or here

A job carries everything its run needs (the scenario's content with the sample's [plant] values merged
in, the gain dict), so a worker on another machine needs only the installed package. The run is the
bus-free simulation (exhil.running.sim.simulate, which equals the lockstep run over the bus bit for bit), or with
over_bus the lockstep run over the embedded bus (exhil.running.run.run_embedded_lockstep).

A sample fails, with its reason, when
- its run raises (status "error": the exception), or
- the gateway's supervisor latched a fault (status "failed": its code and reason), over the bus or
  bus-free (exhil/running/sim.py runs the same supervisor and E2E counter check: a lost sensor frame under
  max_counter_delta = 1 is an E2E_SEQUENCE fault in both; the run stops there, and its metrics are those
  of the cycle up to the fault), or over the bus the cycle gave no result for another reason (the
  gateway's why_no_result), or
- checks on the run's own outputs fail: a non-finite position or command (bus-free), or a cylinder's
  MAXE over MAXE_LIMIT_MM.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import time

import numpy as np

from exhil_lib.machine import JOINTS

MAXE_LIMIT_MM = 10.0
METRICS = ("rmse_mm", "maxe_mm") + tuple(f"{j}_{m}" for j in JOINTS for m in ("rmse_mm", "maxe_mm"))


def base_scenarios(campaign) -> dict:
    """{name: content} of the campaign's scenarios, cut to its horizon, ready to travel."""
    from exhil.running.engine import shipped_scenario
    from exhil_lib.scenario import load_scenario
    from exhil.studies.tune import truncated_scenario

    out = {}
    for name in campaign.scenarios:
        sc = load_scenario(name)
        if campaign.horizon is not None:
            sc = truncated_scenario(sc, campaign.horizon, name)
        out[name] = shipped_scenario(sc)
    return out


def gain_dicts(campaign) -> dict:
    from gateway.controllers.base import load_gains

    out = {}
    for c in campaign.controllers:
        g = load_gains(campaign.gain_set(c))
        out[c] = {k: v for k, v in g.items() if k != "source"}
    return out


def sample_scenario(base: dict, sample, campaign_name: str) -> dict:
    """The scenario a sample runs: its scenario's content with the sample's [plant] values over the
    scenario's own (tables merge key by key, as a scenario's `base` does)."""
    from exhil_lib.layers import merge_tables

    out = dict(base)
    out["name"] = f"{base.get('name', sample.scenario)}-{campaign_name}-{sample.index}"
    out["plant"] = merge_tables(base.get("plant", {}), sample.plant)
    return out


def make_job(campaign, k: int, scenarios: dict, gains: dict, *, over_bus: bool = False) -> dict:
    s = campaign.sample(k)
    return {"sample": s.index, "draw": s.draw, "scenario": s.scenario, "controller": s.controller,
            "seed": s.seed, "values": s.values, "scenario_content": sample_scenario(scenarios[s.scenario], s, campaign.name),
            "gains": gains[s.controller], "feedforward": campaign.feedforward, "profile": campaign.profile,
            "over_bus": bool(over_bus)}


def run_config(job: dict, folder=None):
    """The RunConfig of a job, its scenario written to a file of this machine's (in `folder`, or in the
    shared temporary one: exhil.running.engine.scenario_file)."""
    from exhil.running.engine import scenario_file
    from exhil.running.run import RunConfig

    return RunConfig(scenario=scenario_file(job["scenario_content"], folder), controller=job["controller"],
                     gains=job["gains"], feedforward=job["feedforward"], profile=job["profile"])


def _metrics_row(m: dict) -> dict:
    row = {"rmse_mm": m["average"]["rmse_mm"], "maxe_mm": m["average"]["maxe_mm"]}
    for j in JOINTS:
        row[f"{j}_rmse_mm"] = m["joints"][j]["rmse_mm"]
        row[f"{j}_maxe_mm"] = m["joints"][j]["maxe_mm"]
    return row


def _judge(metrics: dict) -> str | None:
    worst = max(JOINTS, key=lambda j: metrics["joints"][j]["maxe_mm"]
                if math.isfinite(metrics["joints"][j]["maxe_mm"]) else math.inf)
    v = metrics["joints"][worst]["maxe_mm"]
    if not math.isfinite(v):
        return f"non-finite tracking error on {worst}"
    if v > MAXE_LIMIT_MM:
        return f"MAXE {v:.2f} mm on {worst} > {MAXE_LIMIT_MM:g} mm"
    return None


def fault_reason(code: str, reason: str, t: float) -> str:
    """A latched fault as a row's reason; its time, so that `exhil run --sample` can be checked against it."""
    return f"fault latched at t = {t:.3f} s: {code}: {reason}"


def run_sample(job: dict) -> dict:
    """The row of one sample: its identity, values, status, reason and metrics (mm), and how long it took."""
    t0 = time.perf_counter()
    row = {"sample": job["sample"], "draw": job["draw"], "scenario": job["scenario"],
           "controller": job["controller"], "seed": job.get("seed"), "mode": "bus" if job["over_bus"] else "sim",
           "status": "ok", "reason": ""}
    metrics = None
    folder = tempfile.TemporaryDirectory(prefix="exhil-sample-")    # the sample's scenario file, gone after
    try:
        cfg = run_config(job, folder.name)
        if job["over_bus"]:
            from exhil.running.run import resolve_profile, run_embedded_lockstep
            gateway, _, _, _ = run_embedded_lockstep(cfg, resolve_profile(cfg))
            sup, why = gateway.supervisor, gateway.why_no_result()
            if sup.fault_code:
                row["status"], row["reason"] = "failed", fault_reason(sup.fault.name, sup.fault_reason,
                                                                      sup.fault_time)
            elif why is not None:
                row["status"], row["reason"] = "failed", f"no result: {why}"
            if gateway.record.samples:
                metrics = gateway.metrics()
        else:
            from exhil.running.sim import simulate
            r = simulate(cfg)             # the gateway's own supervisor judges it, as over the bus
            metrics = r.metrics
            if r.fault is not None:
                row["status"], row["reason"] = "failed", fault_reason(r.fault["fault"], r.fault["reason"],
                                                                      r.fault["t"])
            elif not (np.all(np.isfinite(r.position)) and np.all(np.isfinite(r.command))):
                row["status"], row["reason"] = "failed", "non-finite position or command"
        if metrics is not None and row["status"] == "ok":
            why = _judge(metrics)
            if why:
                row["status"], row["reason"] = "failed", why
    except Exception as exc:  # noqa: BLE001 - a sample that raises is a failed sample, not a failed campaign
        row["status"], row["reason"] = "error", f"{type(exc).__name__}: {exc}"
    finally:
        folder.cleanup()
    row.update(_metrics_row(metrics) if metrics is not None else dict.fromkeys(METRICS, math.nan))
    row.update(job["values"])
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row
