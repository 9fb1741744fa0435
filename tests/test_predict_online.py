"""Online prediction (Predictor) and writing the predicted channel into recorded episodes."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mcaptools import contract
from mcaptools.cli import app as mcapprog
from mcaptools.episode.reader import EpisodeReader
from progress_model.errors import ModelError
from progress_model.predict import Predictor, predict_episodes


@pytest.fixture(scope="module")
def run_dir(tiny_run: Path) -> Path:
    return tiny_run


def rgb_frames(path: Path, k: int, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    with EpisodeReader(path) as r:
        return {c: cv2.imdecode(np.frombuffer(r.jpeg(c, k), np.uint8), cv2.IMREAD_COLOR) for c in cameras}


def test_step_carries_state_and_reset_forgets(run_dir: Path, sample: list[Path]) -> None:
    p = Predictor.load(run_dir)
    assert p.cameras == ("cam_high", "cam_right_wrist")
    frames = [rgb_frames(sample[0], k, p.cameras) for k in range(0, 60, 6)]
    online = [p.step(f) for f in frames]
    assert all(0.0 <= v <= 1.0 for v in online)
    p.reset()
    assert p.step(frames[0]) == pytest.approx(online[0], abs=1e-6)  # a fresh episode again
    # one call over the whole sequence (what predict_episodes does in chunks) gives the same values
    p.reset()
    batch = torch.stack([p._prepare(f) for f in frames])
    assert np.allclose(p.step_resized(batch), online, atol=1e-5)
    with pytest.raises(ModelError, match="lacks camera"):
        p.step({"cam_high": frames[0]["cam_high"]})
    with pytest.raises(ModelError, match="uint8 RGB"):
        p.step({c: np.zeros((10, 10), np.uint8) for c in p.cameras})


def test_predict_episodes_writes_every_frame(tmp_path: Path, run_dir: Path, sample: list[Path]) -> None:
    ep = tmp_path / sample[6].name
    shutil.copy(sample[6], ep)
    with EpisodeReader(ep) as r:
        before = {t: len(r.message_offsets(t)[0]) for t in r.topics}
        jpeg_before = r.jpeg("cam_high", 17)
        n, seg = r.info.frame_count, r.segment
    reports = predict_episodes(run_dir, [ep], from_start=True)
    assert reports[0]["frames"] == n and reports[0]["ms_per_frame"] > 0 and "mae_action" in reports[0]
    with EpisodeReader(ep) as r:
        pred = r.progress(contract.PREDICTED_TOPIC)
        assert pred is not None and len(pred) == n  # frames outside [t_S, t_E] are predicted too
        assert r.segment == seg and r.jpeg("cam_high", 17) == jpeg_before
        meta = r.metadata(contract.PREDICTION_METADATA)
        assert meta is not None and meta["backbone"] == "tiny" and meta["cameras"] == "cam_high,cam_right_wrist"
        after = {t: len(r.message_offsets(t)[0]) for t in r.topics}
    assert after == {**before, contract.PREDICTED_TOPIC: n}
    # online stepping over the recorded frames gives the written values
    p = Predictor.load(run_dir)
    online = [p.step(rgb_frames(ep, k, p.cameras)) for k in range(12)]
    assert np.allclose(online, pred[:12], atol=0.02)  # full decode vs reduced JPEG decode
    predict_episodes(run_dir, [ep], from_start=True)  # again: replaces, does not duplicate
    with EpisodeReader(ep) as r:
        assert len(r.message_offsets(contract.PREDICTED_TOPIC)[0]) == n


def test_predict_cli(tmp_path: Path, run_dir: Path, sample: list[Path]) -> None:
    ep = tmp_path / sample[7].name
    shutil.copy(sample[7], ep)
    res = CliRunner().invoke(mcapprog, ["predict", str(run_dir), str(tmp_path)])
    assert res.exit_code == 0, res.stderr
    assert "ms/frame" in res.stdout and "MAE in action" in res.stdout
    res = CliRunner().invoke(mcapprog, ["predict", str(tmp_path / "nope"), str(ep)])
    assert res.exit_code == 1 and "run directory not found" in res.stderr
