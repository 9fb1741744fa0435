"""--frame-augment K: K augmented copies of each training episode (progress_model.augment), decoded
with one fixed look per copy and camera, cached under their own keys, drawn by training only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_run_config

from progress_model.augment import Look, apply_look
from progress_model.config import TrainConfig
from progress_model.dataset import FrameDataset, find_episodes, look_of, with_copies
from progress_model.errors import ModelError
from progress_model.train import train

CAMS = ("cam_high", "cam_right_wrist")


def test_a_look_is_fixed_per_episode_camera_and_copy() -> None:
    a = Look.draw("965da138bcbc33526a5299786ff37a00", "cam_high", 1)
    assert Look.draw("965da138bcbc33526a5299786ff37a00", "cam_high", 1) == a
    assert Look.draw("965da138bcbc33526a5299786ff37a00", "cam_high", 2) != a
    assert Look.draw("965da138bcbc33526a5299786ff37a00", "cam_left_wrist", 1) != a
    assert Look.draw("0" * 32, "cam_high", 1) != a
    assert 0.7 <= a.gain <= 1.3 and 0.85 <= a.zoom <= 1.0


def test_apply_look_crops_maps_the_colours_and_encodes_again() -> None:
    import cv2

    img = np.zeros((48, 64, 3), np.uint8)
    img[:24, :32] = 100  # the top-left quarter
    jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()

    def copy(look: Look) -> np.ndarray:
        out = cv2.imdecode(np.frombuffer(apply_look(jpeg, look), np.uint8), cv2.IMREAD_COLOR)
        assert out is not None
        return out.astype(int)

    out = copy(Look(1.0, 1.0, (1.0, 1.0, 1.0), 0.5, 0.0, 0.0))
    assert out.shape == img.shape and np.abs(out[4:-4, 4:-4] - 100).max() <= 4  # that quarter, whole
    assert np.abs(copy(Look(1.0, 1.0, (1.0, 1.0, 1.0), 0.5, 1.0, 1.0))[4:-4, 4:-4]).max() <= 4  # none of it
    out = copy(Look(1.2, 1.0, (1.0, 0.5, 2.0), 1.0, 0.0, 0.0))
    assert np.abs(out[4:20, 4:28] - [120, 60, 240]).max() <= 4  # gain × each channel's
    assert apply_look(b"not a jpeg", Look.draw("0" * 32, "cam_high", 1)) == b"not a jpeg"


def test_copies_decode_other_frames_and_the_recording_stays(sample: list[Path]) -> None:
    refs = find_episodes([str(sample[0])], CAMS)
    both = with_copies(refs, 2)
    assert [r.look for r in both] == [0, 1, 2] and look_of(both[0], CAMS[0]) is None
    frame = int(refs[0].frames[10])
    plain, one, two = (FrameDataset(both, CAMS, 64, []).load(i, frame) for i in range(3))
    again = FrameDataset(both, CAMS, 64, []).load(1, frame)
    assert np.array_equal(one, again)  # a copy decodes the same every time
    assert not np.array_equal(plain, one) and not np.array_equal(one, two)
    assert abs(float(plain.mean()) - float(one.mean())) < 80  # the same scene, another look


def test_a_run_trains_on_cached_copies_and_lists_only_the_recordings(sample: list[Path], tmp_path: Path) -> None:
    cfg = tiny_run_config(sample[:5], tmp_path, frame_augment=1)
    run = train(cfg)
    split = json.loads((run / "split.json").read_text())
    entries = {p: json.loads(p.read_text()) for p in (tmp_path / "cache").rglob("*.json")}
    looks = {p: e for p, e in entries.items() if e.get("look") == 1}
    assert {e["episode"] for e in looks.values()} == set(split["train"])  # a copy per training episode
    assert len(looks) == len(split["train"]) * len(CAMS)
    assert len(entries) == len(looks) + sum(len(split[k]) for k in ("train", "val", "test")) * len(CAMS)
    for p, e in looks.items():  # each copy's rows are its own, beside the recording's
        (rec,) = [
            q for q, f in entries.items() if f["episode"] == e["episode"] and f["camera"] == e["camera"] and q != p
        ]
        a, b = np.load(rec.with_suffix(".npy")), np.load(p.with_suffix(".npy"))
        done = np.load(p.with_name(p.stem + ".mask.npy")).astype(bool)
        assert done.any() and not np.array_equal(a[done], b[done])
    steps = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(steps) == 2


def test_out_of_range_is_refused_by_name() -> None:
    with pytest.raises(ModelError, match="bad --frame-augment"):
        TrainConfig.from_flat(frame_augment=17).validate()
    assert TrainConfig.for_recipe("paper").frame_augment == 0


def test_each_sequence_reads_the_recording_or_a_copy(sample: list[Path]) -> None:
    from types import SimpleNamespace

    from progress_model.distributed import Dist
    from progress_model.train import Data, draw_batches

    refs = find_episodes([str(p) for p in sample[:4]], CAMS)
    cfg = TrainConfig.from_flat(samples_per_episode=50, frame_augment=2)
    job = SimpleNamespace(cfg=cfg, ddp=Dist())
    data = Data(with_copies(refs, 2), [], [], "features", {}, "fp32", 2)
    assert data.recorded == refs
    eps = [e for b in draw_batches(job, SimpleNamespace(np_rng=np.random.default_rng(0)), data) for e, _ in b]  # type: ignore[arg-type]
    assert len(eps) == 4 * 50  # the epoch is samples-per-episode per recorded episode, as without copies
    per = np.bincount(eps, minlength=12).reshape(3, 4)  # [copy, episode]
    assert np.all(per.sum(0) == 50) and np.all(per > 5)  # every recording and every copy is drawn
