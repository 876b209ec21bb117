"""The Foxglove layout shipped as ``docs/foxglove_layout.json`` (import it in Foxglove).

Written in Foxglove's layout export format (``configById`` + a split tree; a panel's title is
its config's ``foxglovePanelTitle``, the 3D panel's frame axes ``scene.transforms.axisSize``
and ``labelSize``, the keys of foxglove-sdk's own layout model, ``foxglove.layouts``): a 3D panel on
/scene and /tf following the ``world`` frame, with one URDF layer per arm (the robot model
of /urdf, posed by /tf through the frame prefix ``arm_k/``), a Plot of every arm's rail height
with its current zone as a band, a Plot of each arm's finished picks, a State Transitions
panel of each arm's state, and a Log panel on /events.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from marl_harvest.atomic import atomic_text
from marl_harvest.errors import HarvestError
from marl_harvest.logging import topics as tp
from marl_harvest.logging.scene import arm_colour


def _hex(k: int) -> str:
    r, g, b, _ = arm_colour(k)
    return "#{:02x}{:02x}{:02x}".format(*(round(255 * c) for c in (r, g, b)))


def urdf_layer(k: int) -> dict[str, Any]:
    """Arm ``k``'s URDF layer (``foxglove.Urdf``, the layout model's
    ``BaseRendererUrdfLayerSettings``): the URDF of topic /urdf, its links posed by the /tf
    frames ``arm_k/<link>`` (control mode ``transforms``), in the arm's colour where a link
    has none."""
    return {
        "visible": True,
        "instanceId": f"urdf_{tp.arm_name(k)}",
        "layerId": "foxglove.Urdf",
        "label": f"{tp.arm_name(k)} URDF",
        "order": k + 1,
        "sourceType": "topic",
        "topic": tp.URDF,
        "framePrefix": tp.frame(k, ""),
        "controlMode": "transforms",
        "displayMode": "auto",
        "fallbackColor": _hex(k),
    }


def three_d_panel(arms: range) -> dict[str, Any]:
    """The 3D panel: /scene, /tf and one URDF layer per arm."""
    return {
        "cameraState": {
            "perspective": True,
            "distance": 4.0,
            "phi": 60.0,
            "thetaOffset": -35.0,
            "targetOffset": [0.5, 0.3, 0.9],
            "target": [0, 0, 0],
            "targetOrientation": [0, 0, 0, 1],
            "fovy": 45,
            "near": 0.01,
            "far": 500,
        },
        "followMode": "follow-pose",
        "followTf": tp.WORLD,
        "scene": {"transforms": {"labelSize": 0.05, "axisSize": 0.08}},
        "transforms": {},
        "topics": {tp.SCENE: {"visible": True}, tp.TF: {"visible": True}},
        "layers": {
            "grid": {
                "visible": True,
                "layerId": "foxglove.Grid",
                "frameId": tp.WORLD,
                "size": 4,
                "divisions": 20,
                "lineWidth": 1,
                "color": "#248eff40",
                "position": [0, 0, 0],
                "rotation": [0, 0, 0],
            },
            **{f"urdf_{tp.arm_name(k)}": urdf_layer(k) for k in arms},
        },
        "publish": {
            "type": "point",
            "poseTopic": "/move_base_simple/goal",
            "pointTopic": "/clicked_point",
            "poseEstimateTopic": "/initialpose",
        },
    }


def picks_panel(arms: range) -> dict[str, Any]:
    """A plot of each arm's picks over time."""
    return {
        "foxglovePanelTitle": "picks per arm",
        "paths": [
            {
                "value": f"{tp.status_topic(k)}.picks",
                "enabled": True,
                "timestampMethod": "receiveTime",
                "label": tp.arm_name(k),
                "color": _hex(k),
            }
            for k in arms
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }


def heights_panel(arms: range) -> dict[str, Any]:
    """Every arm's rail height (its /arm_k/joints "rail" joint, at the motion rate) with the zone
    it currently keeps (/arm_k/status zone_lo, zone_hi) as a band of the same colour."""
    return {
        "foxglovePanelTitle": "rail heights and zones",
        "paths": [
            path
            for k in arms
            for path in (
                {
                    "value": f"{tp.joints_topic(k)}.joints[0].position",
                    "enabled": True,
                    "timestampMethod": "receiveTime",
                    "label": f"{tp.arm_name(k)} height",
                    "color": _hex(k),
                },
                *(
                    {
                        "value": f"{tp.status_topic(k)}.{end}",
                        "enabled": True,
                        "timestampMethod": "receiveTime",
                        "label": f"{tp.arm_name(k)} zone {end.removeprefix('zone_')}",
                        "color": _hex(k) + "66",
                    }
                    for end in ("zone_lo", "zone_hi")
                ),
            )
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }


def foxglove_layout(m: int = 2) -> dict[str, Any]:
    """The layout for an episode of ``m`` arms."""
    arms = range(m)
    three_d, plot, heights = three_d_panel(arms), picks_panel(arms), heights_panel(arms)
    states = {
        "paths": [
            {
                "value": f"{tp.status_topic(k)}.state",
                "timestampMethod": "receiveTime",
                "label": tp.arm_name(k),
            }
            for k in arms
        ],
        "isSynced": True,
    }
    log = {"searchTerms": [], "minLogLevel": 2, "topicToRender": tp.EVENTS}
    ids = {
        "3d": "3D!harvest",
        "heights": "Plot!heights",
        "plot": "Plot!picks",
        "st": "StateTransitions!arms",
        "log": "RosOut!events",
    }
    return {
        "configById": {
            ids["3d"]: three_d,
            ids["heights"]: heights,
            ids["plot"]: plot,
            ids["st"]: states,
            ids["log"]: log,
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "first": ids["3d"],
            "second": {
                "direction": "column",
                "first": ids["heights"],
                "second": {
                    "direction": "column",
                    "first": ids["plot"],
                    "second": {
                        "direction": "column",
                        "first": ids["st"],
                        "second": ids["log"],
                        "splitPercentage": 40,
                    },
                    "splitPercentage": 30,
                },
                "splitPercentage": 35,
            },
            "splitPercentage": 60,
        },
    }


def write_layout(path: str | os.PathLike, m: int = 2) -> Path:
    """Write the layout for ``m`` arms (atomically, never over a non-regular file)."""
    if not (isinstance(m, int) and 1 <= m <= 64):
        raise HarvestError(f"layout: arms must be an integer from 1 to 64, got {m!r}")
    atomic_text(path, json.dumps(foxglove_layout(m), indent=2) + "\n")
    return Path(path)


def layout_beside(log: str | os.PathLike) -> Path:
    """Where ``run`` and ``simulate`` put a log's layout: ``<log stem>.layout.json``."""
    log = Path(log)
    return log.with_name(f"{log.stem}.layout.json")
