"""The report of a campaign (report.md and report.png next to its table).

Per controller and scenario: the spread of RMSE and MAXE (median, p95, worst; the average over the three
cylinders, in mm), the failure rate, and the worst sample. Then the worst samples with their parameters
and the command that reruns each, the reasons of the failures, and how strongly each parameter goes with
each controller's MAXE (Spearman's rank correlation).

Statistics are over the samples that ran the whole cycle: "ok" ones and those that failed on their
figures (a MAXE over the limit: their numbers are part of the spread). A sample whose supervisor latched a
fault stopped there: its figures are a part of the cycle (what `exhil run --sample` reruns), not comparable
with a whole one, so it counts in the failure rate only, as an "error" sample (the run raised) does.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from exhil.campaign.runner import MAXE_LIMIT_MM
from exhil.campaign.table import finite, read_rows
from exhil_lib.machine import JOINTS

WORST = 8            # samples listed with their parameters


PARTIAL = ("fault latched", "no result")      # reasons of a row whose figures are a part of the cycle


def whole_cycle(row) -> bool:
    """The row's figures are a whole cycle's (not a run that stopped at a fault, nor one that raised)."""
    return finite(row["maxe_mm"]) and not str(row["reason"]).startswith(PARTIAL)


def worst_cylinder_maxe(row) -> float:
    """The largest of the three cylinders' MAXE, mm: what the failure limit is checked against."""
    v = [row[f"{j}_maxe_mm"] for j in JOINTS]
    return max(v) if all(finite(x) for x in v) else math.nan


def _stats(values) -> dict:
    v = np.array([x for x in values if finite(x)], dtype=float)
    if v.size == 0:
        return {"median": math.nan, "p95": math.nan, "worst": math.nan}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "worst": float(v.max())}


def summarize(campaign, rows: list[dict]) -> dict:
    """{"groups": [{controller, scenario, n, failed, errors, failure_rate, rmse{}, maxe{}, worst_sample}],
    "worst": [rows], "failures": [rows], "sensitivity": {controller: {path: rho}}}."""
    groups = []
    for c in campaign.controllers:
        for s in campaign.scenarios:
            g = [r for r in rows if r["controller"] == c and r["scenario"] == s]
            whole = [r for r in g if whole_cycle(r)]
            with_metrics = whole
            worst = max(with_metrics, key=lambda r: r["maxe_mm"], default=None)
            failed = sum(r["status"] == "failed" for r in g)
            errors = sum(r["status"] == "error" for r in g)
            faults = sum(r["status"] == "failed" and str(r["reason"]).startswith("fault latched") for r in g)
            groups.append({"controller": c, "scenario": s, "n": len(g), "failed": failed, "errors": errors,
                           "faults": faults, "over_limit": failed - faults,
                           "failure_rate": (failed + errors) / len(g) if g else math.nan,
                           "whole": len(whole),
                           "rmse": _stats(r["rmse_mm"] for r in whole), "maxe": _stats(r["maxe_mm"] for r in whole),
                           "cylinder_maxe": _stats(worst_cylinder_maxe(r) for r in whole),
                           "worst_sample": worst["sample"] if worst else None})
    ranked = sorted((r for r in rows if whole_cycle(r)), key=lambda r: -r["maxe_mm"])
    failures = [r for r in rows if r["status"] != "ok"]
    return {"groups": groups, "worst": ranked[:WORST], "failures": sorted(failures, key=lambda r: r["sample"]),
            "sensitivity": sensitivity(campaign, rows)}


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x), dtype=float)
    # ties share their mean rank
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=r)
    return (sums / counts)[inv]


def spearman(x, y) -> float:
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    rx, ry = _ranks(x), _ranks(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def sensitivity(campaign, rows: list[dict]) -> dict:
    """{controller: {path: Spearman rho of the parameter with MAXE}}, numeric parameters only; the
    scenarios pooled after ranking MAXE within each (a scenario's level does not pass for an effect)."""
    out = {}
    for c in campaign.controllers:
        per = {}
        for p in campaign.parameters:
            xs, ys = [], []
            for s in campaign.scenarios:
                g = [r for r in rows if r["controller"] == c and r["scenario"] == s
                     and whole_cycle(r) and finite(r.get(p.path))]
                if len(g) >= 3:
                    xs.extend(_ranks(np.array([r[p.path] for r in g], dtype=float)) / len(g))
                    ys.extend(_ranks(np.array([r["maxe_mm"] for r in g], dtype=float)) / len(g))
            per[p.path] = spearman(xs, ys) if xs else math.nan
        out[c] = per
    return out


def _f(v, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if finite(v) else "-"


def _value(p, v) -> str:
    if not finite(v) or isinstance(v, int):
        return str(v)
    if p.relative and p.nominal:
        return f"{v:.4g} (x{v / float(p.nominal):.3f})"
    return f"{v:.4g}"


FAILURE_RULE = (f"a sample fails when its run raises, when the gateway's supervisor latches a fault (bus-free as "
                f"over the bus: the same supervisor and E2E counter check; the run stops there), or when its "
                f"largest single cylinder's MAXE exceeds {MAXE_LIMIT_MM:g} mm (or is not finite)")


def text_table(summary: dict) -> str:
    lines = [f"{'controller':<11}{'scenario':<10}{'n':>5}{'fail %':>8}{'fault/>lim/err':>16}   "
             f"{'RMSE mm: median':>15}{'p95':>8}{'worst':>8}   {'MAXE mm: median':>15}{'p95':>8}{'worst':>8}"
             f"   {'largest cyl. MAXE worst':>23}"]
    for g in summary["groups"]:
        kinds = f"{g['faults']}/{g['over_limit']}/{g['errors']}"
        lines.append(f"{g['controller']:<11}{g['scenario']:<10}{g['n']:>5}{_f(100 * g['failure_rate'], 1):>8}"
                     f"{kinds:>16}   "
                     f"{_f(g['rmse']['median']):>15}{_f(g['rmse']['p95']):>8}{_f(g['rmse']['worst']):>8}   "
                     f"{_f(g['maxe']['median']):>15}{_f(g['maxe']['p95']):>8}{_f(g['maxe']['worst']):>8}"
                     f"   {_f(g['cylinder_maxe']['worst']):>23}")
    import textwrap

    note = (f"fail %: {FAILURE_RULE}; fault/>lim/err: how many failed by a latched fault, by a cylinder over "
            f"{MAXE_LIMIT_MM:g} mm, by raising. RMSE and MAXE: the average of the three cylinders (the paper's "
            f"figures), over the samples that ran the whole cycle; the limit is checked on the largest single cylinder (last "
            f"column).")
    return "\n".join(lines + [""] + textwrap.wrap(note, 110))


def markdown(campaign, rows: list[dict], summary: dict, *, command: str = "", png: str | None = None,
             meta: dict | None = None) -> str:
    name = campaign.name
    here = campaign.definition()
    there = (meta or {}).get("definition") or here
    out = [f"# Campaign `{name}`", ""]
    if campaign.description:
        out += [campaign.description, ""]
    modes = sorted({r["mode"] for r in rows})
    out += [f"- {len(rows)} of {campaign.size} samples in the table ({campaign.draws} machines x "
            f"{len(campaign.scenarios)} scenarios x {len(campaign.controllers)} controllers)"
            + ("" if len(rows) >= campaign.size else ": **incomplete**, run the command again to finish it"),
            f"- seed {campaign.seed}"
            + (" (each sample's random streams its own, seeded from it and the sample's index)"
               if not campaign.draws_own_seed() else " (the campaign draws the sensors' seed itself)")
            + f", fingerprint `{campaign.fingerprint()}`, run "
            + ("bus-free (exhil.running.sim, bit-identical to the lockstep bus run)" if modes == ["sim"] else
               "over the embedded bus" if modes == ["bus"] else "partly bus-free, partly over the bus")
            + (f", first {campaign.horizon:g} s of each scenario" if campaign.horizon is not None else ""),
            f"- computed by code version `{there.get('code', '?')}` and data version `{there.get('data', '?')}` "
            f"(exhil/campaign/version.py)"
            + ("" if (there.get("code"), there.get("data")) == (here["code"], here["data"]) else
               f"; **this code is `{here['code']}`, data `{here['data']}`: its rows may not reproduce**"),
            f"- feedforward {campaign.feedforward}; gains: "
            + ", ".join(f"{c} {campaign.gain_set(c)}" for c in campaign.controllers),
            f"- {FAILURE_RULE}"]
    if command:
        out.append(f"- produced by `{command}`; any sample K alone: `exhil run --sample {name}:K`"
                   + (f" (its first {campaign.horizon:g} s: `--horizon {campaign.horizon:g}`)"
                      if campaign.horizon is not None else ""))
    out += ["", "## RMSE and MAXE per controller and scenario", "",
            "RMSE and MAXE: averages over boom, arm and bucket (the paper's figures), in mm, over the samples "
            "that ran the whole cycle (a sample stopped by a latched fault counts in the failure rate only: its "
            "figures, in the table, are those of the cycle up to the fault). The last MAXE columns are the "
            f"largest single cylinder's, which the {MAXE_LIMIT_MM:g} mm failure limit is checked against.", "",
            "| controller | scenario | samples | failed | of which fault / over the limit / raised | whole cycles "
            "| RMSE median | p95 | worst | MAXE median | p95 | worst | largest cylinder MAXE median | p95 | worst "
            "| worst sample |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in summary["groups"]:
        fail = f"{g['failed'] + g['errors']} ({_f(100 * g['failure_rate'], 1)} %)"
        out.append(f"| {g['controller']} | {g['scenario']} | {g['n']} | {fail} | "
                   f"{g['faults']} / {g['over_limit']} / {g['errors']} | {g['whole']} | {_f(g['rmse']['median'])} | "
                   f"{_f(g['rmse']['p95'])} | {_f(g['rmse']['worst'])} | {_f(g['maxe']['median'])} | "
                   f"{_f(g['maxe']['p95'])} | {_f(g['maxe']['worst'])} | {_f(g['cylinder_maxe']['median'])} | "
                   f"{_f(g['cylinder_maxe']['p95'])} | {_f(g['cylinder_maxe']['worst'])} | {g['worst_sample']} |")
    if png:
        out += ["", f"![RMSE and MAXE per controller and scenario]({png})"]
    worst = summary["worst"]
    horizon = f" --horizon {campaign.horizon:g}" if campaign.horizon is not None else ""
    if worst:
        out += ["", f"## The {len(worst)} worst samples (by MAXE)", "",
                "| sample | controller | scenario | status | RMSE | MAXE | rerun |", "|---|---|---|---|---|---|---|"]
        for r in worst:
            out.append(f"| {r['sample']} | {r['controller']} | {r['scenario']} | {r['status']} | {_f(r['rmse_mm'])} | "
                       f"{_f(r['maxe_mm'])} | `exhil run --sample {name}:{r['sample']}{horizon}` |")
        out += ["", "Their parameters (relative ones with the factor on the machine file's value):", "",
                "| parameter | " + " | ".join(str(r["sample"]) for r in worst) + " |",
                "|---|" + "---|" * len(worst)]
        for p in campaign.parameters:
            out.append(f"| {p.path} | " + " | ".join(_value(p, r.get(p.path)) for r in worst) + " |")
    fails = summary["failures"]
    out += ["", "## Failures", ""]
    if not fails:
        out.append("None.")
    else:
        for r in fails[:50]:
            out.append(f"- sample {r['sample']} ({r['controller']}, {r['scenario']}): {r['status']}: {r['reason']}")
        if len(fails) > 50:
            out.append(f"- ... and {len(fails) - 50} more (the table has them all)")
    runs = (meta or {}).get("runs") or []
    if runs:
        out += ["", "## Runs", "", "| started | engine | workers | mode | samples run | failed | lost | wall | "
                "workers that left |", "|---|---|---|---|---|---|---|---|---|"]
        for r in runs:
            left = "; ".join(_worker_loss(w) for w in r.get("workers_lost") or []) or "none"
            out.append(f"| {r['started']} | {r['engine']} | {r.get('workers')} | {r.get('mode')} | {r['ran']}"
                       + ("" if r.get("finished", True) else " (stopped)")
                       + f" | {r['failed']} | {r['lost']} | {r['wall_s']:.0f} s | {left} |")
        if any(r.get("workers_lost") for r in runs):
            out += ["", "A worker that left while holding samples had them run again on another by Dask: each "
                    "sample is in the table once, with the numbers any rerun gives."]
    sens = summary["sensitivity"]
    out += ["", "## Which tolerance goes with a large MAXE", "",
            "Spearman's rank correlation of each parameter with MAXE, per controller (ranked within each "
            "scenario, then pooled); |rho| below about 2/sqrt(samples) is noise.", "",
            "| parameter | " + " | ".join(campaign.controllers) + " |", "|---|" + "---|" * len(campaign.controllers)]
    for p in campaign.parameters:
        out.append(f"| {p.path} | " + " | ".join(_f(sens[c][p.path], 2) for c in campaign.controllers) + " |")
    out += ["", "## The campaign's parameters", "", "| parameter | distribution | source |", "|---|---|---|"]
    for p in campaign.parameters:
        dist = p.dist.describe() + (" x the machine file's value" if p.relative else "")
        out.append(f"| {p.path} | {dist} | {p.source} |")
    return "\n".join(out) + "\n"


def _worker_loss(w: dict) -> str:
    how = "was retired" if w.get("expected") else "died"
    held = (f" holding sample{'s' if len(w['running']) > 1 else ''} {', '.join(map(str, w['running']))} "
            f"(running or queued on it)" if w.get("running") else "")
    return f"worker {w['worker']} {how} at {w['at']}{held}"


def plot(campaign, rows: list[dict], path: str | Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = len(campaign.scenarios)
    fig, axes = plt.subplots(2, ns, figsize=(4.2 * ns + 1, 7.5), squeeze=False, sharey="row")
    panels = (("RMSE, average of the cylinders (mm)", lambda r: r["rmse_mm"]),
              ("MAXE, largest cylinder (mm)", worst_cylinder_maxe))
    for j, s in enumerate(campaign.scenarios):
        for i, (label, metric) in enumerate(panels):
            ax = axes[i][j]
            groups = [[r for r in rows if r["controller"] == c and r["scenario"] == s] for c in campaign.controllers]
            data = [[metric(r) for r in g if whole_cycle(r) and finite(metric(r))] for g in groups]
            shown = [d if d else [math.nan] for d in data]
            ax.boxplot(shown, whis=(5, 95), showfliers=True, flierprops={"markersize": 3})
            ticks = [f"{c}\n{100 * sum(r['status'] != 'ok' for r in g) / len(g):.0f} % failed" if g else c
                     for c, g in zip(campaign.controllers, groups)]
            ax.set_xticks(range(1, len(campaign.controllers) + 1), ticks, fontsize=8)
            if all(d for d in data) and min(min(d) for d in data) > 0:
                ax.set_yscale("log")
            if i == 1:
                ax.axhline(MAXE_LIMIT_MM, color="tab:red", lw=0.8, ls="--")
            ax.grid(True, which="both", alpha=0.3)
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(f"{s}: {sum(len(d) for d in data)} samples")
    fig.suptitle(f"campaign {campaign.name}: boxes quartiles, whiskers 5-95 %, dashed the {MAXE_LIMIT_MM:g} mm "
                 f"failure limit")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(campaign, out: str | Path, *, command: str = "") -> dict:
    """report.md and report.png in `out` from its samples.csv; returns their paths and the text table."""
    import json

    from exhil_lib.errors import BadValue, NotFound

    out = Path(out)
    table = out / "samples.csv"
    if not table.exists():
        raise NotFound(f"no results table {table}: run the campaign first")
    meta = json.loads((out / "campaign.json").read_text()) if (out / "campaign.json").exists() else {}
    there, here = meta.get("definition") or {}, campaign.definition()
    if {k: v for k, v in there.items() if k not in ("code", "data")} != \
            {k: v for k, v in here.items() if k not in ("code", "data")}:
        # a table of other code is still reported, and the report says so; of another definition, not
        raise BadValue(f"{table} was written by another campaign definition (fingerprint "
                       f"{meta.get('fingerprint')}, this one {campaign.fingerprint()})")
    rows = [r for r in read_rows(table) if r["sample"] < campaign.size]
    summary = summarize(campaign, rows)
    png = out / "report.png"
    plot(campaign, rows, png)
    md = out / "report.md"
    md.write_text(markdown(campaign, rows, summary, command=command, png=png.name, meta=meta))
    return {"markdown": str(md), "png": str(png), "text": text_table(summary), "summary": summary}
