"""`exhil campaign --benchmark [--json F]`: what the engine gives and what it costs, on this machine.

- samples/s with 1 and with 2 workers of the embedded LocalCluster: the same N samples of the campaign
  (the first N), through the whole campaign path (submission, scheduling, results streamed into a table
  with progress), each cluster started and warmed up (imports, the plant's compiled code) beforehand;
  `speedup` is the median over the repetitions of T(1 worker) / T(2 workers), taken in alternation so
  that the machine's drift falls on both alike.
- the engine's overhead, `overhead_fraction`: with 1 worker, the time of the campaign run that the worker
  did not spend in a sample (scheduling, serialisation, result streaming, the table) as a fraction of
  the time it did: (T(1 worker) - sum of the samples' own times) / that sum, the samples' times measured
  in the worker during the same run (so the machine's drift between runs does not enter). Median over
  the repetitions.
- beside it, once, the same N samples run back to back by one task in that worker (the bare loop): if
  the samples' own times under the engine match it, the engine does not slow the runs themselves (a
  comparison across runs, so as noisy as the machine); and the bare loop in both workers of the 2-worker
  cluster at once: `machine_ceiling` = 2 T(bare) / T(both at once), what the machine's two cores give by
  themselves with no engine between the samples, the most any engine could reach.

- per sample (`per_sample.<profile>`), in the 1-worker cluster's worker: the CPU time of one bus-free
  S1 sample (FO-ASTSMC; the first such sample of `tolerances` on the bench, of `realistic-tolerances` on
  the realistic machine), from its job to its row (`run_sample`), and the plant kernel's own CPU time for
  the same periods: the sample's plant inputs (each period's valve commands and rod loads, recorded in one
  more run of it) replayed through the compiled kernel alone (`exhil.benchmarks.plant.kernel_replay`),
  which must end in the sample's own final plant state, bit for bit (`kernel_replay_equals_sample`): the
  kernel did exactly the sample's work. The kernel alone runs with its data in cache, so this is the
  least the kernel could cost inside the sample and `sample_over_kernel` the most the rest costs
  against it. Both are the worker thread's CPU time (`time.thread_time`: the worker's other threads and
  the machine's other processes do not count), alternated `--benchmark-repeats` times, medians.

The machine is shared and noisy: medians of `--benchmark-repeats` repetitions; for every run, how many
cores the rest of the machine used meanwhile (the machine's busy CPU time, steal included, less this
process's and its workers', over the run's time), and the load average before and after.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

SPEEDUP_TARGET = 1.7
OVERHEAD_TARGET = 0.05
QUIET = 0.15        # cores: a run during which the rest of the machine used less than this was left alone
#: per_sample: profile -> the shipped campaign whose first S1 FO-ASTSMC sample is measured
PER_SAMPLE_CAMPAIGNS = (("bench", "tolerances"), ("realistic", "realistic-tolerances"))
SAMPLE_OVER_KERNEL_TARGET = 2.0     # issue 24: a sample's CPU time at most 2x the plant kernel's


def _bare_loop(jobs: list) -> float:
    """On a worker: the jobs' runs back to back, nothing else; their total time, s."""
    from exhil.campaign.runner import run_sample

    t0 = time.perf_counter()
    for job in jobs:
        run_sample(job)
    return time.perf_counter() - t0


def _cpu_now() -> tuple[float, float]:
    """(CPU seconds the whole machine has been busy, those of this process and its children: the
    workers). Busy includes the hypervisor's steal: time this VM's cores were not ours."""
    import psutil

    t = psutil.cpu_times()
    busy = t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0) + getattr(t, "steal", 0.0)
    me = psutil.Process()
    ours = 0.0
    for p in [me, *me.children(recursive=True)]:
        try:
            c = p.cpu_times()
            ours += c.user + c.system
        except psutil.Error:          # a process that ended meanwhile
            pass
    return busy, ours


def _sample_and_kernel(job: dict, repeats: int) -> dict:
    """On a worker: the sample's own CPU time and the plant kernel's for the same periods (the module's
    docstring), alternated `repeats` times."""
    import numpy as np

    from exhil.campaign.runner import run_sample
    from exhil.studies.plant_accuracy import recorded_plants
    from exhil.benchmarks.plant import kernel_replay
    from plant_server.model import ExcavatorPlant

    with recorded_plants() as plants:              # one more run of the sample: its plant's inputs
        row = run_sample(job)
    if not plants or plants[-1].recorded["dt"] is None:
        raise RuntimeError("the sample stepped no plant built through plant_server.model.ExcavatorPlant")
    recorded = plants[-1]
    r = recorded.recorded
    fresh = ExcavatorPlant(recorded.machine)
    fresh.reset(r["start"], r["start_forces"])
    commands, forces = np.array(r["commands"]), np.array(r["forces"])
    sample, kernel = [], []
    for _ in range(repeats):
        t0 = time.thread_time()
        again = run_sample(job)
        sample.append(time.thread_time() - t0)
        k = kernel_replay(fresh, r["dt"], commands, forces, clock=time.thread_time)
        kernel.append(k["cpu_s"][0])
    return {"sample": job["sample"], "scenario": job["scenario"], "controller": job["controller"],
            "status": row["status"], "same_result": again["rmse_mm"] == row["rmse_mm"],
            "periods": len(commands), "substeps": k["substeps"], "scheme": recorded.machine.integration.scheme,
            "sample_cpu_s_each": sample, "kernel_cpu_s_each": kernel,
            "kernel_replay_equals_sample": bool(np.array_equal(k["state"], recorded.state_vector()))}


def per_sample(engine, repeats: int, progress=print) -> dict:
    """per_sample.<profile> (the module's docstring), run in one worker of `engine`."""
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job
    from exhil.campaign.spec import load_campaign

    out = {}
    for profile, name in PER_SAMPLE_CAMPAIGNS:
        c = load_campaign(name)
        k = next(k for k in range(c.size) if c.locate(k)[1:] == ("s1", "fo-astsmc"))
        job = make_job(c, k, base_scenarios(c), gain_dicts(c))
        worker = next(iter(engine.client.scheduler_info()["workers"]))
        r = engine.client.submit(_sample_and_kernel, job, repeats, workers=[worker], pure=False).result()
        ratios = [a / b for a, b in zip(r["sample_cpu_s_each"], r["kernel_cpu_s_each"])]
        r.update(campaign=name, sample_cpu_s=statistics.median(r["sample_cpu_s_each"]),
                 kernel_cpu_s=statistics.median(r["kernel_cpu_s_each"]), sample_over_kernel=statistics.median(ratios),
                 sample_over_kernel_each=ratios, clock="time.thread_time in the worker")
        r["kernel_us_per_period"] = 1e6 * r["kernel_cpu_s"] / r["periods"]
        out[profile] = r
        progress(f"  per sample, {profile}: {name} sample {k} (S1, fo-astsmc, {r['periods']} periods): "
                 f"{r['sample_cpu_s']:.3f} s CPU, the plant kernel alone {r['kernel_cpu_s']:.3f} s "
                 f"({r['kernel_us_per_period']:.1f} us a period, {r['substeps']} substeps): "
                 f"x{r['sample_over_kernel']:.2f}; the kernel's replay ends in the sample's state: "
                 f"{r['kernel_replay_equals_sample']}")
    return out


def _warm(job) -> float:
    from exhil.campaign.runner import run_sample

    return run_sample(job)["wall_s"]


def measure(campaign, *, samples: int = 16, repeats: int = 3, over_bus: bool = False, sample_repeats: int = 3,
            progress=print) -> dict:
    from exhil.campaign.driver import run_campaign
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job
    from exhil.campaign.spec import check_campaign
    from exhil.running.engine import Engine

    check_campaign(campaign)
    n = min(int(samples), campaign.size)
    if n < 2:
        raise ValueError("the bench needs at least 2 samples")
    ks = list(range(n))
    scen, gains = base_scenarios(campaign), gain_dicts(campaign)
    jobs = [make_job(campaign, k, scen, gains, over_bus=over_bus) for k in ks]
    load_before = os.getloadavg()
    runs = {1: [], 2: []}
    bare, in_worker = [], []            # the bare loop; the samples' own times in the 1-worker runs
    in_workers = {1: [], 2: []}         # the samples' own times, summed, per run
    others = {1: [], 2: []}             # cores the rest of the machine used meanwhile, on average
    with Engine(1) as e1, Engine(2) as e2, tempfile.TemporaryDirectory(prefix="exhil-bench-") as tmp:
        for e in (e1, e2):                     # every worker: imports and compiled code loaded
            e.wait_for_workers(e.workers)
            e.client.gather([e.client.submit(_warm, jobs[0], workers=[w], pure=False)
                             for w in e.client.scheduler_info()["workers"]])
        for r in range(repeats):
            for w, e in ((1, e1), (2, e2)):
                busy0, ours0 = _cpu_now()
                t0 = time.perf_counter()
                rows = []
                s = run_campaign(campaign, Path(tmp) / f"r{r}-w{w}", engine=e, over_bus=over_bus, samples=ks,
                                 on_row=lambda row, _: rows.append(row), warm_up=False)
                t = time.perf_counter() - t0
                busy1, ours1 = _cpu_now()
                if s["ran"] != n:
                    raise RuntimeError(f"bench: {s['ran']} of {n} samples ran")
                runs[w].append(t)
                in_workers[w].append(sum(row["wall_s"] for row in rows))
                others[w].append(max(0.0, (busy1 - busy0) - (ours1 - ours0)) / t)
                if w == 1:
                    in_worker.append(in_workers[1][-1])
                progress(f"  repetition {r + 1}/{repeats}: {w} worker{'s' if w > 1 else ''} {t:.2f} s "
                         f"({n / t:.3f} samples/s, a sample {in_workers[w][-1] / n:.2f} s; the rest of the "
                         f"machine used {others[w][-1]:.2f} cores)")
        # once, side checks: the bare loop in the 1-worker cluster, then in both workers of the other at
        # the same time (no engine between the samples): what this machine's 2 cores give by themselves
        t_bare = e1.client.submit(_bare_loop, jobs, pure=False).result()
        bare.append(t_bare)
        progress(f"  bare loop in the worker {t_bare:.2f} s")
        busy0, ours0, t0 = *_cpu_now(), time.perf_counter()
        pair = e2.client.gather([e2.client.submit(_bare_loop, jobs, workers=[w], pure=False)
                                 for w in e2.client.scheduler_info()["workers"]])
        busy1, ours1 = _cpu_now()
        others_pair = max(0.0, (busy1 - busy0) - (ours1 - ours0)) / (time.perf_counter() - t0)
        ceiling = 2.0 * t_bare / max(pair)
        progress(f"  bare loops in both workers at once {', '.join(f'{x:.2f}' for x in pair)} s: 2 cores give "
                 f"{ceiling:.2f} x one with no engine at all (the rest of the machine used {others_pair:.2f} cores)")
        costs = per_sample(e1, sample_repeats, progress) if sample_repeats else {}
    t1, t2 = statistics.median(runs[1]), statistics.median(runs[2])
    ratios = [a / b for a, b in zip(runs[1], runs[2])]
    # the repetitions in which the rest of the machine left both runs alone (under QUIET cores)
    quiet = [x for x, o1, o2 in zip(ratios, others[1], others[2]) if o1 < QUIET and o2 < QUIET]
    overheads = [(a - b) / b for a, b in zip(runs[1], in_worker)]
    return {
        "campaign": campaign.name, "samples": n, "repeats": repeats, "mode": "bus" if over_bus else "sim",
        "cpu_count": os.cpu_count(),
        "samples_per_s_1_worker": n / t1, "samples_per_s_2_workers": n / t2,
        "speedup": statistics.median(ratios), "speedup_each": ratios,
        "speedup_quiet": statistics.median(quiet) if quiet else None, "quiet_repetitions": len(quiet),
        "overhead_fraction": statistics.median(overheads), "overhead_each": overheads,
        "overhead_ms_per_sample": 1000.0 * statistics.median(a - b for a, b in zip(runs[1], in_worker)) / n,
        "sample_s": statistics.median(in_worker) / n,
        "samples_under_engine_vs_bare_loop": statistics.median(in_worker) / bare[0],
        "machine_ceiling": ceiling, "t_bare_loops_in_both_workers_s": pair, "other_cores_ceiling": others_pair,
        "t_1_worker_s": runs[1], "t_2_workers_s": runs[2], "t_bare_loop_s": bare,
        "t_samples_1_worker_s": in_workers[1], "t_samples_2_workers_s": in_workers[2],
        "other_cores_1_worker": others[1], "other_cores_2_workers": others[2],
        "other_cores_median": statistics.median(others[1] + others[2]),
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "per_sample": costs,
        "targets": {"speedup": SPEEDUP_TARGET, "overhead_fraction": OVERHEAD_TARGET,
                    "sample_over_kernel": SAMPLE_OVER_KERNEL_TARGET},
    }


def main(campaign, args) -> int:
    n = args.benchmark_samples
    print(f"campaign benchmark: the first {min(n, campaign.size)} samples of {campaign.name} "
          f"({'over the bus' if args.over_bus else 'bus-free'}), {args.benchmark_repeats} repetitions, "
          f"embedded clusters of 1 and 2 workers; load average {os.getloadavg()[0]:.2f}", flush=True)
    r = measure(campaign, samples=n, repeats=args.benchmark_repeats, over_bus=args.over_bus,
                sample_repeats=args.benchmark_repeats, progress=lambda line: print(line, flush=True))
    print(f"1 worker:  {r['samples_per_s_1_worker']:.3f} samples/s (a sample takes {r['sample_s']:.2f} s)")
    print(f"2 workers: {r['samples_per_s_2_workers']:.3f} samples/s")
    print(f"speedup {r['speedup']:.2f} (median of {', '.join(f'{x:.2f}' for x in r['speedup_each'])}; "
          f"target >= {SPEEDUP_TARGET}); this machine's 2 cores by themselves, no engine: "
          f"{r['machine_ceiling']:.2f} x one")
    if r["speedup_quiet"] is not None:
        print(f"speedup in the {r['quiet_repetitions']} repetitions the rest of the machine left alone (under "
              f"{QUIET:g} cores in both runs): {r['speedup_quiet']:.2f}")
    else:
        print(f"no repetition had the machine to itself (under {QUIET:g} other cores in both runs)")
    print(f"engine overhead {100 * r['overhead_fraction']:.2f} % of a sample's time, "
          f"{r['overhead_ms_per_sample']:.1f} ms a sample (median of "
          f"{', '.join(f'{100 * x:.2f}' for x in r['overhead_each'])} %; target <= {100 * OVERHEAD_TARGET:g} %)")
    print(f"the rest of the machine used {r['other_cores_median']:.2f} of its {r['cpu_count']} cores meanwhile "
          f"(median over the runs): the speedup is only the engine's when that is near 0")
    print(f"the samples' own times under the engine / the same samples in a bare loop: "
          f"{r['samples_under_engine_vs_bare_loop']:.3f}")
    for profile, c in r["per_sample"].items():
        print(f"a bus-free S1 sample, {profile}: {c['sample_cpu_s']:.3f} s CPU against the plant kernel's "
              f"{c['kernel_cpu_s']:.3f} s for the same periods: x{c['sample_over_kernel']:.2f} (median of "
              f"{', '.join(f'{x:.2f}' for x in c['sample_over_kernel_each'])}; target <= {SAMPLE_OVER_KERNEL_TARGET:g})")
    print(f"load average before {r['load_average_before'][0]:.2f}, after {r['load_average_after'][0]:.2f} "
          f"({r['cpu_count']} cores)")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
