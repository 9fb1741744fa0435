"""A Foxglove layout for mcapprog episodes (Foxglove's "Import layout" JSON, `LayoutData`).

One screen: the camera Image panels on top; per arm, plots of the six arm joints' position,
velocity and effort; the grippers' position and effort; the base velocities and a 3D panel
following the base (`/tf` odom → base_link); progress labels and predictions on the same axes.
Message paths are the ones docs/contract.md lists; units are in the panel titles.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mcaptools import contract

_ARM = tuple(j for j in contract.ARM_JOINTS if j != "gripper")


def _joint_path(topic: str, joint: str, field: str) -> str:
    return f'{topic}.joints[:]{{name=="{joint}"}}.{field}'


def _plot(title: str, paths: Sequence[tuple[str, str]], y_range: tuple[float, float] | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "foxglovePanelTitle": title,
        "paths": [
            {"value": v, "label": label, "enabled": True, "timestampMethod": "receiveTime"} for v, label in paths
        ],
        "minYValue": "" if y_range is None else y_range[0],
        "maxYValue": "" if y_range is None else y_range[1],
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "sidebarDimension": 240,
    }
    return cfg


def _image(camera: str) -> dict[str, Any]:
    topic = contract.image_topic(camera)
    return {
        "foxglovePanelTitle": camera,
        # current Foxglove reads imageMode.imageTopic; Studio 1.48 (the open-source core) reads
        # cameraTopic and, without it, draws the first image topic in every panel.
        "imageMode": {"imageTopic": topic},
        "cameraTopic": topic,
        "cameraState": {},
        "followMode": "follow-pose",
        "scene": {},
        "transforms": {},
        "topics": {},
        "layers": {},
    }


def _three_d() -> dict[str, Any]:
    return {
        "foxglovePanelTitle": "base in odom (integrated from the base velocities)",
        "followTf": "odom",
        "followMode": "follow-none",  # the odom frame stays put, base_link drives across it
        "cameraState": {
            "perspective": True,
            "distance": 2.5,
            "phi": 50,
            "thetaOffset": 45,
            "targetOffset": [0, 0, 0],
            "target": [0, 0, 0],
            "targetOrientation": [0, 0, 0, 1],
            "fovy": 45,
            "near": 0.01,
            "far": 5000,
        },
        "scene": {"transforms": {"showLabel": True, "axisScale": 2}},
        "transforms": {},
        "topics": {},
        "layers": {
            "grid": {"layerId": "foxglove.Grid", "visible": True, "frameId": "odom", "size": 4, "divisions": 20}
        },
        "publish": {"type": "point"},
    }


def _split(items: Sequence[Any], direction: str) -> Any:
    """A mosaic tree splitting `items` evenly along `direction`."""
    if len(items) == 1:
        return items[0]
    k = len(items) // 2
    return {
        "direction": direction,
        "first": _split(items[:k], direction),
        "second": _split(items[k:], direction),
        "splitPercentage": round(100 * k / len(items), 3),
    }


def build_layout(cameras: Sequence[str] = contract.CAMERAS, *, base: bool = True) -> dict[str, Any]:
    """The layout for episodes with these cameras (and a base, unless `base=False`)."""
    config: dict[str, Any] = {}

    def panel(kind: str, name: str, cfg: dict[str, Any]) -> str:
        pid = f"{kind}!{name}"
        config[pid] = cfg
        return pid

    images = [panel("ImageViewPanel", f"cam-{c}", _image(c)) for c in cameras]  # the Image panel's type id
    js, units = contract.JOINT_STATES_TOPIC, contract.UNITS
    arms = []
    for side in contract.SIDES:
        joints = [f"{side}_{j}" for j in _ARM]
        arms += [
            panel(
                "Plot",
                f"{side}-position",
                _plot(f"{side} arm position (rad)", [(_joint_path(js, j, "position"), j) for j in joints]),
            ),
            panel(
                "Plot",
                f"{side}-velocity",
                _plot(f"{side} arm velocity (rad/s)", [(_joint_path(js, j, "velocity"), j) for j in joints]),
            ),
            panel(
                "Plot",
                f"{side}-effort",
                _plot(
                    f"{side} arm effort ({units['effort'].split(' ')[0]} motor current)",
                    [(_joint_path(js, j, "effort"), j) for j in joints],
                ),
            ),
        ]
    grippers = [f"{s}_gripper" for s in contract.SIDES]
    bottom = [
        panel(
            "Plot",
            "gripper-effort",
            _plot("gripper effort (mA motor current)", [(_joint_path(js, g, "effort"), g) for g in grippers]),
        ),
        panel(
            "Plot",
            "gripper-position",
            _plot("gripper position (0 closed, 1 open)", [(_joint_path(js, g, "position"), g) for g in grippers]),
        ),
    ]
    if base:
        b = contract.BASE_TOPIC
        bottom.append(
            panel(
                "Plot",
                "base-velocity",
                _plot(
                    "base velocity (m/s, rad/s)",
                    [(f"{b}.linear_velocity.x", "linear m/s"), (f"{b}.angular_velocity.z", "angular rad/s")],
                ),
            )
        )
        bottom.append(panel("3D", "base", _three_d()))
    bottom.append(
        panel(
            "Plot",
            "progress",
            _plot(
                "progress: rules vs model",
                [
                    (f"{contract.PROGRESS_TOPIC}.progress", "label (rules)"),
                    (f"{contract.PREDICTED_TOPIC}.progress", "predicted"),
                ],
                (0.0, 1.0),
            ),
        )
    )
    rows = [_split(images, "row"), _split(arms, "row"), _split(bottom, "row")]
    tree = {
        "direction": "column",
        "first": rows[0],
        "second": {"direction": "column", "first": rows[1], "second": rows[2], "splitPercentage": 50},
        "splitPercentage": 40,
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": tree,
    }
