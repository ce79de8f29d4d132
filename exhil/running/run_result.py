"""What a run's result is worth, and its file: a real-time result whose loop missed its deadlines measured
the computer as much as the controller (`validity`, `judge`); `write_json` writes a result (`--json`), `print_result` prints it; `live_view`: a gateway's live line."""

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


def live_view(gw, t: float) -> None:
    """One line of what the gateway sees (listen-only, --verbose)."""
    from dbc.codec import choice_table
    pos = " ".join(f"{j} {p * 1000:8.2f}" for j, p in zip(("boom", "arm", "bucket"), gw.measurements.position))
    modes = {v: k for k, v in choice_table(gw.contract, "ecu.mode").items()}
    mode = modes.get(gw.measurements.ecu_mode, "-")
    cmd = " ".join(f"{c:+.3f}" for c in gw.command.command)
    print(f"t {t:7.2f} s | mm: {pos} | ECU mode {mode} enable {int(gw.measurements.ecu_enable)} | "
          f"{gw.state} {gw.supervisor.fault.name} | cmd {cmd}", flush=True)


def print_result(result: dict) -> None:
    from exhil_lib.metrics import format_table
    loop = result["loop"]
    print()
    print(format_table(result, f"{result.get('title') or result['scenario'].upper()} with {result['controller']} over "
                               f"{result['bus']['interface']}:{result['bus']['channel']} ({result['mode']}, "
                               f"{result['processes']} process{'es' if result['processes'] == 'multi' else ''})"))
    if not result.get("valid", True):
        print("NOT VALID: " + "; ".join(result["invalid_because"]) + ". These figures measure this computer's "
              "stalls as much as the controller: see `exhil benchmark` for its floor, or run --mode lockstep")
    print()
    c = loop["compute_us"]
    frames = f"frames in {loop['frames_in']} / out {loop['frames_out']}"
    if result["mode"] == "lockstep":
        # simulated time: a tick waits for the plant, not for a deadline; nothing here can overrun
        print(f"loop: {loop['ticks']} ticks in simulated time (lockstep: no deadline, so no overrun; the compute "
              f"times are this computer's, not real-time figures): compute p50 {c['p50']:.1f} us, "
              f"p99 {c['p99']:.1f} us, {frames}")
    else:
        print(f"loop: {loop['ticks']} ticks on the wall clock, compute p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us, "
              f"overruns {loop['overruns']} ({100 * loop['overruns'] / max(loop['ticks'], 1):.2f} % of the ticks), "
              f"skipped deadlines {loop['skipped_deadlines']}, {frames}")
    if "jitter_us" in loop:
        j = loop["jitter_us"]
        print(f"period jitter |T - {loop['period_s'] * 1000:g} ms|: p50 {j['p50']:.0f} us, p99 {j['p99']:.0f} us, "
              f"p99.9 {j['p999']:.0f} us")
    faults = loop.get("faults", {})
    if faults.get("latched", "NONE") != "NONE":
        print(f"fault latched: {faults['latched']}: {faults['reason']}")
    print(f"wall time {result['wall_time_s']:.1f} s ({result['speed_x_realtime']:.1f}x real time)")
