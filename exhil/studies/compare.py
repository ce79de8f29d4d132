"""`exhil compare`: the paper's comparison, run over the CAN path, next to the paper's own tables.

Every number comes from a closed-loop run of the CAN path: the bus-free simulation (exhil/running/sim.py,
one compiled call a run), which computes what the plant, the ECU and the gateway do with their frames
(the DBC's quantisation, the E2E counter, the one-period delay) and equals a lockstep run on the embedded
bus to the last digit (hil_tests/test_compare.py checks it here, test_closed_loop.py on every profile).
`--over-bus` runs each in lockstep on the embedded bus instead, real frames through the DBC (slower, the
same figures, and the frames counted). What it runs:

- Every registered law (FO-ASTSMC, TSMC, AFSMC and PID, and any law added as docs/controllers.md says;
  `--controllers A,B` picks some) on S1 and on S2. The gains come from `gains/<controller>.toml`,
  tuned on S1 only. Every controller gets the same feedforward.
- Beyond the paper, S3: S2 on a machine that is not the model. Its valve flow gains are off by a few
  percent and its sensors are noisy; the feedforward and the gains still assume the nominal machine.
- For each run and each cylinder:
  - RMSE and MAXE (mm);
  - the improvement percentages of the paper's Table 6;
  - a chattering index, the total variation of the valve command per second, Σ|u_k - u_(k-1)| / T_cycle
    (1/s), reported beside the power of the command above 20 Hz;
  - the bucket-tip error in Cartesian space: forward kinematics of the measured joints against the
    planned ones, RMSE and MAXE of the tip's distance in mm.
- `--alpha-sweep`: Table 3, FO-ASTSMC on S1 at alpha = 0.1, 0.5, 0.7, 0.9, then a fine sweep over
  0.7-0.95 (only alpha changes).
- `--plots DIR`: the paper's figures 6-11 as PNG.
- `--horizon H`: only the first H s of the 22 s cycle, for quick checks. Its figures are not the paper's
  (which are of the whole cycle): the tables say so beside them, and no verdict is drawn.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exhil_lib.machine import JOINTS

CONTROLLERS = ["fo-astsmc", "tsmc", "afsmc", "pid"]     # the paper's (and its order in the tables)
SCENARIOS = ["s1", "s2", "s3"]     # s3: beyond the paper, S2 on a machine that is not the model
ALPHAS_TABLE3 = [0.1, 0.5, 0.7, 0.9]
ALPHAS_FINE = [0.70, 0.75, 0.80, 0.85, 0.90, 0.95]
CHATTER_CUTOFF_HZ = 20.0

# Zhou et al. (2025), Tables 3-6 (RMSE / MAXE in mm)
PAPER = {
    "s1": {"fo-astsmc": {"boom": (0.528, 1.245), "arm": (0.896, 3.392), "bucket": (1.971, 9.940), "average": (1.132, 4.859)},
           "afsmc": {"boom": (1.808, 4.365), "arm": (2.204, 6.796), "bucket": (4.317, 21.16), "average": (2.776, 10.773)},
           "tsmc": {"boom": (0.739, 1.888), "arm": (2.114, 7.509), "bucket": (3.255, 17.08), "average": (2.036, 8.826)}},
    "s2": {"fo-astsmc": {"boom": (0.368, 1.157), "arm": (1.116, 3.852), "bucket": (2.781, 16.76), "average": (1.422, 7.256)},
           "afsmc": {"boom": (1.816, 4.270), "arm": (2.657, 10.53), "bucket": (6.201, 23.05), "average": (3.558, 12.615)},
           "tsmc": {"boom": (0.812, 2.172), "arm": (2.026, 7.083), "bucket": (3.493, 20.31), "average": (2.11, 9.856)}},
}
PAPER_ALPHA = {0.1: {"boom": (2.726, 6.762), "arm": (6.887, 18.697), "bucket": (19.881, 62.861)},
               0.5: {"boom": (0.588, 1.240), "arm": (8.001, 23.201), "bucket": (11.352, 45.905)},
               0.7: {"boom": (0.653, 1.375), "arm": (8.828, 22.834), "bucket": (7.899, 32.518)},
               0.9: {"boom": (0.528, 1.245), "arm": (0.896, 3.392), "bucket": (1.971, 9.94)}}


@dataclass
class Job:
    scenario: str
    controller: str
    alpha: float | None = None
    horizon: float | None = None      # s of the cycle (tests); None: the whole cycle
    profile: str | None = None
    feedforward: str = "velocity"     # "none": every law without the shared feedforward, on its own gains
    over_bus: bool = False            # in lockstep on the embedded bus (else the bus-free simulation)

    @property
    def label(self) -> str:
        a = f" alpha={self.alpha:g}" if self.alpha is not None else ""
        return f"{self.controller} on {self.scenario.upper()}{a}"


def run_job(job: Job) -> dict:
    """One closed loop (in a worker process): the bus-free simulation, or over the embedded bus."""
    from exhil.running.run import RunConfig, resolve_profile
    cfg = RunConfig(scenario=job.scenario, controller=job.controller, profile=job.profile,
                    feedforward=job.feedforward,
                    gain_overrides={"common.alpha": job.alpha} if job.alpha is not None else {})
    profile = resolve_profile(cfg)
    t0 = time.perf_counter()
    out = (_over_bus if job.over_bus else _bus_free)(job, cfg, profile)
    if "aborted" in out:
        return {"job": job.__dict__, "aborted": out["aborted"]}
    return {"job": job.__dict__, **out, "wall_s": time.perf_counter() - t0,
            "loads": _plant_loads(job.scenario, out["t"])}


def _over_bus(job: Job, cfg, profile) -> dict:
    from exhil.running.run import START_DELAY, run_embedded_lockstep
    max_time = START_DELAY + job.horizon if job.horizon is not None else None
    gateway, clock, wall, nodes = run_embedded_lockstep(cfg, profile, max_time=max_time)
    if gateway.sequencer.cycle_aborted:
        return {"aborted": gateway.sequencer.cycle_aborted}
    rec = gateway.recording()
    return {"metrics": gateway.metrics(), "t": rec["t"], "reference": rec["reference"], "position": rec["position"],
            "command": rec["command"], "frames_in": gateway.inbox.frames_in, "frames_out": gateway.frames_out}


def _bus_free(job: Job, cfg, profile) -> dict:
    """The simulation of the whole cycle; a horizon keeps the rows a lockstep run to it records (the cycle's
    first horizon / period + 1 ticks: what comes later cannot change them)."""
    from exhil.running.sim import simulate
    from exhil_lib.metrics import tracking_metrics
    r = simulate(cfg, profile=profile)
    if r.fault is not None or r.plant_failure is not None:
        return {"aborted": f"{r.fault['fault']}: {r.fault['reason']}" if r.fault is not None else r.plant_failure}
    n = len(r.t)
    metrics = r.metrics
    if job.horizon is not None and round(job.horizon / profile.timing.period) + 1 < n:
        n = round(job.horizon / profile.timing.period) + 1
        metrics = tracking_metrics(np.ascontiguousarray(r.reference[:n]), np.ascontiguousarray(r.position[:n]))
    return {"metrics": metrics, "t": r.t[:n], "reference": r.reference[:n], "position": r.position[:n],
            "command": r.command[:n]}


def _plant_loads(scenario: str, t: np.ndarray) -> np.ndarray:
    from exhil_lib.scenario import external_forces, load_scenario
    s = load_scenario(scenario)
    return np.array([external_forces(s, x) for x in t])


# ---------------------------------------------------------------------------- indices
def chattering(command: np.ndarray, period: float) -> dict:
    """Total variation per second, and the share of the command's power above 20 Hz, per joint."""
    duration = max(period * (command.shape[0] - 1), period)
    tv = np.abs(np.diff(command, axis=0)).sum(axis=0) / duration
    spec = np.abs(np.fft.rfft(command - command.mean(axis=0), axis=0)) ** 2
    freqs = np.fft.rfftfreq(command.shape[0], period)
    high = spec[freqs > CHATTER_CUTOFF_HZ].sum(axis=0) / np.maximum(spec.sum(axis=0), 1e-30)
    return {j: {"tv_per_s": float(tv[i]), "power_above_20hz": float(high[i])} for i, j in enumerate(JOINTS)}


def tip_error(reference: np.ndarray, position: np.ndarray, machine) -> dict:
    """Bucket-tip error: forward kinematics of the measured against the planned joints, mm."""
    from exhil_lib.linkage import Linkage
    lk = Linkage(machine.linkage_geometry)
    ref_tip = np.array([lk.tip(lk.joint_angles(r))[:2] for r in reference])
    meas_tip = np.array([lk.tip(lk.joint_angles(p))[:2] for p in position])
    d = np.linalg.norm(meas_tip - ref_tip, axis=1) * 1000.0
    return {"rmse_mm": float(np.sqrt(np.mean(d ** 2))), "maxe_mm": float(d.max())}


def improvement(fo: float, other: float) -> float:
    """The paper's Table 6: reduction of FO-ASTSMC's error against another controller, %."""
    return 100.0 * (other - fo) / other if other > 0 else float("nan")


# ---------------------------------------------------------------------------- the comparison
def run_compare(*, alpha_sweep: bool = False, horizon: float | None = None, workers: int | None = None,
                controllers=None, scenarios=None, progress=print, profile: str | None = None,
                feedforward: str = "velocity", over_bus: bool = False) -> dict:
    from exhil_lib.machine import load_machine
    controllers = list(controllers or every_law())
    scenarios = scenarios or SCENARIOS
    jobs = [Job(s, c, horizon=horizon, profile=profile, feedforward=feedforward, over_bus=over_bus)
            for s in scenarios for c in controllers]
    if alpha_sweep:
        jobs += [Job("s1", "fo-astsmc", alpha=a, horizon=horizon, profile=profile, feedforward=feedforward,
                     over_bus=over_bus) for a in sorted(set(ALPHAS_TABLE3 + ALPHAS_FINE))]
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    results, t0, done = {}, time.perf_counter(), 0
    how = ("in lockstep over the embedded CAN bus" if over_bus else
           "bus-free (the CAN path simulated, equal to a lockstep bus run to the last digit; --over-bus for the bus)")
    progress(f"compare: {len(jobs)} closed-loop runs {how}, {workers} at a time")
    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_job, j): j for j in jobs}
        for fut in cf.as_completed(futures):
            job = futures[fut]
            r = fut.result()
            results[(job.scenario, job.controller, job.alpha)] = r
            done += 1
            elapsed = time.perf_counter() - t0
            eta = elapsed / done * (len(jobs) - done)
            avg = r["metrics"]["average"] if "metrics" in r else None
            what = (f"RMSE {avg['rmse_mm']:.3f} mm, MAXE {avg['maxe_mm']:.3f} mm" if avg
                    else f"ABORTED: {r.get('aborted')}")
            progress(f"[{done}/{len(jobs)}] {job.label}: {what} ({elapsed:.0f} s elapsed, about {eta:.0f} s left)")
    machine = load_machine()
    out = {"results": {}, "chattering": {}, "tip": {}, "improvement": {}, "paper": PAPER,
           "method": {"bus": ("python-can virtual, embedded, lockstep (frames through dbc/excavator.dbc)" if over_bus
                              else "bus-free simulation of the CAN path (exhil/running/sim.py: the DBC's "
                                   "quantisation, E2E counter and one-period delay; equal to the lockstep run "
                                   "on the embedded bus to the last digit; --over-bus runs that)"),
                      "feedforward": ("shared reference-velocity feedforward, the same for every controller"
                                      if feedforward == "velocity" else
                                      "none: every controller supplies the whole valve command"),
                      "feedforward_mode": feedforward,
                      "gains": ("gains/<controller>.toml" if feedforward == "velocity" else
                                "gains/no-feedforward/<controller>.toml") + ", tuned on S1 only (exhil tune)",
                      "chattering_index": "total variation of the valve command per second (1/s); "
                                          "power above 20 Hz as a share of the command's power",
                      "horizon_s": horizon, "over_bus": over_bus},
           "controllers": controllers}
    for s in scenarios:
        out["results"][s], out["chattering"][s], out["tip"][s] = {}, {}, {}
        for c in controllers:
            r = results[(s, c, None)]
            if "metrics" not in r:
                out["results"][s][c] = {"aborted": r["aborted"]}
                continue
            m = r["metrics"]
            out["results"][s][c] = {"average": m["average"], "joints": m["joints"], "samples": m["samples"]}
            out["chattering"][s][c] = chattering(r["command"], 0.001)
            out["tip"][s][c] = tip_error(r["reference"], r["position"], machine)
        fo = out["results"][s].get("fo-astsmc", {}).get("average")
        if fo:
            out["improvement"][s] = {}
            # the paper's Table 6 order (as docs/results-compare.md has it), then any other law
            for other in [c for c in ("afsmc", "tsmc", "pid") if c in controllers] + \
                         [c for c in controllers if c not in CONTROLLERS]:
                oa = out["results"][s].get(other, {}).get("average")
                if oa:
                    out["improvement"][s][other] = {"rmse_pct": improvement(fo["rmse_mm"], oa["rmse_mm"]),
                                                    "maxe_pct": improvement(fo["maxe_mm"], oa["maxe_mm"])}
        ranking = sorted((c for c in controllers if "average" in out["results"][s][c]),
                         key=lambda c: out["results"][s][c]["average"]["rmse_mm"])
        out["results"][s]["ranking_by_rmse"] = ranking
    if alpha_sweep:
        out["alpha_sweep"] = {f"{a:g}": {"average": results[("s1", "fo-astsmc", a)]["metrics"]["average"],
                                         "joints": results[("s1", "fo-astsmc", a)]["metrics"]["joints"]}
                              for a in sorted(set(ALPHAS_TABLE3 + ALPHAS_FINE))
                              if "metrics" in results[("s1", "fo-astsmc", a)]}
        out["paper_alpha"] = {f"{a:g}": v for a, v in PAPER_ALPHA.items()}
    out["verdict"] = verdict(out)
    out["_runs"] = results
    return out


def every_law() -> list[str]:
    """Every registered control law: the paper's first, in its order, then any other by name."""
    from gateway.controllers.base import list_controllers
    laws = list_controllers()
    return [c for c in CONTROLLERS if c in laws] + [c for c in laws if c not in CONTROLLERS]


def first_load(scenario: str) -> float | None:
    """When the scenario's first external load starts, s (None: it has none)."""
    from exhil_lib.scenario import load_scenario
    starts = [float(entry["start"]) for entry in load_scenario(scenario).get("loads", [])]
    return min(starts) if starts else None


def horizon_caveats(out: dict) -> list[str]:
    """What a run cut short does not show: the paper's figures are of the whole cycle, and a scenario
    whose loads come later is, up to them, its base."""
    horizon = out["method"].get("horizon_s")
    if horizon is None:
        return []
    lines = [f"Only the first {horizon:g} s of the 22 s cycle were run (--horizon): these figures are not "
             f"comparable with the paper's, which are of the whole cycle, and no verdict is drawn from them."]
    from exhil_lib.scenario import load_scenario
    for s in out["results"]:
        t, sc = first_load(s), load_scenario(s)
        if t is not None and horizon <= t and sc.get("base") and not sc.get("plant"):
            lines.append(f"{s.upper()} equals {sc['base'].upper()} here: its first sudden load starts at {t:g} s, "
                         f"after the horizon, and until then it is {sc['base'].upper()}'s cycle on the same machine")
    return lines


def verdict(out: dict) -> list[str]:
    """Plain sentences: does FO-ASTSMC beat the others on this plant, as the paper claims? (None on a
    horizon: the claim is about the whole cycle.)"""
    horizon = out["method"].get("horizon_s")
    if horizon is not None:
        return [f"no verdict: only the first {horizon:g} s of the cycle were run; the paper's claim is about "
                f"the whole 22 s cycle (run without --horizon)"]
    lines = []
    for s, res in out["results"].items():
        ranking = res.get("ranking_by_rmse", [])
        if "fo-astsmc" not in ranking:
            continue
        fo = res["fo-astsmc"]["average"]
        for other in (c for c in out.get("controllers", CONTROLLERS) if c != "fo-astsmc"):
            if other not in ranking:
                continue
            oa = res[other]["average"]
            better_rmse, better_maxe = fo["rmse_mm"] < oa["rmse_mm"], fo["maxe_mm"] < oa["maxe_mm"]
            if better_rmse and better_maxe:
                word = "beats"
            elif not better_rmse and not better_maxe:
                word = "does NOT beat"
            else:
                word = "partly beats"
            lines.append(f"{s.upper()}: FO-ASTSMC {word} {other.upper()} (average RMSE {fo['rmse_mm']:.3f} vs "
                         f"{oa['rmse_mm']:.3f} mm, MAXE {fo['maxe_mm']:.3f} vs {oa['maxe_mm']:.3f} mm)")
    return lines


# ---------------------------------------------------------------------------- reporting
def markdown(out: dict) -> str:
    if out["method"].get("over_bus"):
        path = ["Closed loop in lockstep on the embedded bus (frames through the DBC, `--over-bus`),"]
    else:
        path = ["Closed loop through the CAN path, bus-free (the DBC's quantisation, E2E counter and one-period delay",
                "simulated; the same figures as in lockstep on the embedded bus to the last digit, `--over-bus`),"]
    if out["method"].get("feedforward_mode", "velocity") == "velocity":
        how = path + ["gains tuned on S1 only, the same shared feedforward for every controller. Errors in mm; the",
                      "paper's figures (AMESim-Simulink) beside ours."]
    else:
        how = path + ["WITHOUT the shared feedforward: each law supplies the whole valve command, with gains tuned that",
                      "way on S1 only (gains/no-feedforward/, the same budget and seed for every law). Errors in mm;",
                      "the paper's figures (AMESim-Simulink) beside ours."]
    caveats = horizon_caveats(out)
    laws = out.get("controllers", CONTROLLERS)
    others = [c.upper() for c in laws if c != "fo-astsmc"]
    title = ("FO-ASTSMC against " + (", ".join(others[:-1]) + " and " + others[-1] if len(others) > 1 else
                                     "".join(others)) if "fo-astsmc" in laws and others else ", ".join(c.upper() for c in laws))
    L = [f"# {title}, over the CAN path", "", *how, ""]
    if caveats:
        L += [f"**{caveats[0]}**", ""] + [f"- {c}" for c in caveats[1:]] + ([""] if caveats[1:] else [])
    paper_head = "paper average (whole cycle)" if caveats else "paper average"
    titles = {"s1": "S1: nominal", "s2": "S2: sudden loads (7-10 s, 18-21 s)",
              "s3": "S3 (beyond the paper): S2 on a mismatched machine: valve flow gains -8/+8/-5 %, "
                    "3 um sensor noise, the controllers and the feedforward unaware"}
    for s, res in out["results"].items():
        L += [f"## {titles.get(s, s.upper())}", "",
              f"| controller | boom RMSE / MAXE | arm RMSE / MAXE | bucket RMSE / MAXE | average RMSE / MAXE | {paper_head} | tip RMSE / MAXE | chattering TV/s (boom, arm, bucket) |",
              "|---|---|---|---|---|---|---|---|"]
        for c in [x for x in laws if x in res]:
            r = res[c]
            if "average" not in r:
                L.append(f"| {c} | aborted: {r.get('aborted')} | | | | | | |")
                continue
            cells = [f"{r['joints'][j]['rmse_mm']:.3f} / {r['joints'][j]['maxe_mm']:.3f}" for j in JOINTS]
            p = PAPER.get(s, {}).get(c, {}).get("average")
            tip = out["tip"][s][c]
            ch = out["chattering"][s][c]
            L.append(f"| {c} | " + " | ".join(cells) + f" | **{r['average']['rmse_mm']:.3f} / {r['average']['maxe_mm']:.3f}** | "
                     + (f"{p[0]:.3f} / {p[1]:.3f}" if p else "-") + f" | {tip['rmse_mm']:.2f} / {tip['maxe_mm']:.2f} | "
                     + ", ".join(f"{ch[j]['tv_per_s']:.2f}" for j in JOINTS) + " |")
        imp = out["improvement"].get(s, {})
        if imp:
            L += ["", "Improvement of FO-ASTSMC (Table 6: positive = FO-ASTSMC has the smaller error):", "",
                  "| against | ΔRMSE (%) | ΔMAXE (%) | paper ΔRMSE / ΔMAXE (%) |", "|---|---|---|---|"]
            paper_imp = {"s1": {"afsmc": (59.2, 54.9), "tsmc": (44.4, 44.9)},
                         "s2": {"afsmc": (60.0, 42.5), "tsmc": (32.6, 26.4)}}
            for other, v in imp.items():
                pi = paper_imp.get(s, {}).get(other)
                L.append(f"| {other} | {v['rmse_pct']:+.1f} | {v['maxe_pct']:+.1f} | "
                         + (f"{pi[0]:.1f} / {pi[1]:.1f}" if pi else "-") + " |")
        L += ["", f"Ranking by average RMSE: {', '.join(res.get('ranking_by_rmse', []))}", ""]
    if "alpha_sweep" in out:
        L += ["## Fractional order (Table 3): FO-ASTSMC on S1", "",
              "| alpha | boom RMSE / MAXE | arm RMSE / MAXE | bucket RMSE / MAXE | average RMSE / MAXE | paper (boom, arm, bucket RMSE) |",
              "|---|---|---|---|---|---|"]
        for a, r in out["alpha_sweep"].items():
            cells = [f"{r['joints'][j]['rmse_mm']:.3f} / {r['joints'][j]['maxe_mm']:.3f}" for j in JOINTS]
            p = out["paper_alpha"].get(a)
            L.append(f"| {a} | " + " | ".join(cells) + f" | {r['average']['rmse_mm']:.3f} / {r['average']['maxe_mm']:.3f} | "
                     + (", ".join(f"{p[j][0]:.3f}" for j in JOINTS) if p else "-") + " |")
        L.append("")
    L += ["## Verdict", ""] + [f"- {v}" for v in out["verdict"]] + [""]
    return "\n".join(L)


def plots(out: dict, directory: Path) -> list[Path]:
    from exhil.studies import compare_plots
    return compare_plots.write_all(out, Path(directory))


def main(args) -> int:
    from exhil_lib.profile import load_profile
    profile = load_profile(args.profile)    # a profile that does not exist is said before any run starts
    scenarios = None
    if profile.plant is not None:            # S3 mismatches the built-in model's valves: nothing to an FMU
        scenarios = [s for s in SCENARIOS if s != "s3"]
        print(f"compare: the plant is FMU {profile.plant.name}: {', '.join(s.upper() for s in scenarios)} (S3 changes "
              f"the built-in model's valve gains, which an FMU plant does not have)", flush=True)
    out = run_compare(alpha_sweep=args.alpha_sweep, horizon=args.horizon, workers=args.workers, scenarios=scenarios,
                      profile=args.profile, feedforward=getattr(args, "feedforward", "velocity"),
                      controllers=getattr(args, "controllers", None), over_bus=getattr(args, "over_bus", False))
    md = markdown(out)
    print()
    print(md)
    runs = out.pop("_runs")
    if args.plots:
        out["_runs"] = runs
        paths = plots(out, Path(args.plots))
        from exhil.studies.compare_plots import skipped
        print(f"wrote {len(paths)} figures to {args.plots}")
        for name, why in skipped(out).items():
            print(f"  {name} not written: {why}")
        out.pop("_runs")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        Path(args.json).with_suffix(".md").write_text(md + "\n")
        print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    return 0
