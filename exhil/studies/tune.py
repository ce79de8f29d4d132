"""Gain tuning on S1, the same procedure and budget for every controller (the paper's Sec. 4.2): CMA-ES,
then a compass search, each candidate one bus-free closed-loop run. The procedure, the objective, the
search-space convention (SEARCH_SPACE, SEARCH_FIXED, SEARCH_START) and the figures: docs/tuning.md."""

from __future__ import annotations

import datetime as _dt
import math
import os
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exhil_lib.errors import BadValue
from exhil_lib.machine import JOINTS
from exhil.running.toml_writer import toml_dumps, toml_value  # noqa: F401 (toml_dumps re-exported)
from gateway.controllers.base import controller_class

SECTIONS = ("common",) + tuple(JOINTS)
SCALES = ("lin", "log", "int", "logint")


# ---------------------------------------------------------------- search space
@dataclass(frozen=True)
class Param:
    key: str          # "section.gain"
    lo: float
    hi: float
    scale: str = "lin"

    @property
    def section(self) -> str:
        return self.key.split(".", 1)[0]

    @property
    def name(self) -> str:
        return self.key.split(".", 1)[1]

    def decode(self, x: float):
        """Unit-cube coordinate (clipped to [0, 1]) -> gain value."""
        x = min(max(float(x), 0.0), 1.0)
        if self.scale in ("log", "logint"):
            v = math.exp(math.log(self.lo) + x * (math.log(self.hi) - math.log(self.lo)))
        else:
            v = self.lo + x * (self.hi - self.lo)
        if self.scale in ("int", "logint"):
            return int(round(min(max(v, self.lo), self.hi)))
        return float(v)

    def encode(self, v: float) -> float:
        v = min(max(float(v), self.lo), self.hi)
        if self.scale in ("log", "logint"):
            return (math.log(v) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (v - self.lo) / (self.hi - self.lo)


@dataclass
class SearchSpace:
    params: list[Param]
    fixed: dict = field(default_factory=dict)
    start: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return len(self.params)

    def decode(self, x) -> dict:
        return {p.key: p.decode(xi) for p, xi in zip(self.params, x)}

    def x0(self) -> np.ndarray:
        return np.array([p.encode(self.start[p.key]) if p.key in self.start else 0.5 for p in self.params])


def _norm_key(key: str) -> str:
    section, _, name = key.rpartition(".")
    section = section or "common"
    if section not in SECTIONS or not name:
        raise ValueError(f"search key {key!r}: use 'section.gain' with section in {SECTIONS}")
    return f"{section}.{name}"


def search_space(controller_name: str) -> SearchSpace:
    """The search space a controller declares (see the module docstring)."""
    module = sys.modules[controller_class(controller_name).__module__]
    if getattr(module, "SEARCH_SPACE", None) is None:
        from exhil_lib.errors import BadValue
        raise BadValue(f"controller {controller_name!r} declares no SEARCH_SPACE, so it cannot be tuned: its module "
                       f"({module.__name__}) needs one, e.g. SEARCH_SPACE = {{\"common.kp\": (1.0, 100.0, \"log\")}} "
                       f"(docs/controllers.md, \"Adding a law\"; exhil/studies/tune.py)")
    spec = {"space": module.SEARCH_SPACE, "fixed": getattr(module, "SEARCH_FIXED", None) or {},
            "start": getattr(module, "SEARCH_START", None) or {}}
    params = []
    for key, entry in spec["space"].items():
        lo, hi, *rest = entry
        scale = rest[0] if rest else "lin"
        if scale not in SCALES:
            raise ValueError(f"{key}: scale {scale!r}, use one of {SCALES}")
        if not hi > lo or (scale in ("log", "logint") and lo <= 0):
            raise ValueError(f"{key}: bounds ({lo}, {hi}) invalid for scale {scale!r}")
        params.append(Param(_norm_key(key), float(lo), float(hi), scale))
    if not params:
        raise ValueError(f"controller {controller_name!r}: empty search space")
    return SearchSpace(params, {_norm_key(k): v for k, v in (spec.get("fixed") or {}).items()},
                       {_norm_key(k): v for k, v in (spec.get("start") or {}).items()})


def apply_values(base: dict, values: dict) -> dict:
    """Gain dict = base with `values` ("section.gain" -> value) set; common keys first, and a common key
    drops the per-joint values of the same gain inherited from the base."""
    g = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for s in SECTIONS:
        g.setdefault(s, {})
    items = sorted(values.items(), key=lambda kv: kv[0].split(".", 1)[0] != "common")
    for key, v in items:
        section, name = _norm_key(key).split(".", 1)
        if section == "common":
            for j in JOINTS:
                g[j].pop(name, None)
        g[section][name] = v
    return g


def candidate_gains(space: SearchSpace, base: dict, values: dict) -> dict:
    return apply_values(apply_values(base, space.fixed), values)


# ---------------------------------------------------------------- objective
@dataclass(frozen=True)
class ObjectiveWeights:
    rmse: float = 1.0            # per mm of average RMSE
    maxe: float = 0.25           # per mm of average MAXE
    saturation: float = 100.0    # mm per unit share of ticks at the command limit (above the ff's)
    chattering: float = 1.0      # mm per 1/s of command total variation per second above
    chatter_allowance: float = 3.0   # ... this multiple of the feedforward's own (per joint)
    worst_maxe: float = 0.5      # mm per mm of the largest single-cylinder MAXE above worst_maxe_limit
    worst_maxe_limit: float = 10.0
    failure: float = 1000.0


def short_scenario(scenario: str, horizon: float, directory: str | Path) -> str:
    """Write a copy of `scenario` truncated to its waypoints at t <= horizon; returns the file's path."""
    from exhil_lib.scenario import load_scenario

    out = truncated_scenario(load_scenario(scenario), horizon, scenario)
    path = Path(directory) / f"{out['name']}.toml"
    path.write_text(toml_dumps(out))
    return str(path)


def truncated_scenario(sc: dict, horizon: float, scenario: str = "scenario") -> dict:
    """A parsed scenario cut to its waypoints at t <= horizon (the reference ends at rest at the last
    one kept), as a dict that toml_dumps writes and load_scenario reads back (no base, no source)."""
    phases = []
    for ph in sc["phases"]:
        wps = [w for w in ph["waypoints"] if float(w["t"]) <= horizon + 1e-9]
        if wps:
            phases.append({**ph, "waypoints": wps})
        if len(wps) < len(ph["waypoints"]):
            break
    if not phases:
        raise ValueError(f"horizon {horizon} s is before the first waypoint of {scenario!r}")
    out = {k: v for k, v in sc.items() if k not in ("source", "base", "phases")}
    out["name"] = f"{sc.get('name', scenario)}-{horizon:g}s"
    out["duration"] = float(phases[-1]["waypoints"][-1]["t"])
    out["phases"] = phases
    return out


_FF_CACHE: dict = {}


def _feedforward_reference(scenario: str, feedforward: str, profile: str | None = None) -> dict:
    """Saturation share and total variation per second of the shared feedforward alone, per joint."""
    key = (scenario, feedforward, profile)
    if key not in _FF_CACHE:
        from exhil_lib.machine import load_machine
        from exhil.running.run import RunConfig, build_cycle, resolve_profile
        from exhil_lib.scenario import load_scenario
        from gateway.feedforward import ValveOutputStage, VelocityFeedforward
        from gateway.sequencer import CycleTable

        prof = resolve_profile(RunConfig(scenario=scenario, feedforward=feedforward, profile=profile))
        machine = load_machine(prof.machine)
        table = CycleTable.from_cycle(build_cycle(load_scenario(scenario), machine), prof.timing.period)
        ff = VelocityFeedforward(machine, feedforward)
        out = ValveOutputStage(prof.valves)
        limit = np.array([prof.valves[j].limit for j in JOINTS])
        u = np.array([out.apply(ff.command(v), (0.0, 0.0, 0.0)).copy() for v in table.velocity])
        dur = max(table.duration, prof.timing.period)
        _FF_CACHE[key] = {"tv": np.abs(np.diff(u, axis=0)).sum(axis=0) / dur,
                          "sat": (np.abs(u) >= limit - 1e-9).mean(axis=0), "duration": dur}
    return _FF_CACHE[key]


def evaluate(controller: str, gains: dict, scenario: str = "s1", weights: ObjectiveWeights | None = None,
             feedforward: str = "velocity", profile: str | None = None) -> dict:
    """One closed-loop run and its score: {"objective", "metrics", "tv", "tv_ff", "sat", "sat_ff",
    "terms", "error"} (tv, sat per joint; metrics as exhil_lib.metrics.tracking_metrics)."""
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate

    w = weights or ObjectiveWeights()
    try:
        r = simulate(RunConfig(scenario=scenario, controller=controller, gains=gains, feedforward=feedforward,
                               profile=profile))
        # the allowances are the command activity the trajectory itself needs (what the model-based
        # feedforward sends), whether or not the controller is given that feedforward: without it, a
        # zero reference would count all of a law's command as chattering
        ref = _feedforward_reference(scenario, "velocity", profile)
        cmd = r.command
        if r.fault is not None:           # the gateway would have stopped the machine: not a candidate
            raise RuntimeError(f"fault latched: {r.fault['fault']}: {r.fault['reason']}")
        if not np.all(np.isfinite(cmd)) or not np.all(np.isfinite(r.position)):
            raise FloatingPointError("non-finite command or position")
        tv = np.abs(np.diff(cmd, axis=0)).sum(axis=0) / ref["duration"]
        sat = r.saturated.mean(axis=0)
        m = r.metrics
        rmse = np.array([m["joints"][j]["rmse_mm"] for j in JOINTS])
        maxe = np.array([m["joints"][j]["maxe_mm"] for j in JOINTS])
        terms = {"rmse": w.rmse * float(rmse.mean()), "maxe": w.maxe * float(maxe.mean()),
                 "saturation": w.saturation * max(0.0, float(sat.mean() - ref["sat"].mean())),
                 "chattering": w.chattering * float(np.mean(np.maximum(0.0, tv - w.chatter_allowance * ref["tv"]))),
                 "worst_maxe": w.worst_maxe * max(0.0, float(maxe.max()) - w.worst_maxe_limit)}
        J = float(sum(terms.values()))
        if not math.isfinite(J):
            raise FloatingPointError("non-finite objective")
        return {"objective": J, "metrics": {"joints": m["joints"], "average": m["average"]},
                "tv": tv.tolist(), "tv_ff": ref["tv"].tolist(), "sat": sat.tolist(), "sat_ff": ref["sat"].tolist(),
                "terms": terms, "error": None}
    except Exception as exc:  # noqa: BLE001 - a bad candidate is a score, not a crash
        return {"objective": float(w.failure), "metrics": None, "tv": None, "tv_ff": None, "sat": None,
                "sat_ff": None, "terms": None, "error": f"{type(exc).__name__}: {exc}"}


def _evaluate_job(job):
    controller, gains, scenario, weights, feedforward, profile = job
    if isinstance(scenario, dict):           # shipped by the engine: a file of this worker's own
        from exhil.running.engine import scenario_file
        scenario = scenario_file(scenario)
    return evaluate(controller, gains, scenario, weights, feedforward, profile)


# ---------------------------------------------------------------- the tuner
@dataclass
class TuneResult:
    controller: str
    gains: dict                  # the best candidate's full gain dict
    values: dict                 # the best searched values ("section.gain" -> value)
    objective: float
    metrics: dict                # S1 (or `scenario`) metrics of the best, + tv, sat, terms
    evaluations: int
    budget: int
    seed: int
    wall_s: float
    history: list                # per evaluation: {i, stage, objective, values, average}
    method: str = ""             # the optimiser settings, in words
    path: str | None = None
    feedforward: str = "velocity"
    profile: str | None = None


def _default_popsize(dim: int, workers: int) -> int:
    p = 4 + int(math.floor(3 * math.log(dim)))
    return max(workers, int(math.ceil(p / workers)) * workers)


class _Runner:
    """Evaluates batches over the engine's workers (exhil/running/engine.py), results in submission order,
    counting and reporting; with one worker and no engine, in this process."""

    def __init__(self, controller, space, base, scenario, weights, feedforward, budget, workers, progress,
                 scheduler=None, engine=None, profile=None):
        self.controller, self.space, self.base, self.profile = controller, space, base, profile
        self.scenario, self.weights, self.feedforward = scenario, weights, feedforward
        self.budget, self.progress = budget, progress
        self.done = 0
        self.best = (math.inf, None, None, None)   # objective, x, values, result
        self.history = []
        self.t0 = time.perf_counter()
        self.engine, self._own_engine = engine, False
        if engine is not None or workers > 1 or scheduler:
            from exhil.running.engine import Engine, shipped_scenario
            self.scenario = shipped_scenario(scenario)   # as content: the workers may be elsewhere
            if engine is None:
                self.engine, self._own_engine = Engine(workers, scheduler).start(), True

    def close(self):
        if self._own_engine:
            self.engine.close()

    def left(self) -> int:
        return self.budget - self.done

    def run(self, xs, stage) -> list[float]:
        xs = [np.clip(np.asarray(x, dtype=float), 0.0, 1.0) for x in xs[: self.left()]]
        values = [self.space.decode(x) for x in xs]
        jobs = [(self.controller, candidate_gains(self.space, self.base, v), self.scenario, self.weights,
                 self.feedforward, self.profile) for v in values]
        results = self.engine.map_ordered(_evaluate_job, jobs) if self.engine else map(_evaluate_job, jobs)
        scores = []
        for x, v, res in zip(xs, values, results):
            self.done += 1
            J = res["objective"]
            scores.append(J)
            if J < self.best[0]:
                self.best = (J, x.copy(), v, res)
            self.history.append({"i": self.done, "stage": stage, "objective": J, "values": v,
                                 "average": res["metrics"]["average"] if res["metrics"] else None,
                                 "error": res["error"]})
            if self.progress is not None:
                el = time.perf_counter() - self.t0
                self.progress({"stage": stage, "i": self.done, "n": self.budget, "objective": J,
                               "best": self.best[0], "best_metrics": self.best[3]["metrics"],
                               "params": v, "elapsed_s": el,
                               "eta_s": el / self.done * (self.budget - self.done), "error": res["error"]})
        return scores


def _cma(x0, sigma0, popsize, seed):
    import cma

    opts = {"seed": int(seed), "popsize": int(popsize), "bounds": [0.0, 1.0], "verbose": -9,
            "verb_log": 0, "verb_disp": 0, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0,
            "tolstagnation": 10**9, "tolflatfitness": 10**9}
    return cma.CMAEvolutionStrategy(list(map(float, x0)), float(sigma0), opts)


def _cma_loop(runner: _Runner, es, stage: str, evaluations: int) -> None:
    """Ask-tell generations until `evaluations` are spent (last partial generation evaluated, not told)."""
    end = runner.done + evaluations
    while runner.done < end:
        n = min(es.popsize, end - runner.done)
        xs = es.ask()
        scores = runner.run(xs[:n], stage)
        if n == es.popsize:
            es.tell(xs, scores)
        if es.stop() and runner.done < end:      # only numerical stops remain: restart small, same mean
            es = _cma(es.mean, max(es.sigma, 1e-3), es.popsize, int(es.opts["seed"]) + runner.done)


def _pattern_search(runner: _Runner, x0, step: float, min_step: float, evaluations: int) -> None:
    """Parallel compass search from x0 until `evaluations` are spent: poll every coordinate up and down
    by `step` (one batch, 2 D candidates, unit-cube coordinates, clipped to the box); move to the best
    improving candidate, then try the combined move of all improving coordinates (one candidate); halve
    the step after a poll without improvement (not below min_step: then poll again at min_step)."""
    end = runner.done + evaluations
    x = np.asarray(x0, dtype=float).copy()
    fx = runner.best[0]
    d = len(x)
    while runner.done < end:
        cands = []
        for i in range(d):
            for sgn in (1.0, -1.0):
                y = x.copy()
                y[i] = min(max(y[i] + sgn * step, 0.0), 1.0)
                if y[i] != x[i]:
                    cands.append((i, sgn, y))
        if not cands:
            break
        scores = runner.run([c[2] for c in cands], "local")
        polled = list(zip(cands, scores))
        better = [(c, f) for c, f in polled if f < fx]
        if not better:
            step = max(0.5 * step, min_step)
            continue
        (bi, _, by), bf = min(better, key=lambda cf: cf[1])
        best_dir = {}
        for (i, sgn, _), f in better:
            if i not in best_dir or f < best_dir[i][1]:
                best_dir[i] = (sgn, f)
        x, fx = by, bf
        if len(best_dir) > 1 and runner.done < end:
            y = x.copy()
            for i, (sgn, _) in best_dir.items():
                if i != bi:
                    y[i] = min(max(y[i] + sgn * step, 0.0), 1.0)
            (fy,) = runner.run([y], "local")
            if fy < fx:
                x, fx = y, fy


def tune(controller_name: str, budget: int, workers: int = 2, seed: int = 1, scenario: str = "s1",
         progress=None, *, output: str | Path | None = None, horizon: float | None = None,
         base_gains: dict | None = None, weights: ObjectiveWeights | None = None,
         local_fraction: float = 0.25, popsize: int | None = None, feedforward: str = "velocity",
         write: bool = True, scheduler: str | None = None, engine=None, sigma0: float = 0.15,
         local: str = "compass", profile: str | None = None) -> TuneResult:
    """Tune `controller_name`'s SEARCH_SPACE on `scenario` with exactly `budget` closed-loop runs.

    seed: integer >= 0 (CMA-ES gets seed + 1: cma takes 0 as "seed from the clock").
    output: the gain file to write (default ./<controller>-tuned.toml); write=False writes nothing.
    horizon: truncate the scenario to its first `horizon` seconds (see the module docstring).
    base_gains: the gain dict the candidates take their unsearched gains from (default: the set tuned
    with this feedforward on the profile's machine, gateway.controllers.base.default_gain_set; without
    the feedforward, before that set exists, gains/<controller>.toml).
    sigma0: CMA-ES's initial step, as a share of the box (every coordinate spans 0 .. 1).
    profile: the hardware profile whose machine the runs are on (default bench: the paper's machine).
    local: the refinement, "compass" (the pattern search) or "cma" (CMA-ES restarted at the best point
    with sigma 0.04 and a population of 2 x workers, at least 4).
    workers > 1: the runs go to an embedded Dask LocalCluster of that many worker processes;
    scheduler: a Dask scheduler's address (tcp://HOST:8786) to send them to instead; engine: an
    exhil.running.engine.Engine already started (several tunings on one cluster). The results are taken in
    submission order, so the outcome does not depend on where or how fast the runs went.
    Returns a TuneResult; its `path` is the written file.
    """
    from gateway.controllers.base import default_gain_set, load_gains

    budget = int(budget)
    if budget < 1:
        raise BadValue("budget must be at least one evaluation")
    if local not in ("compass", "cma"):
        raise BadValue(f"local refinement {local!r}: use 'compass' or 'cma'")
    if not 0.0 <= local_fraction < 1.0:
        raise BadValue("local_fraction must be in [0, 1)")
    seed = int(seed)
    if seed < 0:
        raise BadValue("seed must be >= 0")
    workers = max(1, int(workers))
    space = search_space(controller_name)
    if base_gains is None:
        from exhil_lib.profile import load_profile
        name = default_gain_set(controller_name, feedforward, load_profile(profile).gains)
        try:
            base_gains = load_gains(name)
        except FileNotFoundError:
            base_gains = load_gains(controller_name)
    base = {k: v for k, v in base_gains.items() if k != "source"}
    weights = weights or ObjectiveWeights()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="exhil-tune-") as tmp:
        scen = short_scenario(scenario, horizon, tmp) if horizon is not None else scenario
        runner = _Runner(controller_name, space, base, scen, weights, feedforward, budget, workers, progress,
                         scheduler, engine, profile)
        try:
            if progress is not None:
                progress({"stage": "start", "i": 0, "n": budget, "objective": None, "best": None,
                          "best_metrics": None, "params": None, "elapsed_s": 0.0, "eta_s": None,
                          "error": None})
            pop = popsize or _default_popsize(space.dim, workers)
            n_local = int(round(local_fraction * budget))
            n_global = budget - n_local
            if n_local > 0 and n_global >= 1 + pop:
                n_global = 1 + ((n_global - 1) // pop) * pop    # the start + whole generations
                n_local = budget - n_global
            x0 = space.x0()
            runner.run([x0], "global")                       # the start point is candidate 1
            _cma_loop(runner, _cma(x0, sigma0, pop, seed + 1), "global", n_global - 1)
            if runner.left() > 0:
                if local == "compass":
                    _pattern_search(runner, runner.best[1], 0.1, 0.025, runner.left())
                else:
                    _cma_loop(runner, _cma(runner.best[1], 0.04, max(4, 2 * workers), seed + 2), "local",
                              runner.left())
        finally:
            runner.close()
    J, _, values, res = runner.best
    gains = candidate_gains(space, base, values)
    wall = time.perf_counter() - t_start
    result = TuneResult(controller_name, gains, values, J,
                        {k: res[k] for k in ("metrics", "tv", "tv_ff", "sat", "sat_ff", "terms")},
                        runner.done, budget, seed, wall, runner.history,
                        f"CMA-ES (sigma0 {sigma0:g}, population {pop}, {n_global} runs) then "
                        + ("a compass search" if local == "compass" else "a local CMA-ES")
                        + f" ({budget - n_global} runs)", feedforward=feedforward, profile=profile)
    if write:
        path = Path(output) if output is not None else Path(f"{controller_name}-tuned.toml")
        write_gain_file(path, gains, controller_name,
                        header=tune_header(result, scenario, horizon, weights, space),
                        description=f"tuned by exhil.studies.tune on {scenario}"
                        + (f" with profile {profile}" if profile else "")
                        + (f" ({horizon:g} s)" if horizon is not None else "")
                        + f", budget {budget}, seed {seed}, J = {J:.4f}")
        result.path = str(path)
    return result


# ---------------------------------------------------------------- gain files
def tune_header(result: TuneResult, scenario: str, horizon, weights: ObjectiveWeights,
                space: SearchSpace) -> list[str]:
    m = result.metrics["metrics"]
    lines = [
        f"{result.controller} gains obtained by exhil.studies.tune.tune() on {_dt.date.today().isoformat()}",
        f"scenario {scenario}" + (f" truncated to {horizon:g} s" if horizon is not None else "")
        + (f" on profile {result.profile}'s machine" if result.profile else "")
        + f", budget {result.budget} closed-loop runs (bus-free simulation), seed {result.seed},"
        f" {result.method}, {result.wall_s:.0f} s wall",
        f"objective J = {weights.rmse:g} RMSE_avg + {weights.maxe:g} MAXE_avg + {weights.saturation:g} excess"
        f" saturation share + {weights.chattering:g} command TV/s above {weights.chatter_allowance:g} x the"
        f" feedforward's + {weights.worst_maxe:g}"
        f" max(0, max MAXE - {weights.worst_maxe_limit:g} mm)  (mm)",
        f"best J = {result.objective:.4f}",
        f"feedforward: {result.feedforward}"
        + (" (the shared reference-velocity feedforward)" if result.feedforward == "velocity"
           else " (none: the feedback law supplies the whole command)"),
        f"searched: {', '.join(p.key for p in space.params)}",
    ]
    if m is not None:
        lines.append("result (mm):  " + "  ".join(
            f"{j} {m['joints'][j]['rmse_mm']:.3f} / {m['joints'][j]['maxe_mm']:.3f}" for j in JOINTS)
            + f"  average {m['average']['rmse_mm']:.3f} / {m['average']['maxe_mm']:.3f}  (RMSE / MAXE)")
        lines.append("command TV/s " + ", ".join(f"{v:.2f}" for v in result.metrics["tv"]) + " (feedforward "
                     + ", ".join(f"{v:.2f}" for v in result.metrics["tv_ff"]) + "), saturated share "
                     + ", ".join(f"{v:.4f}" for v in result.metrics["sat"]))
    return lines


def write_gain_file(path: str | Path, gains: dict, controller: str, header: list[str] = (),
                    description: str | None = None) -> Path:
    """Write a gain dict as gains/*.toml does: header comments, metadata, [common], [boom], [arm], [bucket]."""
    path = Path(path)
    out = [f"# {line}" if line else "#" for line in header]
    if out:
        out.append("")
    meta = {k: v for k, v in gains.items() if k not in SECTIONS and k != "source"}
    meta["controller"] = controller
    if description is not None:
        meta["description"] = description
    for k, v in meta.items():
        if not isinstance(v, (dict, list)):
            out.append(f"{k} = {toml_value(v)}")
    for s in SECTIONS:
        table = gains.get(s) or {}
        out.append("")
        out.append(f"[{s}]")
        for k in sorted(table):
            out.append(f"{k} = {toml_value(table[k])}")
    text = "\n".join(out) + "\n"
    tomllib.loads(text)        # refuse to write what cannot be read back
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def main(args) -> int:
    """`exhil tune`: the parsed arguments' search, its progress printed, the best gains written."""
    search_space(args.controller)           # an unknown controller is said before the header
    if args.profile:
        from exhil_lib.profile import load_profile
        load_profile(args.profile)          # an unknown profile too
    output = args.output or f"{args.controller}-tuned.toml"
    print(f"tune {args.controller} on {args.scenario.upper()}"
          + (f" on profile {args.profile}'s machine" if args.profile else "") + f", feedforward {args.feedforward}: {args.budget} "
          f"closed-loop runs (bus-free, "
          f"bit-identical to lockstep over the bus), {args.workers} workers, seed {args.seed}", flush=True)

    def progress(info):
        if info.get("stage") == "start":
            return
        best = info.get("best")
        eta = info.get("eta_s")
        print(f"[{info['i']}/{info['n']}] {info['stage']}: J {info['objective']:.4f}, best {best:.4f}"
              + (f", {info['elapsed_s']:.0f} s elapsed, about {eta:.0f} s left" if eta is not None else ""),
              flush=True)

    r = tune(args.controller, args.budget, workers=args.workers, seed=args.seed, scenario=args.scenario,
             progress=progress, output=output, horizon=args.horizon, feedforward=args.feedforward,
             scheduler=args.scheduler, profile=args.profile)
    a = r.metrics["metrics"]["average"]
    print(f"best J {r.objective:.4f}: {args.scenario.upper()} average RMSE {a['rmse_mm']:.3f} mm, "
          f"MAXE {a['maxe_mm']:.3f} mm; wrote {r.path}")
    return 0
