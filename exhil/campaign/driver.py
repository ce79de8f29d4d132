"""Running a campaign: every sample not yet in its table, through the engine, rows written as they come.

    summary = run_campaign(load_campaign("tolerances"), "out/", workers=None, progress=print)

A second call on the same folder runs only what is missing. A sample the engine could not run (its
workers died Dask's allowed failures + 1 times, or its job failed outside the sample's own run, e.g. a
worker without this package) is not written: the summary counts it as lost and the next call runs it
again. A sample whose own run fails is a row with its reason (exhil/campaign/runner.py).

Before the samples, each worker runs the first one up to its scenario's first waypoint (loading the
compiled code), and once each has run a sample the time the whole will take is estimated from their
times (`on_estimate`; `exhil campaign` says it, and asks before a long one).

A worker that leaves the cluster mid-campaign (killed, out of memory, its machine gone) is said as soon
as it is seen (the progress line after it) and in the summary (`workers_lost`: which worker, when, the
samples it held, which Dask ran again elsewhere); each invocation's account, those included, is
kept in campaign.json's `runs`, which the report lists.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from exhil.campaign.runner import base_scenarios, gain_dicts, make_job, run_sample
from exhil.campaign.spec import Campaign, check_campaign
from exhil.campaign.table import ResultTable


@dataclass
class Progress:
    total: int                 # samples in the campaign
    already: int               # found in the table at the start
    todo: int                  # to run in this call
    ran: int = 0
    failed: int = 0
    lost: int = 0
    t0: float = field(default_factory=time.perf_counter)
    workers_lost: list = field(default_factory=list)    # Engine.workers_lost() entries seen so far
    news: list = field(default_factory=list)            # lines to say with the next progress line

    @property
    def done(self) -> int:
        return self.already + self.ran

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def rate(self) -> float:
        """Samples per second in this call."""
        return self.ran / self.elapsed_s if self.ran and self.elapsed_s > 0 else 0.0

    @property
    def eta_s(self) -> float | None:
        left = self.todo - self.ran - self.lost
        return left / self.rate if self.rate > 0 else None

    def line(self) -> str:
        eta = self.eta_s
        left = "" if eta is None else f", about {_duration(eta)} left"
        news, self.news = self.news, []
        return "\n".join([*news, f"[{self.done}/{self.total}] {100.0 * self.done / self.total:.1f} %, "
                                 f"{self.rate:.2f} samples/s{left}, {self.failed} failed"
                                 + (f", {self.lost} lost" if self.lost else "")])


def worker_loss_line(w: dict) -> str:
    """One worker that left, in words."""
    how = "was retired" if w["expected"] else "died"
    held = (f" holding sample{'s' if len(w['running']) > 1 else ''} {', '.join(map(str, w['running']))} "
            f"(running or queued on it): run again on another worker" if w["running"]
            else " (it held no sample of this campaign)")
    return f"worker {w['worker']} {how} at {time.strftime('%H:%M:%S', time.localtime(w['at']))}{held}"


def _duration(s: float) -> str:
    s = int(math.ceil(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


@dataclass
class Estimate:
    """How long the samples to run will take here: from the first samples' own times (each worker warmed
    up first), or before any ran, from the rows already in the table."""
    samples: int            # to run
    workers: int
    per_sample_s: float     # the median sample's own time, s
    basis: str              # where per_sample_s comes from, in words

    @property
    def seconds(self) -> float:
        return self.samples * self.per_sample_s / max(self.workers, 1)

    def line(self) -> str:
        return (f"estimated time here: about {_duration(self.seconds)} for {self.samples} samples on "
                f"{self.workers} worker{'s' if self.workers > 1 else ''} ({self.per_sample_s:.1f} s a sample, "
                f"{self.basis})")


def table_estimate(campaign: Campaign, out: str | Path, todo: int, workers: int) -> Estimate | None:
    """Before a resumed campaign starts: the estimate from its table's rows (None: none there yet)."""
    import statistics

    from exhil.campaign.table import finite, read_rows

    path = Path(out) / "samples.csv"
    times = [r["wall_s"] for r in read_rows(path) if finite(r.get("wall_s"))] if path.exists() else []
    if not times or not todo:
        return None
    return Estimate(todo, workers, statistics.median(times), f"the median of the {len(times)} samples in the table")


def _warm_up(job: dict) -> float:
    """On a worker: a short run of the campaign's first sample, so that a sample's time is its run's
    alone from then on: a process's first run loads the compiled simulation loop (exhil/running/sim_loop.py)
    from numba's cache, or compiles it once (about 12 s here) and writes the cache the other workers and
    the next campaigns load."""
    from exhil.campaign.runner import run_sample

    return run_sample(job)["wall_s"]


def warm_up_job(job: dict) -> dict:
    """The job cut to its scenario's first waypoint (0.65 s of S1)."""
    from exhil.studies.tune import truncated_scenario

    sc = job["scenario_content"]
    first = min(float(w["t"]) for ph in sc["phases"] for w in ph["waypoints"])
    return {**job, "scenario_content": truncated_scenario(sc, first, job["scenario"])}


def run_campaign(campaign: Campaign, out: str | Path, *, engine=None, workers: int | None = None,
                 scheduler: str | None = None, over_bus: bool = False, progress=None, on_row=None,
                 every_s: float = 5.0, samples=None, on_estimate=None, warm_up: bool = True) -> dict:
    """Run the samples of `campaign` (or only those in `samples`) missing from out/samples.csv.
    engine: an Engine already started (else one is made from workers / scheduler, and closed after).
    progress(Progress) is called after the first sample and then at most every `every_s` s, and at the
    end; on_row(row, engine) after each row is written. on_estimate(Estimate), once each worker has
    run one sample: the time the whole will take here; if it returns False the campaign stops there
    (the samples done are in the table; the next call resumes). warm_up: each worker first runs the
    first sample up to its first waypoint, its node logs quieted.
    Returns {"total", "already", "ran", "failed", "lost", "engine_errors", "wall_s", "table", "workers_lost"}."""
    from exhil.running.engine import Engine

    check_campaign(campaign)
    table = ResultTable(out, campaign)
    done = table.open()
    try:
        wanted = range(campaign.size) if samples is None else sorted({int(k) for k in samples})
        for k in wanted if samples is not None else ():
            campaign.locate(k)                    # a clear error for a sample out of range
        todo = [k for k in wanted if k not in done]
        p = Progress(campaign.size, len(done), len(todo))
        engine_errors: list[str] = []
        started = time.time()

        def check_workers():
            seen = engine.workers_lost()
            for w in seen[len(p.workers_lost):]:
                p.news.append(worker_loss_line(w))
            p.workers_lost = seen

        if todo:
            scenarios, gains = base_scenarios(campaign), gain_dicts(campaign)
            jobs = [make_job(campaign, k, scenarios, gains, over_bus=over_bus) for k in todo]
            own = engine is None
            engine = engine or Engine(workers, scheduler).start()
            n_workers = engine.worker_count()
            if warm_up:              # (the bench warms its workers itself, outside its timing)
                engine.quiet_node_logs()
                t_warm = time.perf_counter()
                engine.on_every_worker(_warm_up, warm_up_job(jobs[0]))
                p.news.append(f"each worker loaded the compiled simulation once ({time.perf_counter() - t_warm:.1f} s; "
                              f"compiled and cached on a first run), not counted in the time left")
            p.t0 = time.perf_counter()           # the rate and time left count from the first submission
            finished = False
            first_times: list[float] = []
            try:
                last = -math.inf
                for d in engine.stream(run_sample, jobs, todo):
                    if d.lost or d.error is not None:
                        # the engine's failure, not the sample's (run_sample returns those as rows):
                        # not written, so that the next invocation runs it again
                        p.lost += 1
                        if d.error is not None and len(engine_errors) < 5:
                            engine_errors.append(f"sample {d.name}: {type(d.error).__name__}: {d.error}")
                        continue
                    row = d.result
                    table.append(row)
                    p.ran += 1
                    p.failed += row["status"] != "ok"
                    if on_row is not None:
                        on_row(row, engine)
                    if progress is not None and (p.ran == 1 or time.perf_counter() - last >= every_s):
                        last = time.perf_counter()
                        check_workers()
                        progress(p)
                    if on_estimate is not None and len(first_times) < min(n_workers, len(todo)):
                        first_times.append(row["wall_s"])
                        if len(first_times) == min(n_workers, len(todo)):
                            import statistics
                            n = len(first_times)
                            e = Estimate(len(todo), n_workers, statistics.median(first_times),
                                         f"the median of the first {n} here" if n > 1 else "the first one here")
                            if on_estimate(e) is False:
                                break
                else:
                    finished = True
            finally:
                try:
                    check_workers()
                except Exception:  # noqa: BLE001 - stopped or the scheduler gone: what was seen stands
                    pass
                table.record_run({
                    "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)),
                    "client": socket.gethostname(), "engine": scheduler or "embedded", "workers": n_workers,
                    "mode": "bus" if over_bus else "sim", "finished": finished, "ran": p.ran,
                    "failed": p.failed, "lost": p.lost, "wall_s": round(p.elapsed_s, 1),
                    "workers_lost": [{**w, "at": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(w["at"]))}
                                     for w in p.workers_lost]})
                if own:
                    engine.close()
        if progress is not None:
            progress(p)
        return {"total": p.total, "already": p.already, "ran": p.ran, "failed": p.failed, "lost": p.lost,
                "engine_errors": engine_errors, "wall_s": p.elapsed_s, "table": str(table.path),
                "workers_lost": p.workers_lost}
    finally:
        table.close()
