"""A Foxglove layout for a run, live or from its MCAP file: ``twomass live layout > twomass-layout.json``.

The layout is built here from the run record's topics and fields
(:mod:`twomass.record`), so it cannot name a field that a run does not have.
It is written in the layout format that Foxglove Studio, Lichtblick and the
Foxglove app all import (*Layouts* -> *Import from file*): ``configById``
(each panel's settings by its id ``Type!name``), the panel arrangement
``layout`` (splits), ``globalVariables``, ``userNodes`` and ``playbackConfig``.

Panels: the positions ``y`` and the reference ``r`` [m]; the command ``u`` and
the feedforward ``u_ff`` [V]; the input disturbance ``d`` [V] -- each plotted
over the time of the run (the messages' log times, ``start + k * Ts``) -- and
the run's status on ``/run`` (run id, protocol, controller, delay, status,
samples so far).
"""

from __future__ import annotations

import json
from typing import Any

from ..record import SAMPLE_FIELDS, SAMPLE_TOPIC, STATUS_TOPIC

__all__ = ["PLOTS", "foxglove_layout", "layout_json"]

PLOTS: dict[str, tuple[str, list[tuple[str, str, str]]]] = {
    "position": ("y and r [m]", [("y_m", "y", "#1f77b4"), ("r_m", "r", "#7f7f7f")]),
    "command": ("u and u_ff [V]", [("u_V", "u", "#d62728"), ("u_ff_V", "u_ff", "#ff7f0e")]),
    "disturbance": ("d [V]", [("d_V", "d", "#2ca02c")]),
}
"""Plot panel -> (title, [(``/samples`` field, label, colour), ...])."""


def _plot(title: str, series: list[tuple[str, str, str]]) -> dict[str, Any]:
    for field, _, _ in series:
        if field not in SAMPLE_FIELDS:
            raise ValueError(f"the layout plots {field}, which /samples does not have")
    return {
        "foxglovePanelTitle": title,
        "paths": [{"value": f"{SAMPLE_TOPIC}.{field}", "label": label, "color": color, "enabled": True,
                   "timestampMethod": "receiveTime"} for field, label, color in series],
        "xAxisVal": "timestamp",
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "sidebarDimension": 240,
    }


def foxglove_layout() -> dict[str, Any]:
    """The layout as a JSON document (a dict): three plots over time on the left, the run's status on the right."""
    config: dict[str, Any] = {f"Plot!{name}": _plot(title, series) for name, (title, series) in PLOTS.items()}
    config["RawMessages!run"] = {"foxglovePanelTitle": "run status", "topicPath": STATUS_TOPIC, "diffEnabled": False,
                                 "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False}
    plots = {"direction": "column", "first": "Plot!position", "splitPercentage": 45,
             "second": {"direction": "column", "first": "Plot!command", "second": "Plot!disturbance", "splitPercentage": 60}}
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "first": plots, "second": "RawMessages!run", "splitPercentage": 75},
    }


def layout_json() -> str:
    """:func:`foxglove_layout` as the text of a file (indented, one trailing newline)."""
    return json.dumps(foxglove_layout(), indent=2, ensure_ascii=False) + "\n"
