"""predict --ensemble-with: progress is the mean of several runs' models, each with its own LSTM
state, online and in the written channel; members that read other views are refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_run_config
from typer.testing import CliRunner

from mcaptools import contract
from mcaptools.cli import app as mcapprog
from mcaptools.episode.reader import EpisodeReader
from progress_model.errors import ModelError
from progress_model.model import ModelConfig, build_model
from progress_model.predict import Predictor, predict_episode
from progress_model.runs import load_model


@pytest.fixture(scope="module")
def second_run(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    from progress_model.train import train

    return train(tiny_run_config(sample[:5], tmp_path_factory.mktemp("second-run"), seed=1))


def test_the_mean_of_the_members_online_and_written(
    tiny_run: Path, second_run: Path, sample: list[Path], tmp_path: Path
) -> None:
    ep = tmp_path / sample[6].name
    shutil.copy(sample[6], ep)
    alone = [predict_episode(Predictor.load(d), ep, None, 16).values for d in (tiny_run, second_run)]
    both = predict_episode(Predictor.load(tiny_run, ensemble_with=[second_run]), ep, None, 16).values
    assert not np.allclose(alone[0], alone[1], atol=1e-3)  # two different members
    np.testing.assert_allclose(both, (alone[0] + alone[1]) / 2, atol=1e-6)

    res = CliRunner().invoke(
        mcapprog, ["predict", str(tiny_run), str(ep), "--from-start", "--ensemble-with", str(second_run)]
    )
    assert res.exit_code == 0, res.stderr
    with EpisodeReader(ep) as r:
        written = r.progress(contract.PREDICTED_TOPIC)
        meta = r.metadata(contract.PREDICTION_METADATA)
    assert written is not None and np.allclose(written, both, atol=1e-6)
    assert meta is not None and meta["ensemble_with"] == str(second_run.resolve()) and meta["backbone"] == "tiny,tiny"


def test_members_must_read_the_same_views(tiny_run: Path) -> None:
    model, _ = load_model(tiny_run)
    other = build_model(ModelConfig(backbone="tiny", weights="none", cameras=("cam_high",), pca=0))
    with pytest.raises(ModelError, match="members must read the same views") as e:
        Predictor(model, others=[(other, "fp32")])
    assert "\n" not in str(e.value)
