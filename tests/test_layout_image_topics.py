"""`mcapprog layout`: every Image panel shows its own camera, in the JSON and in Foxglove Studio 1.48.

Studio 1.48 (the open-source core) reads an Image panel's topic from `cameraTopic`; newer
Foxglove reads `imageMode.imageTopic`. With only the latter, 1.48 draws the first image topic
in every panel. The viewer test opens a converted episode with the layout in the real Studio
core (headless Chromium, the foxglove-view harness: `FX=/tmp/fx bash setup.sh` from the
project's shared tools) and compares each panel's pixels with each camera's first frame; it is
skipped where the harness is not set up.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mcaptools import contract
from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader

runner = CliRunner()
FX = Path(os.environ.get("FX", "/tmp/fx"))


def _layout(*args: str | Path) -> dict:
    res = runner.invoke(app, ["layout", *map(str, args)])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def _image_panels(layout: dict) -> list[tuple[str, dict]]:
    def leaves(node):  # mosaic order: left to right
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    return [(p, layout["configById"][p]) for p in leaves(layout["layout"]) if p.startswith("ImageViewPanel!")]


@pytest.mark.parametrize(
    "cameras", [None, "cam_left_wrist,cam_high", "cam_high,cam_low,cam_left_wrist,cam_right_wrist"]
)
def test_each_image_panel_names_its_own_topic_under_both_keys(cameras: str | None) -> None:
    cams = cameras.split(",") if cameras else list(contract.CAMERAS)
    panels = _image_panels(_layout(*(["--cameras", cameras] if cameras else [])))
    assert [cfg["foxglovePanelTitle"] for _, cfg in panels] == cams
    for (_, cfg), cam in zip(panels, cams):
        topic = contract.image_topic(cam)
        assert cfg["imageMode"]["imageTopic"] == topic  # current Foxglove
        assert cfg["cameraTopic"] == topic  # Studio 1.48
    assert len({cfg["cameraTopic"] for _, cfg in panels}) == len(cams)


def test_layout_of_a_file_names_its_cameras(converted_hdf5: Path) -> None:
    panels = _image_panels(_layout(converted_hdf5 / "episode_0.mcap"))
    assert [cfg["cameraTopic"] for _, cfg in panels] == [contract.image_topic(c) for c in contract.CAMERAS]


_SEPARATOR = np.array([214, 214, 214])  # the mosaic's 2-px grey split lines in Studio 1.48


def _top_row_boxes(shot: np.ndarray, n: int) -> list[tuple[int, int, int, int]]:
    """(x0, y0, x1, y1) of the last n panel contents of the mosaic's top row (the image panels;
    the sidebar's edge is another such line): between the separator columns, below the 33-px
    panel header, above the separator row."""
    is_sep = (np.abs(shot[60:300].astype(int) - _SEPARATOR).sum(2) == 0).mean(0) > 0.9
    xs = np.flatnonzero(is_sep)
    firsts = [int(x) for i, x in enumerate(xs) if i == 0 or xs[i - 1] != x - 1]
    lasts = [int(x) for i, x in enumerate(xs) if i == len(xs) - 1 or xs[i + 1] != x + 1]
    boxes = []
    for x0, x1 in list(zip([e + 1 for e in lasts], firsts[1:] + [shot.shape[1]]))[-n:]:
        col = shot[:, (x0 + x1) // 2].astype(int)
        rows = np.flatnonzero(np.abs(col - _SEPARATOR).sum(1) == 0)
        boxes.append((x0, 33, x1, int(rows[rows > 100][0])))
    return boxes


def _panel_vs_frames(shot: np.ndarray, box: tuple[int, int, int, int], frames: dict[str, np.ndarray]) -> dict:
    """Mean absolute difference (grey levels) of the panel's image ("fit": scaled, centred) with
    each camera's frame resized to it; 3 px trimmed at the edges."""
    x0, y0, x1, y1 = box
    h, w = next(iter(frames.values())).shape[:2]
    s = min((x1 - x0) / w, (y1 - y0) / h)
    fw, fh = round(w * s), round(h * s)
    ox, oy = x0 + (x1 - x0 - fw) // 2, y0 + (y1 - y0 - fh) // 2
    crop = shot[oy + 3 : oy + fh - 3, ox + 3 : ox + fw - 3].astype(float)
    return {
        c: float(np.abs(crop - cv2.resize(f, (fw, fh), interpolation=cv2.INTER_AREA)[3:-3, 3:-3]).mean())
        for c, f in frames.items()
    }


@pytest.mark.skipif(
    not (FX / "run_view.sh").is_file() or shutil.which("chromium") is None,
    reason=f"the foxglove-view harness is not set up in {FX} (FX=… bash foxglove-view/setup.sh)",
)
def test_each_panel_shows_its_camera_in_foxglove_studio(converted_hdf5: Path, tmp_path: Path) -> None:
    mcap = converted_hdf5 / "episode_0.mcap"
    (tmp_path / "layout.json").write_text(json.dumps(_layout(mcap)))
    with EpisodeReader(mcap) as r:
        cams = r.info.cameras
        # as shown: the screenshot is BGR (cv2), the frames decoded into the episode's colour order
        frames = {c: cv2.imdecode(np.frombuffer(r.jpeg(c, 0), np.uint8), cv2.IMREAD_COLOR) for c in cams}
        if r.info.color_order.upper() == "RGB":
            frames = {c: f[..., ::-1] for c, f in frames.items()}
    # seconds for Studio to load the file and draw: 12 mostly does on 2 busy cores; once more with
    # 25 when a panel still shows no image (its "Waiting for images" text matches no camera)
    for wait in (12, 25):
        shot = tmp_path / f"shot-{wait}.png"
        res = subprocess.run(
            ["bash", str(FX / "run_view.sh"), str(mcap), str(shot), str(tmp_path / "layout.json")],
            capture_output=True,
            text=True,
            env={**os.environ, "FX": str(FX), "WAIT": str(wait)},
            timeout=wait + 120,
        )
        assert res.returncode == 0, res.stdout + res.stderr
        img = cv2.imread(str(shot))
        boxes = _top_row_boxes(img, len(cams))
        if all(min(_panel_vs_frames(img, b, frames).values()) < 10 for b in boxes):
            break
    for cam, box in zip(cams, boxes):
        diff = _panel_vs_frames(img, box, frames)
        others = min(v for c, v in diff.items() if c != cam)
        # measured: 1.7-3.8 grey levels to its own camera, ≥ 24 to the others (the two wrist
        # cameras look alike); with the 1.48 bug every panel matched cam_high within 5
        assert diff[cam] < 10 and others > 2 * diff[cam] + 8, (cam, box, diff)
