"""predict ≡ evaluation inside the action: the start rule runs causally, then the model sees what evaluation feeds it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader
from mcaptools.rules import load_rules
from progress_model.dataset import decode_flag, decode_frame, find_episodes
from progress_model.evaluate import run_under_test
from progress_model.predict import CausalStart, Predictor, predict_episodes, signals_prefix
from progress_model.runs import open_run_for_eval

RULES = Path(__file__).resolve().parents[1] / "rules" / "cabinet.toml"


@pytest.fixture(scope="module")
def run(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The session's tiny run (trained on sample[:5]; these tests predict sample[9] and [10]) and a
    copy of its feature cache, which the evaluation here adds entries to."""
    cache = tmp_path_factory.mktemp("predict-eval") / "cache"
    shutil.copytree(tiny_run.parent / "cache", cache)
    return tiny_run, cache


def test_the_causal_start_is_the_annotated_start_known_a_hold_later(sample: list[Path]) -> None:
    start = CausalStart(load_rules(RULES))
    assert start.lag_frames == 9  # hold_s 0.2 at 50 Hz: the 10th frame of the run tells
    for path in sample[:4]:
        with EpisodeReader(path) as r:
            seg, signals = r.segment, r.signals()
        assert start.scan(signals) == (seg.start_frame, seg.start_frame + start.lag_frames)
        # nothing before: the prefix that ends one frame early finds no start (the idle spike is not one)
        assert start.find(signals_prefix(signals, seg.start_frame + start.lag_frames)) is None


def test_predict_reproduces_the_evaluation_inside_the_action(
    run: tuple[Path, Path], sample: list[Path], tmp_path: Path
) -> None:
    run_dir, cache = run
    ep = tmp_path / sample[9].name
    shutil.copy(sample[9], ep)
    # the evaluation's whole-video prediction: cached features, the action fed from a fresh state
    loaded = open_run_for_eval(run_dir)
    (ref,) = find_episodes([ep], loaded.model.cfg.cameras)
    evaluated = run_under_test(loaded, "run", [ref], cache, 0).predict(0, ref.frames)
    (report,) = predict_episodes(run_dir, [ep])
    with EpisodeReader(ep) as r:
        written = np.asarray(r.progress(contract.PREDICTED_TOPIC))
    t_s, known = report["start_frame"], report["start_known_at"]
    assert (t_s, known) == (ref.start, ref.start + 9)
    assert np.all(written[:known] == 0.0)  # before the rule can tell, online says 0
    inside = slice(known, ref.end + 1)
    assert np.allclose(written[inside], evaluated[known - t_s :], atol=2e-3)
    eval_mae = 100 * np.abs(evaluated[known - t_s :] - ref.labels(np.arange(known, ref.end + 1))).mean()
    assert report["mae_action_known"] == pytest.approx(eval_mae, abs=0.05)


def test_online_steps_give_what_predict_writes(run: tuple[Path, Path], sample: list[Path], tmp_path: Path) -> None:
    run_dir, _ = run
    ep = tmp_path / sample[10].name
    shutil.copy(sample[10], ep)
    predict_episodes(run_dir, [ep])
    p = Predictor.load(run_dir, rules=RULES)
    with EpisodeReader(ep) as r:
        written = r.progress(contract.PREDICTED_TOPIC)
        signals, seg, info = r.signals(), r.segment, r.info
        flag = decode_flag(info.image_size, p.size)
        online = []
        for k in range(seg.start_frame + 30):  # through the start and a while into the action
            frames = {c: decode_frame(r.jpeg(c, k), p.size, flag, info.color_order) for c in p.cameras}
            online.append(p.step(frames, signals_prefix(signals, k + 1)))
    assert p.started_at == seg.start_frame and p.detected_at == seg.start_frame + 9
    assert np.allclose(online, written[: len(online)], atol=2e-3)


def test_a_prefix_keeps_absent_signals_absent(sample: list[Path]) -> None:
    import dataclasses

    with EpisodeReader(sample[0]) as r:
        signals = dataclasses.replace(r.signals(), effort=None, velocity=None)  # e.g. an early recording
    head = signals_prefix(signals, 50)
    assert head.frame_count == 50 and head.effort is None and head.velocity is None
    assert head.base is not None and len(head.base) == 50 and head.absent == signals.absent


def test_a_start_rule_that_needs_the_future_is_refused(tmp_path: Path) -> None:
    from progress_model.errors import ModelError

    text = RULES.read_text().replace('at = "first"', 'at = "last_run"', 1)
    (tmp_path / "late.toml").write_text(text)
    with pytest.raises(ModelError, match="needs the future"):
        CausalStart(load_rules(tmp_path / "late.toml"))
