"""Metrics and baselines on small hand-computed examples."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from progress_model.dataset import EpisodeRef
from progress_model.evaluate import (
    QUARTILES,
    AverageIndex,
    RandomBaseline,
    condition_frames,
    evaluate,
    quartile_index,
    score_video,
    spearman,
    static_baseline,
    summarize,
    voc,
)


def ref(start: int, end: int, task: str = "cabinet", name: str = "a") -> EpisodeRef:
    return EpisodeRef(
        path=f"/x/{name}.mcap",
        task=task,
        frame_count=end + 3,
        start=start,
        end=end,
        image_digest=name,
        cameras=("cam_high",),
        image_size=(480, 640),
        color_order="RGB",
    )


def test_labels_are_linear_inside_the_action() -> None:
    r = ref(10, 14)
    assert r.frames.tolist() == [10, 11, 12, 13, 14]
    assert r.labels(r.frames).tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_quartile_bins() -> None:
    got = quartile_index(np.array([0.0, 0.24, 0.25, 0.5, 0.74, 0.75, 0.99, 1.0]))
    assert got.tolist() == [0, 0, 1, 2, 2, 3, 3, 3]


def test_spearman_and_voc() -> None:
    assert spearman(np.arange(5), np.arange(5)) == pytest.approx(1.0)
    assert spearman(np.arange(5), -np.arange(5)) == pytest.approx(-1.0)
    # ties get their average rank: x ranks [0, 1.5, 1.5, 3] against [0, 1, 2, 3] → 4.5 / √22.5
    assert spearman(np.array([1, 2, 2, 3]), np.arange(4)) == pytest.approx(4.5 / np.sqrt(22.5))
    assert voc(np.full(7, 0.5)) == 0.0  # constant: no order, defined as 0
    assert voc(np.array([0.1, 0.3, 0.2, 0.9])) == pytest.approx(0.8)  # ranks 0,2,1,3 vs 0,1,2,3


def test_average_index_by_hand() -> None:
    ai = AverageIndex([ref(0, 2), ref(0, 4)])  # labels [0, .5, 1] and [0, .25, .5, .75, 1]
    assert ai.curve.tolist() == pytest.approx([0.0, 0.375, 0.75, 0.75, 1.0])
    # past the longest training video: 1.0
    assert ai(0, np.arange(7)).tolist() == pytest.approx([0.0, 0.375, 0.75, 0.75, 1.0, 1.0, 1.0])
    # it sees only the index: the same curve whatever the frames
    assert ai(0, np.arange(100, 103)).tolist() == pytest.approx([0.0, 0.375, 0.75])


def test_static_and_random_baselines() -> None:
    r = ref(0, 4)
    s = score_video(static_baseline, 0, r, r.frames)
    assert s.whole_err == pytest.approx(0.5 + 0.25 + 0 + 0.25 + 0.5)
    rnd = RandomBaseline(seed=1)
    a, b = rnd(0, np.arange(50)), rnd(0, np.arange(50))
    assert (a == b).all() and 0 <= a.min() and a.max() <= 1  # reproducible, uniform in [0, 1]
    long = ref(0, 20000)
    mae = summarize(evaluate(RandomBaseline(0), [long]))["frame_weighted"]["whole"]
    assert mae == pytest.approx(100 / 3, abs=1.0)  # E|U − p| over uniform p is 1/3


def counting(ep: int, frames: np.ndarray) -> np.ndarray:
    """A predictor that only counts the frames it was fed: 0 … 1 over the fed video."""
    n = len(frames)
    return np.arange(n) / max(n - 1, 1)


def test_quartiles_are_fed_as_separate_videos() -> None:
    r = ref(0, 8)  # 9 frames, labels 0, .125, …, 1
    s = score_video(counting, 0, r, r.frames)
    assert s.whole_err == pytest.approx(0.0)  # counting is perfect on whole videos…
    # …and each quartile restarts the count at 0: q0 [0,1] vs [0,.125]; q1 [0,1] vs [.25,.375];
    # q2 [0,1] vs [.5,.625]; q3 [0,.5,1] vs [.75,.875,1]
    assert s.quart_frames == [2, 2, 2, 3]
    assert s.quart_err == pytest.approx([0.875, 0.875, 0.875, 1.125])
    summ = summarize([s])["frame_weighted"]
    assert summ["quartiles"] == pytest.approx(100 * 3.75 / 9, abs=1e-3)
    assert summ[QUARTILES[3]] == pytest.approx(100 * 1.125 / 3, abs=1e-3)


def test_quartile_evaluation_resets_the_lstm_state() -> None:
    """A quartile's prediction equals a fresh run on its frames, not the tail of the whole-video run."""
    from progress_model.features import predict_video
    from progress_model.model import ModelConfig, ProgressModel

    torch.manual_seed(0)
    model = ProgressModel(ModelConfig(backbone="tiny", weights="none", cameras=("cam_high",), pca=0)).eval()
    feats = torch.randn(40, 1, model.cfg.feature_dim)

    class Rows:
        def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
            return feats[torch.from_numpy(np.asarray(frames))]

    calls: list[np.ndarray] = []

    def predict(ep: int, frames: np.ndarray) -> np.ndarray:
        calls.append(frames)
        return predict_video(model, Rows(), ep, frames)

    r = ref(0, 39)
    s = score_video(predict, 0, r, r.frames)
    assert [c[0] for c in calls] == [0, 0, 10, 20, 30]  # whole, then each quartile from its own start
    whole = predict_video(model, Rows(), 0, r.frames)
    q3 = predict_video(model, Rows(), 0, r.frames[30:])
    with torch.no_grad():
        fresh = model.head(feats[None, 30:])[0][0].numpy()
    assert np.allclose(q3, fresh, atol=1e-6)
    assert not np.allclose(q3, whole[30:], atol=1e-4)  # carrying the state would give this instead
    assert s.quart_err[3] == pytest.approx(float(np.abs(q3 - r.labels(r.frames[30:])).sum()), rel=1e-5)


def test_frame_and_video_weighting() -> None:
    a, b = ref(0, 4, name="a"), ref(0, 2, task="chair", name="b")
    res = summarize(evaluate(static_baseline, [a, b]))
    # static errors: a [.5,.25,0,.25,.5] (mean .3), b [.5,0,.5] (mean 1/3)
    assert res["frame_weighted"]["whole"] == pytest.approx(100 * 2.5 / 8, abs=1e-3)
    assert res["video_weighted"]["whole"] == pytest.approx(100 * (0.3 + 1 / 3) / 2, abs=1e-3)
    assert res["per_task"]["chair"]["frame_weighted"]["whole"] == pytest.approx(100 / 3, abs=1e-3)
    assert res["per_task"]["cabinet"]["videos"] == 1


def test_frame_rate_conditions() -> None:
    f = np.arange(5, 10)
    assert condition_frames(f, "half_fps").tolist() == [5, 7, 9]
    assert condition_frames(f, "double_fps").tolist() == [5, 5, 6, 6, 7, 7, 8, 8, 9, 9]
    # the labels follow the frames: a perfect reader of the images stays perfect at any rate
    r = ref(5, 9)
    oracle = lambda ep, fr: r.labels(fr)  # noqa: E731
    for cond in ("plain", "half_fps", "double_fps"):
        assert summarize(evaluate(oracle, [r], cond))["frame_weighted"]["whole"] == 0.0
