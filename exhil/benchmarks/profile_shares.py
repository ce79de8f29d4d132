"""The share of each function in a py-spy profile, within the samples under one root function.

    py-spy record -r 1000 --nonblocking -f raw -o p.txt -- python -m exhil.benchmarks.profile_shares --run sim
    python -m exhil.benchmarks.profile_shares p.txt [--root measured_runs] [--top 25] [--lines]

py-spy's raw output is one line per distinct stack ("frame;frame;...;leaf COUNT", each frame
"function (file:line)"). A function's inclusive share is the fraction of the root's samples whose stack
holds it (each sample counted once however deep the recursion); its own share, of those in which it is
the leaf. Compiled code (numba) has no Python frame: its time is the own time of the line that calls it
(--lines shows the own share per line).

`--run sim|realistic|lockstep` is what to profile: one warm-up run (imports, caches, compiled code
loaded), then three measured ones inside `measured_runs` (the default root): the bus-free S1
simulation on the bench or the realistic machine, or S1 in lockstep on the embedded bus with all three
nodes in one process. docs/performance.md has the figures.

    python -m exhil.benchmarks.profile_shares --costs

prints what one bus-free S1 run (FO-ASTSMC) costs in CPU, measured in several ways, on the bench and the
realistic machine: warm (the thread's CPU, median of 3), the same run under cProfile, a fresh process
(imports, numba's cache, the run: its children's CPU), and the plant kernel alone over the run's own
plant inputs (exhil.campaign.benchmark's replay), each also as a multiple of the kernel's.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter

_FRAME = re.compile(r"^(?P<func>.*?) \((?P<file>[^()]*?)(?::(?P<line>\d+))?\)$")


def _parse(frame: str) -> tuple[str, str, str]:
    m = _FRAME.match(frame)
    if not m:
        return frame, "", ""
    path = m["file"]
    for marker in ("site-packages/", "/wt/", "/main/"):
        if marker in path:
            path = path.split(marker, 1)[1]
            if marker != "site-packages/":
                path = path.split("/", 1)[-1]
    return m["func"], path, m["line"] or ""


def shares(lines, root: str) -> dict:
    """{"samples": n under root, "inclusive": Counter(function -> samples), "own": Counter, "own_lines": Counter}."""
    inclusive, own, own_lines = Counter(), Counter(), Counter()
    total = 0
    for raw in lines:
        raw = raw.rstrip("\n")
        if not raw:
            continue
        stack, _, count = raw.rpartition(" ")
        try:
            n = int(count)
        except ValueError:
            continue
        frames = [_parse(f) for f in stack.split(";")]
        names = [f"{func} ({path})" for func, path, _ in frames]
        try:
            start = next(i for i, (func, _, _) in enumerate(frames) if func == root or func.endswith("." + root))
        except StopIteration:
            continue
        total += n
        for name in set(names[start:]):
            inclusive[name] += n
        own[names[-1]] += n
        func, path, line = frames[-1]
        own_lines[f"{func} ({path}:{line})"] += n
    return {"samples": total, "inclusive": inclusive, "own": own, "own_lines": own_lines}


def _profiled_run(what: str) -> None:
    import time

    from exhil.running.run import RunConfig, resolve_profile

    if what in ("sim", "realistic"):
        from exhil.running.sim import simulate
        cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile=None if what == "sim" else "realistic")
        profile = resolve_profile(cfg)

        def once():
            simulate(cfg, profile=profile)
    elif what == "lockstep":
        from exhil.running.run import run_embedded_lockstep
        cfg = RunConfig(scenario="s1", controller="fo-astsmc")
        profile = resolve_profile(cfg)

        def once():
            run_embedded_lockstep(cfg, profile)
    else:
        raise SystemExit(f"--run: one of sim, realistic, lockstep, not {what!r}")
    def measured_runs():
        for _ in range(3):
            once()

    once()                       # warm-up: imports, caches, compiled code loaded
    t0 = time.process_time()
    measured_runs()
    print(f"{what}: {(time.process_time() - t0) / 3:.3f} s of process CPU a run (under the profiler)")


def _costs() -> None:
    import cProfile
    import resource
    import statistics
    import subprocess
    import time

    from exhil.campaign.benchmark import _sample_and_kernel
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job
    from exhil.campaign.spec import load_campaign
    from exhil.running.run import RunConfig
    from exhil.running.sim import simulate

    for profile, name in ((None, "tolerances"), ("realistic", "realistic-tolerances")):
        cfg = RunConfig(scenario="s1", controller="fo-astsmc", profile=profile)
        simulate(cfg)
        warm = []
        for _ in range(3):
            t0 = time.thread_time()
            simulate(cfg)
            warm.append(time.thread_time() - t0)
        c = load_campaign(name)
        r = _sample_and_kernel(make_job(c, 0, base_scenarios(c), gain_dicts(c)), 3)
        kernel = statistics.median(r["kernel_cpu_s_each"])
        prof = cProfile.Profile()
        t0 = time.thread_time()
        prof.enable()
        simulate(cfg)
        prof.disable()
        profiled = time.thread_time() - t0
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-c", "from exhil.running.run import RunConfig\nfrom exhil.running.sim import simulate\n"
                        f"simulate(RunConfig(scenario='s1', controller='fo-astsmc', profile={profile!r}))"], check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        fresh = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        sample = statistics.median(r["sample_cpu_s_each"])
        figures = [("simulate, warm", statistics.median(warm)), (f"run_sample ({name} 0)", sample),
                   ("simulate under cProfile", profiled), ("a fresh process", fresh)]
        print(f"{profile or 'bench'}: the plant kernel alone {kernel:.3f} s ({1e6 * kernel / r['periods']:.1f} us a "
              f"period); " + ", ".join(f"{k} {v:.3f} s (x{v / kernel:.1f})" for k, v in figures), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("profile", nargs="?", help="py-spy's raw output (-f raw)")
    ap.add_argument("--root", default="measured_runs", help="only samples under this function (default: the "
                                                            "measured runs of --run)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--lines", action="store_true", help="also the own share of each source line")
    ap.add_argument("--run", help="instead: run this under the profiler (sim, realistic, lockstep)")
    ap.add_argument("--costs", action="store_true", help="instead: what one bus-free S1 run costs, several ways")
    a = ap.parse_args(argv)
    if a.costs:
        _costs()
        return 0
    if a.run:
        _profiled_run(a.run)
        return 0
    if not a.profile:
        ap.error("give py-spy's raw output, or --run")
    with open(a.profile) as f:
        s = shares(f, a.root)
    n = s["samples"]
    if not n:
        print(f"no sample under {a.root!r}", file=sys.stderr)
        return 2
    print(f"{n} samples under {a.root}")
    print(f"{'inclusive':>9s} {'own':>6s}  function")
    for name, c in s["inclusive"].most_common(a.top):
        print(f"{100 * c / n:8.1f}% {100 * s['own'][name] / n:5.1f}%  {name}")
    if a.lines:
        print("\nown share by line:")
        for name, c in s["own_lines"].most_common(a.top):
            print(f"{100 * c / n:8.1f}%  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
