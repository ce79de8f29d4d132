"""What a run's result is worth, and its file: a real-time result whose loop missed its deadlines measured
the computer as much as the controller (`validity`, `judge`); `write_json` writes a result (`--json`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

MAX_MISSED_SHARE = 0.01       # a real-time result whose loop missed more of its deadlines is not valid


def validity(out: dict, period: float) -> tuple[bool, list[str]]:
    """Whether a run's figures are the controller's: lockstep has no deadline (always valid); a real-time
    loop that overran, skipped deadlines or fell behind real time on more than MAX_MISSED_SHARE of its
    ticks measured this computer's stalls as much as the controller. Returns (valid, why not)."""
    if out["mode"] != "realtime":
        return True, []
    loop, limit = out["loop"], MAX_MISSED_SHARE
    ticks, overruns, skipped = loop["ticks"], loop["overruns"], loop["skipped_deadlines"]
    why = []
    if ticks == 0:
        return False, ["the loop never ticked"]
    if overruns > limit * ticks:
        why.append(f"{overruns} of {ticks} ticks overran their deadline ({100 * overruns / ticks:.1f} %)")
    if skipped > limit * (ticks + skipped):
        why.append(f"{skipped} of {ticks + skipped} deadlines were skipped ({100 * skipped / (ticks + skipped):.1f} %)")
    speed = out.get("speed_x_realtime")
    if speed is not None and speed < 1.0 - limit:
        why.append(f"the loop ran at {speed:.2f}x real time")
    plant = out.get("plant")
    if plant and plant.get("lost_time_s", 0.0) > limit * ticks * period:
        why.append(f"the plant fell {plant['lost_time_s']:.2f} s behind real time")
    if why:
        why.append(f"limit {100 * limit:g} % of the ticks")
    return not why, why


def judge(out: dict, period: float) -> dict:
    """The result's `valid` and, when it is not, `invalid_because` (validity())."""
    ok, why = validity(out, period)
    out["valid"] = ok
    out["validity_rule"] = ("lockstep: simulated time, no deadline" if out["mode"] != "realtime" else
                            f"real time: valid when at most {100 * MAX_MISSED_SHARE:g} % of the ticks overran, "
                            f"at most {100 * MAX_MISSED_SHARE:g} % of the deadlines were skipped and the loop "
                            f"kept up with real time")
    if not ok:
        out["invalid_because"] = why
    return out


def write_json(result: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(result, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
