"""`exhil campaign` and `exhil run --sample CAMPAIGN:K`."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from exhil_lib.errors import BadValue, positive

LONG_S = 1800       # s: a campaign estimated to take longer is asked about (at a terminal) or warned of


def add_parser(sub) -> None:
    c = sub.add_parser("campaign", help="robustness campaign: machines drawn from tolerances x scenarios x "
                                        "controllers, on Dask; a table of every sample and a report")
    c.add_argument("campaign", nargs="?", default="tolerances",
                   help="a campaign name in campaigns/ or a TOML path (default: tolerances)")
    c.add_argument("--out", help="folder of samples.csv, campaign.json, report.md and report.png "
                                 "(default: ./campaign-NAME); run again on it to resume")
    c.add_argument("--workers", type=positive(int), help="worker processes of the embedded Dask cluster (default: all cores)")
    c.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="send the samples to this Dask scheduler instead of an embedded cluster")
    c.add_argument("--over-bus", action="store_true",
                   help="run each sample in lockstep over the embedded CAN bus instead of the bus-free "
                        "simulation (the same numbers, about 6x slower; the supervisor can latch faults)")
    c.add_argument("--draws", type=positive(int), help="machines to draw instead of the file's `draws` (more extends "
                                             "a finished campaign, fewer runs its first part)")
    c.add_argument("--horizon", type=positive(float),
                   help="only the first HORIZON s of each scenario (quick looks; default folder "
                        "./campaign-NAME-HORIZONs); rerun a sample with `exhil run --sample NAME:K --horizon H`")
    c.add_argument("--yes", "-y", action="store_true",
                   help=f"do not ask before a campaign estimated to take over {LONG_S // 60} min here")
    c.add_argument("--report-only", action="store_true", help="only write the report from the table")
    c.add_argument("--benchmark", action="store_true",
                   help="measure samples/s on 1 and 2 workers and the engine's overhead (writes nothing else)")
    c.add_argument("--json", help="--benchmark: write the figures as JSON to this file")
    c.add_argument("--benchmark-samples", type=positive(int), default=16, help="--benchmark: samples per measurement (default 16)")
    c.add_argument("--benchmark-repeats", type=positive(int), default=3, help="--benchmark: repetitions, medians reported (default 3)")
    c.set_defaults(func=main)


def _campaign(args):
    from exhil.campaign.spec import load_campaign

    campaign = load_campaign(args.campaign)
    if args.draws is not None:
        campaign = dataclasses.replace(campaign, draws=int(args.draws))
    if getattr(args, "horizon", None) is not None:
        campaign = dataclasses.replace(campaign, horizon=float(args.horizon))
    return campaign


def _confirm(e, args) -> bool:
    """Say the estimate; before a long campaign, ask at a terminal (or warn when nobody can answer)."""
    print(e.line(), flush=True)
    if e.seconds <= LONG_S or args.yes:
        return True
    fewer = ("--draws N runs fewer machines (more extend a campaign later), --horizon H a shorter cycle, "
             "--scheduler a cluster")
    if not sys.stdin.isatty():
        print(f"warning: this campaign takes over {LONG_S // 60} min here ({fewer}); Ctrl-C stops it, the same "
              f"command resumes", flush=True)
        return True
    try:
        answer = input(f"that is long ({fewer}). Go on? [y/N] ")
    except EOFError:
        answer = ""
    return answer.strip().lower() in ("y", "yes")


def main(args) -> int:
    campaign = _campaign(args)
    if args.json and not args.benchmark:
        raise BadValue("--json is for --benchmark (a campaign writes its table and report in --out)")
    if args.benchmark:
        from exhil.campaign.benchmark import main as benchmark_main
        return benchmark_main(campaign, args)
    out = Path(args.out or f"campaign-{campaign.name}"
               + (f"-{args.horizon:g}s" if args.horizon is not None else ""))
    lost, summary = 0, {}
    if not args.report_only:
        import os

        from exhil.campaign.driver import run_campaign, table_estimate
        where = args.scheduler or f"an embedded Dask cluster ({args.workers or 'all'} cores)"
        print(f"campaign {campaign.name}: {campaign.draws} machines x {len(campaign.scenarios)} scenarios x "
              f"{len(campaign.controllers)} controllers = {campaign.size} samples, "
              f"{'over the embedded bus' if args.over_bus else 'bus-free (bit-identical to the bus)'}"
              + (f", the first {campaign.horizon:g} s of each scenario" if campaign.horizon is not None else "")
              + f", on {where}; table {out / 'samples.csv'}", flush=True)
        if not args.scheduler and (out / "campaign.json").exists():
            from exhil.campaign.table import read_rows
            done = {r["sample"] for r in read_rows(out / "samples.csv")} if (out / "samples.csv").exists() else set()
            e = table_estimate(campaign, out, campaign.size - len(done & set(range(campaign.size))),
                               args.workers or os.cpu_count() or 1)
            if e is not None:
                print(e.line(), flush=True)
        asked = {}

        def on_estimate(e):
            asked["go"] = _confirm(e, args)
            return asked["go"]

        try:
            summary = run_campaign(campaign, out, workers=args.workers, scheduler=args.scheduler,
                                   over_bus=args.over_bus, progress=lambda p: print(p.line(), flush=True),
                                   on_estimate=on_estimate)
        except KeyboardInterrupt:
            print(f"\nstopped: every finished sample is in {out / 'samples.csv'}; the same command resumes",
                  file=sys.stderr)
            return 130
        if asked.get("go") is False:
            print(f"not run further: {summary['ran']} samples are in {out / 'samples.csv'}; the same command "
                  f"resumes", flush=True)
            return 0
        print(f"{summary['ran']} samples run in {summary['wall_s']:.0f} s ({summary['already']} were done before), "
              f"{summary['failed']} failed", flush=True)
        if summary["workers_lost"]:
            from exhil.campaign.driver import worker_loss_line
            n = len(summary["workers_lost"])
            print(f"{n} worker{'s' if n > 1 else ''} left the cluster during the campaign (in campaign.json and "
                  f"the report):", flush=True)
            for w in summary["workers_lost"]:
                print(f"  {worker_loss_line(w)}", flush=True)
        lost = summary["lost"]
    from exhil.campaign.report import write_report
    paths = write_report(campaign, out, command=_command(args))
    print(paths["text"])
    print(f"wrote {paths['markdown']} and {paths['png']}")
    if lost:
        why = "; ".join(summary["engine_errors"]) or f"their workers died {_allowed_failures()} times"
        print(f"{lost} samples lost ({why}): run the same command again to retry them", file=sys.stderr)
        return 1
    return 0


def _allowed_failures() -> int:
    import dask
    return int(dask.config.get("distributed.scheduler.allowed-failures", 3)) + 1


def _command(args) -> str:
    parts = ["exhil campaign", str(args.campaign)]
    if args.draws is not None:
        parts.append(f"--draws {args.draws}")
    if args.horizon is not None:
        parts.append(f"--horizon {args.horizon:g}")
    if args.over_bus:
        parts.append("--over-bus")
    if args.out:
        parts.append(f"--out {args.out}")
    return " ".join(parts)


# ---------------------------------------------------------------------------- exhil run --sample
def parse_sample_ref(ref: str) -> tuple[str, int]:
    name, sep, k = str(ref).rpartition(":")
    if not sep or not name:
        raise BadValue(f"--sample {ref!r}: give CAMPAIGN:K, e.g. tolerances:17")
    try:
        return name, int(k)
    except ValueError:
        raise BadValue(f"--sample {ref!r}: K must be a sample number") from None


def sample_run_config(ref: str, cfg, horizon: float | None = None):
    """`exhil run --sample CAMPAIGN:K [--horizon H]`: cfg with sample K's scenario (its [plant] values
    merged in, cut to H s as `exhil campaign --horizon H` cuts it), controller, gains, feedforward and
    profile; the rest (mode, bus, logs, ...) as the user gave it. Returns (cfg, the run's title)."""
    from exhil.campaign.runner import base_scenarios, gain_dicts, make_job, run_config
    from exhil.campaign.spec import load_campaign

    name, k = parse_sample_ref(ref)
    campaign = load_campaign(name)
    if horizon is not None:
        campaign = dataclasses.replace(campaign, horizon=float(horizon))
    beyond = ""
    if k >= campaign.size:                      # a campaign extended with --draws: still sample k
        draws = k // (len(campaign.scenarios) * len(campaign.controllers)) + 1
        beyond = (f" (beyond the file's {campaign.draws} draws: the sample `exhil campaign {name} "
                  f"--draws {draws}` runs)")
        campaign = dataclasses.replace(campaign, draws=draws)
    d, scenario, controller = campaign.locate(k)
    job = make_job(campaign, k, base_scenarios(campaign), gain_dicts(campaign))
    sample_cfg = run_config(job)
    print(f"sample {k} of campaign {campaign.name}: machine draw {d}, scenario {scenario}, controller "
          f"{controller}" + (f", first {campaign.horizon:g} s" if campaign.horizon is not None else "") + beyond,
          flush=True)
    for path, v in job["values"].items():
        print(f"  {path} = {v!r}")
    if job["seed"] is not None:
        print(f"  machine.sensors.seed = {job['seed']} (the sample's own random streams: from the campaign's "
              f"seed {campaign.seed} and sample {k})")
    title = f"sample {k} of {campaign.name} ({scenario.upper()}" + (
        f", first {campaign.horizon:g} s)" if campaign.horizon is not None else ")")
    return dataclasses.replace(cfg, scenario=sample_cfg.scenario, controller=sample_cfg.controller,
                               gains=sample_cfg.gains, feedforward=sample_cfg.feedforward,
                               profile=sample_cfg.profile if sample_cfg.profile is not None else cfg.profile), title
