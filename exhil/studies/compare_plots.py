"""The paper's figures, from the runs of `exhil compare` (PNG, matplotlib).

fig6_alpha_error.png           tracking error per cylinder for alpha = 0.1, 0.5, 0.7, 0.9 (S1)   (Fig. 6)
fig7_tracking_s1.png           reference and measured position, and the error, per cylinder (S1) (Fig. 7)
fig8_control_s1.png            valve command per cylinder and controller (S1)                   (Fig. 8)
fig9_tracking_s2.png           as Fig. 7 for S2, the load windows shaded                        (Fig. 9)
fig10_control_digging.png      valve commands while digging, 7-10 s, S1 (top) and S2 (bottom)  (Fig. 10)
fig11_control_unloading.png    valve commands while unloading, 18-21 s, S1 and S2              (Fig. 11)
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from exhil_lib.machine import JOINTS  # noqa: E402

COLORS = {"fo-astsmc": "tab:red", "tsmc": "tab:blue", "afsmc": "tab:green", "pid": "tab:gray"}
LOAD_WINDOWS = [(7.0, 10.0), (18.0, 21.0)]


def _runs(out: dict, scenario: str) -> dict:
    return {c: r for (s, c, a), r in out["_runs"].items() if s == scenario and a is None and "metrics" in r}


def _label(c: str, r: dict, joint: str) -> str:
    """A law's legend entry in a cylinder's panel: that cylinder's RMSE (not the average of the three)."""
    return f"{c.upper()} (RMSE {r['metrics']['joints'][joint]['rmse_mm']:.3f} mm)"


WINDOWS = {"fig10_control_digging.png": (7.0, 10.0), "fig11_control_unloading.png": (18.0, 21.0)}


def _last_time(out: dict) -> float:
    return max((float(r["t"][-1]) for r in out["_runs"].values() if "metrics" in r and len(r["t"])), default=0.0)


def skipped(out: dict) -> dict[str, str]:
    """The figures of a time window the runs did not reach (a --horizon), and why they were not written."""
    horizon = out["method"].get("horizon_s")
    if horizon is None:
        return {}
    reached = _last_time(out) if out.get("_runs") else horizon
    return {name: f"its window ({a:g}-{b:g} s) is beyond the {horizon:g} s horizon"
            for name, (a, b) in WINDOWS.items() if reached <= a}


def fig_tracking(out: dict, scenario: str, path: Path) -> Path | None:
    fig = tracking_figure(out, scenario)
    if fig is None:
        return None
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tracking_figure(out: dict, scenario: str):
    runs = _runs(out, scenario)
    if not runs:
        return None
    fig, axes = plt.subplots(2, 3, figsize=(16, 7.5), sharex=True)
    any_run = next(iter(runs.values()))
    t = any_run["t"]
    for i, j in enumerate(JOINTS):
        ax, ex = axes[0, i], axes[1, i]
        ax.plot(t, any_run["reference"][:, i] * 1000, color="k", lw=2.2, label="reference")
        for c, r in runs.items():
            ax.plot(r["t"], r["position"][:, i] * 1000, color=COLORS.get(c), lw=0.9, label=c.upper())
            ex.plot(r["t"], (r["reference"][:, i] - r["position"][:, i]) * 1000, color=COLORS.get(c), lw=0.8,
                    label=_label(c, r, j))
        ax.set_title(f"({'abc'[i]}) {j} cylinder")
        ax.set_ylabel("position (mm)")
        ex.set_ylabel("error (mm)")
        ex.set_xlabel("time (s)")
        if scenario == "s2":
            for a, b in LOAD_WINDOWS:
                for axx in (ax, ex):
                    axx.axvspan(a, b, color="orange", alpha=0.15)
        ax.legend(fontsize=7, loc="best")
        ex.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
        ex.grid(alpha=0.3)
    fig.suptitle(f"Cylinder trajectory tracking under scenario {scenario.upper()} (over the CAN path)"
                 + (", sudden loads shaded" if scenario == "s2" else ""))
    fig.tight_layout()
    return fig


def fig_control(out: dict, scenarios: list[str], window: tuple[float, float] | None, title: str, path: Path):
    rows = [s for s in scenarios if _runs(out, s)]
    if not rows or (window is not None and _last_time(out) <= window[0]):
        return None                          # nothing in the window: no empty figure
    fig, axes = plt.subplots(len(rows), 3, figsize=(16, 3.6 * len(rows)), squeeze=False)
    panel = iter("abcdef")
    for r_i, s in enumerate(rows):
        for i, j in enumerate(JOINTS):
            ax = axes[r_i, i]
            for c, r in _runs(out, s).items():
                t = r["t"]
                sel = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
                ax.plot(t[sel], r["command"][sel, i], color=COLORS.get(c), lw=0.8, label=c.upper())
            ax.set_title(f"({next(panel)}) {j}, {s.upper()}")
            ax.set_ylabel("valve command (-1..1)")
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_alpha(out: dict, path: Path) -> Path | None:
    runs = {a: r for (s, c, a), r in out["_runs"].items() if a is not None and a in (0.1, 0.5, 0.7, 0.9) and "metrics" in r}
    if not runs:
        return None
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    cmap = plt.get_cmap("viridis")
    for k, a in enumerate(sorted(runs)):
        r = runs[a]
        for i, j in enumerate(JOINTS):
            axes[i].plot(r["t"], (r["reference"][:, i] - r["position"][:, i]) * 1000, color=cmap(k / 3), lw=0.8,
                         label=f"alpha = {a:g} (RMSE {r['metrics']['joints'][j]['rmse_mm']:.3f} mm)")
    for i, j in enumerate(JOINTS):
        axes[i].set_title(f"({'abc'[i]}) {j} cylinder: tracking error")
        axes[i].set_xlabel("time (s)")
        axes[i].set_ylabel("error (mm)")
        axes[i].grid(alpha=0.3)
        axes[i].legend(fontsize=7)
    sweep = out.get("alpha_sweep", {})
    if sweep:
        al = np.array([float(a) for a in sweep])
        order = np.argsort(al)
        for i, j in enumerate(JOINTS):
            axes[3].plot(al[order], [list(sweep.values())[k]["joints"][j]["rmse_mm"] for k in order], "o-", label=j)
        axes[3].set_title("(d) RMSE against alpha (S1)")
        axes[3].set_xlabel("alpha")
        axes[3].set_ylabel("RMSE (mm)")
        axes[3].grid(alpha=0.3)
        axes[3].legend(fontsize=7)
    fig.suptitle("FO-ASTSMC tracking error under different fractional orders alpha (S1, over the CAN path)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_all(out: dict, directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    made = [
        fig_alpha(out, directory / "fig6_alpha_error.png"),
        fig_tracking(out, "s1", directory / "fig7_tracking_s1.png"),
        fig_control(out, ["s1"], None, "Control signals (valve commands) under S1", directory / "fig8_control_s1.png"),
        fig_tracking(out, "s2", directory / "fig9_tracking_s2.png"),
        fig_control(out, ["s1", "s2"], (7.0, 10.0), "Control signals while digging (7-10 s): S1 (a-c) and S2 (d-f)",
                    directory / "fig10_control_digging.png"),
        fig_control(out, ["s1", "s2"], (18.0, 21.0), "Control signals while unloading (18-21 s): S1 (a-c) and S2 (d-f)",
                    directory / "fig11_control_unloading.png"),
    ]
    return [p for p in made if p is not None]
