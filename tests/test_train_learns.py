"""The default recipe learns progress from the images of held-out episodes, not from the clock.

Data: a small version of the learning benchmark's (bench/bench_learning.py): the hard sample
profile (action lengths spread 3×, per-episode cue pace, auto-exposure, sensor noise), two tasks.
The bars are checked by one function, and the same function must reject a frame counter
(Average-Index), a constant (Static 0.5) and a predictor that barely looks (reads the first
frame perfectly, then counts): each is fed through the same evaluation and controls.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from progress_model.dataset import EpisodeRef, find_episodes, select
from progress_model.evaluate import CONDITIONS, AverageIndex, evaluate, static_baseline, summarize
from progress_model.learning_bars import LearningBars, learning_failures, run_failures
from progress_model.train import TrainConfig, train

# Looser than the benchmark's (smaller data, smaller input), but each one a counter or a constant fails.
BARS = LearningBars(
    # the whole video from t_S, as online use feeds it: measured (session 9, wash_pan's start looking
    # like its end) 7.44 against Average-Index 7.93; a constant scores 25, so does a collapsed head
    whole_vs_average_index=1.1,
    quartile_max=None,
    quartiles_below_static=7.0,  # Static 25: clearly below
    last_quartile_max=37.5 - 12.5,  # Static 37.5 there, Average-Index ~70
    noise_ratio=1.5,
    frozen_ratio=1.5,
    fps_points=3.0,
)


@pytest.fixture(scope="module")
def trained(hard_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("learns")
    cfg = TrainConfig.from_flat(
        data=[str(hard_sample / "episodes")],
        run_dir=str(tmp / "run"),
        cache_dir=str(hard_sample / "features"),  # kept between sessions (see conftest.hard_sample)
        # the default backbone, pinned: the margins below were measured with MobileNetV2 at 112²
        backbone="mobilenet_v2",
        input_size=112,
        epochs=8,  # measured (session 8): quartiles 6.81 vs Static 25.23, noise 6.7×, frozen 5.6×, fps ±0.3
        samples_per_episode=32,
        num_workers=0,
        plot_episodes=1,
    )
    run = train(cfg)
    return run, json.loads((run / "eval" / "results.json").read_text())


def test_the_trained_model_reads_the_scene(trained: tuple[Path, dict]) -> None:
    run, res = trained
    assert run_failures(res, "run", BARS) == [], json.dumps(
        {k: res["summaries"][k]["frame_weighted"] for k in ("run", "Average-Index", "Static 0.5")}
    )
    split = json.loads((run / "split.json").read_text())
    assert res["test_episodes"] == split["test"] and not set(split["test"]) & set(split["train"])


def _scores(predict, refs: list[EpisodeRef], view, frozen_view, noise_view) -> tuple[dict, dict]:
    """Plain and control summaries of an adversary `predict(view)(ep, frames)`, as evaluate.audit_predictors does."""
    plain = summarize(evaluate(predict(view), refs))["frame_weighted"]
    audit = {
        "noise": summarize(evaluate(predict(noise_view), refs))["frame_weighted"],
        "frozen": summarize(evaluate(predict(frozen_view), refs))["frame_weighted"],
        **{c: summarize(evaluate(predict(view), refs, c))["frame_weighted"] for c in CONDITIONS[2:]},
    }
    return plain, audit


def test_the_bars_reject_a_frame_counter_a_constant_and_a_glance(trained: tuple[Path, dict]) -> None:
    run, res = trained
    split = json.loads((run / "split.json").read_text())
    refs = find_episodes(split["test"], ())
    train_refs = select(find_episodes(split["train"], ()), split["train"])
    base = {k: res["summaries"][k]["frame_weighted"] for k in ("Average-Index", "Static 0.5")}

    # "images" as a perfect reader would see them: the true progress of each fed frame
    def view(ep: int, frames: np.ndarray) -> np.ndarray:
        return refs[ep].labels(frames)

    def frozen_view(ep: int, frames: np.ndarray) -> np.ndarray:
        return np.full(len(frames), refs[ep].labels(frames[:1])[0])

    def noise_view(ep: int, frames: np.ndarray) -> np.ndarray:
        return np.random.default_rng([ep, len(frames)]).random(len(frames))

    mean_len = float(np.mean([r.length for r in train_refs]))
    ai = AverageIndex(train_refs)
    adversaries = {
        "frame counter": lambda v: ai,
        "constant": lambda v: static_baseline,
        "glance then count": lambda v: lambda ep, fr: np.clip(v(ep, fr[:1])[0] + np.arange(len(fr)) / mean_len, 0, 1),
    }
    for name, predict in adversaries.items():
        plain, audit = _scores(predict, refs, view, frozen_view, noise_view)
        assert learning_failures(plain, audit, base, BARS), f"{name} passes the learning bars: {plain}"
    # and a perfect reader passes them (the bars are not unreachable)
    plain, audit = _scores(lambda v: v, refs, view, frozen_view, noise_view)
    assert learning_failures(plain, audit, base, BARS) == [], (plain, audit)
