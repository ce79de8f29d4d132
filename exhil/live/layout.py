"""The Foxglove layout shipped as docs/foxglove-layout.json (machine "bench"), for Foxglove and Lichtblick
(Layouts > Import from file). `exhil foxglove --write-layout FILE [--machine NAME]` writes it for
another machine; `python -m exhil.live.layout > docs/foxglove-layout.json` regenerates the shipped one.

Its panels read only channels that exhil/live/channels.py defines, so it shows a live `exhil foxglove`
and an `exhil record` MCAP file alike (hil_tests/test_live_views.py checks every path against the
channels' schemas):

    per cylinder: reference and position; the three errors; the valve commands (and the feedforward)
    the 3D scene (view/scene, view/tf): the machine and the reference pose as a ghost
    the ECU's mode, the gateway's state and fault over time; the gateway's status as it is
    the events as a log (view/log); loop timing (compute p50 / p99, jitter p99, overruns); bus load
"""

from __future__ import annotations

import json
import re
import sys

from exhil.telemetry import schema

JOINTS = schema.JOINT_ORDER
COLORS = ("#4e98e2", "#f5774d", "#61cbff", "#b04fd2", "#f7df71", "#5cd6a9")


def _topic(name: str) -> str:
    """A topic in a message path: quoted unless it is plain (Foxglove's quoteTopicNameIfNeeded)."""
    return name if re.fullmatch(r"[a-zA-Z0-9_/-]+", name) else json.dumps(name)


def _series(path: str, label: str, color: str | None = None) -> dict:
    s = {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label}
    if color:
        s["color"] = color
    return s


def _plot(title: str, series: list[dict], width_s: float = 10.0) -> dict:
    return {"title": title, "paths": series, "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
            "legendDisplay": "floating", "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp",
            "sidebarDimension": 240, "followingViewWidth": width_s}


def build(machine: str = "bench") -> dict:
    p = schema.machine_prefix(schema.valid_machine(machine))
    joints, state = _topic(f"{p}/gateway/joints"), _topic(f"{p}/plant/state")
    loop, bus = _topic(f"{p}/gateway/loop"), _topic(f"{p}/view/bus")
    cfg: dict = {}
    for i, j in enumerate(JOINTS):
        cfg[f"Plot!{j}"] = _plot(f"{j} cylinder position (m)", [
            _series(f"{joints}.reference[{i}]", "reference", COLORS[1]),
            _series(f"{joints}.position[{i}]", "position (sensor)", COLORS[0]),
            _series(f"{state}.position[{i}]", "position (plant, true)", COLORS[5])])
    cfg["Plot!errors"] = _plot("tracking error e = y_ref - y (m)",
                               [_series(f"{joints}.error[{i}]", j, COLORS[i]) for i, j in enumerate(JOINTS)])
    cfg["Plot!commands"] = _plot("valve commands (-1..1, +1 extends)",
                                 [_series(f"{joints}.command[{i}]", f"{j} command", COLORS[i]) for i, j in enumerate(JOINTS)]
                                 + [_series(f"{joints}.feedforward[{i}]", f"{j} feedforward", COLORS[3 + i])
                                    for i, j in enumerate(JOINTS)])
    cfg["Plot!loop"] = _plot("loop timing (us) and overruns", [
        _series(f"{loop}.compute_us.p50", "compute p50", COLORS[0]),
        _series(f"{loop}.compute_us.p99", "compute p99", COLORS[1]),
        _series(f"{loop}.jitter_us.p99", "period jitter p99", COLORS[2]),
        _series(f"{loop}.overruns", "overruns (count)", COLORS[3])], 30.0)
    cfg["Plot!bus"] = _plot("bus load (% worst case) and frames/s", [
        _series(f"{bus}.load_pct", "load %", COLORS[1]),
        _series(f"{bus}.frames_in_per_s", "gateway in (frames/s)", COLORS[0]),
        _series(f"{bus}.frames_out_per_s", "gateway out (frames/s)", COLORS[2])], 30.0)
    cfg["StateTransitions!modes"] = {"paths": [
        {"value": f"{_topic(f'{p}/ecu/status')}.mode", "timestampMethod": "receiveTime", "label": "ECU mode"},
        {"value": f"{_topic(f'{p}/gateway/status')}.state", "timestampMethod": "receiveTime", "label": "gateway"},
        {"value": f"{_topic(f'{p}/gateway/status')}.phase", "timestampMethod": "receiveTime", "label": "phase"},
        {"value": f"{_topic(f'{p}/gateway/status')}.fault.name", "timestampMethod": "receiveTime", "label": "fault"}],
        "isSynced": True, "showPoints": True}
    cfg["RawMessages!status"] = {"topicPath": f"{_topic(f'{p}/gateway/status')}", "diffEnabled": False,
                                 "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False,
                                 "expansion": "all"}
    cfg["RosOut!log"] = {"searchTerms": [], "minLogLevel": 1, "topicToRender": f"{p}/view/log"}
    cfg["3D!machine"] = {
        "cameraState": {"distance": 7.5, "perspective": True, "phi": 75, "target": [1.6, 0, 1.0],
                        "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1], "thetaOffset": 0,
                        "fovy": 45, "near": 0.5, "far": 5000},
        "followMode": "follow-none", "followTf": "world", "scene": {"enableStats": False},
        "transforms": {"showLabel": False, "axisScale": 0.4},
        "topics": {f"{p}/view/scene": {"visible": True}, f"{p}/view/tf": {"visible": True}},
        "layers": {"grid": {"visible": True, "frameLocked": True, "label": "Grid", "instanceId": "grid",
                            "layerId": "foxglove.Grid", "frameId": "world", "size": 10, "divisions": 20,
                            "lineWidth": 1, "color": "#248eff40", "position": [0, 0, 0], "rotation": [0, 0, 0]}},
        "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point",
                    "poseEstimateTopic": "/initialpose", "poseEstimateXDeviation": 0.5,
                    "poseEstimateYDeviation": 0.5, "poseEstimateThetaDeviation": 0.26179939},
        "imageMode": {}}
    left = {"direction": "column", "first": {"direction": "column", "first": "Plot!boom",
                                             "second": {"direction": "column", "first": "Plot!arm",
                                                        "second": "Plot!bucket", "splitPercentage": 50},
                                             "splitPercentage": 33.3},
            "second": {"direction": "column", "first": "Plot!errors", "second": "Plot!commands",
                       "splitPercentage": 50}, "splitPercentage": 62}
    right = {"direction": "column", "first": {"direction": "row", "first": "3D!machine", "second": "RawMessages!status",
                                              "splitPercentage": 65},
             "second": {"direction": "column", "first": "StateTransitions!modes",
                        "second": {"direction": "column", "first": "RosOut!log",
                                   "second": {"direction": "row", "first": "Plot!loop", "second": "Plot!bus",
                                              "splitPercentage": 50}, "splitPercentage": 45},
                        "splitPercentage": 25}, "splitPercentage": 42}
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1.0, "messageOrder": "receiveTime"},
            "layout": {"direction": "row", "first": left, "second": right, "splitPercentage": 50}}


def text(machine: str = "bench") -> str:
    return json.dumps(build(machine), indent=2) + "\n"


def paths(layout: dict) -> list[str]:
    """Every message path (topic.field...) the layout's panels read."""
    out = []
    for pid, c in layout["configById"].items():
        for s in c.get("paths", []):
            out.append(s["value"])
        if "topicPath" in c:
            out.append(c["topicPath"])
    return out


def topics(layout: dict) -> set[str]:
    out = set()
    for pid, c in layout["configById"].items():
        out |= set(c.get("topics", {}))
        if "topicToRender" in c:
            out.add(c["topicToRender"])
    for p in paths(layout):
        out.add(json.loads(p[: p.index('"', 1) + 1]) if p.startswith('"') else p.split(".", 1)[0])
    return out


if __name__ == "__main__":
    sys.stdout.write(text(sys.argv[1] if len(sys.argv) > 1 else "bench"))
