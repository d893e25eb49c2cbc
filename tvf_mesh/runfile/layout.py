"""A Foxglove layout for a swarm's run file or live server: the formation in 3D, each follower's
tracking error, the coupling gains c_i and the links' ages.

Pure: a graph in, a layout (JSON-able dict) out. Every topic it names is one the recorder writes
(`tvf layout` writes it; tests check it against a recorded run). Topics here have no leading ``/``,
so message paths quote them (``"tvf/example1/formation".e1``), as Foxglove's path syntax allows.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from tvf_mesh.runfile.recording import link_topic, telemetry_topic
from tvf_mesh.runfile.scene import formation_topic, scene_topic

_QUOTED = re.compile(r'^"([^"]+)"\.')


def _path(topic: str, field: str) -> str:
    return f'"{topic}".{field}'


def _plot(title: str, paths: Sequence[tuple[str, str]]) -> dict[str, Any]:
    return {
        "title": title,
        "paths": [{"value": p, "enabled": True, "timestampMethod": "receiveTime", "label": label}
                  for p, label in paths],
        "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
        "isSynced": True, "xAxisVal": "timestamp",
    }


def foxglove_layout(swarm: str, followers: Sequence[int], leader: int | None,
                    edges: Iterable[tuple[int, int]]) -> dict[str, Any]:
    """The layout: 3D (left), and three plots stacked on the right."""
    three_d = {
        "followTf": "leader" if leader is not None else "formation",
        "scene": {"backgroundColor": "#ffffff", "transforms": {"showLabel": False}},
        "cameraState": {"perspective": False, "distance": 30, "phi": 0, "thetaOffset": 0,
                        "target": [0, 0, 0], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                        "fovy": 45, "near": 0.5, "far": 5000},
        "topics": {scene_topic(swarm): {"visible": True}},
        "layers": {"grid": {"visible": True, "frameLocked": True, "label": "Grid", "instanceId": "grid",
                            "layerId": "foxglove.Grid", "size": 40, "divisions": 40, "lineWidth": 1,
                            "color": "#24806480", "position": [0, 0, 0], "rotation": [0, 0, 0]}},
    }
    err = _plot("tracking error |x_i - h_i - x_0|",
                [(_path(formation_topic(swarm), f"e{a}"), f"follower {a}") for a in followers])
    gains = _plot("coupling gain c_i", [(_path(telemetry_topic(swarm, a), "c"), f"c_{a}") for a in followers])
    ages = _plot("link age p50 (ms, receive - send)",
                 [(_path(link_topic(swarm, dst, src), "age_rx_ms_p50"), f"{src}->{dst}")
                  for src, dst in edges if dst in set(followers)])
    ids = {"3d": "3D!formation", "err": "Plot!error", "c": "Plot!gains", "age": "Plot!ages"}
    return {
        "configById": {ids["3d"]: three_d, ids["err"]: err, ids["c"]: gains, ids["age"]: ages},
        "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1, "messageOrder": "receiveTime"},
        "layout": {
            "direction": "row", "splitPercentage": 55, "first": ids["3d"],
            "second": {"direction": "column", "first": ids["err"],
                       "second": {"direction": "column", "first": ids["c"], "second": ids["age"]}},
        },
    }


def layout_topics(layout: Mapping[str, Any]) -> set[str]:
    """Every topic a layout names: the 3D panels' topics and the plots' message paths."""
    out: set[str] = set()
    for cfg in (layout.get("configById") or {}).values():
        out.update((cfg.get("topics") or {}).keys())
        for p in cfg.get("paths") or []:
            m = _QUOTED.match(str(p.get("value", "")))
            if m:
                out.add(m.group(1))
            else:
                out.add(str(p.get("value", "")).split(".", 1)[0])
    return out


def layout_for_scenario(scenario: Any) -> dict[str, Any]:
    g = scenario.graph
    return foxglove_layout(scenario.name, g.followers, g.leader, [(e.src, e.dst) for e in g.edges])


__all__ = ["foxglove_layout", "layout_for_scenario", "layout_topics"]
