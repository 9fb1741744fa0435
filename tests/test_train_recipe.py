"""`train --recipe paper`: the paper's pipeline and training exactly; options typed beside it still apply."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import assert_one_line_error, tiny_train_args

from mcaptools.cli import main
from progress_model.config import PAPER_RECIPE, TrainConfig


def _train(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        main([*args])
    return int(e.value.code or 0), capsys.readouterr().err


def test_paper_recipe_sets_the_papers_training(small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = tiny_train_args(small, run, tmp_path / "cache", "--epochs", "1", "--samples-per-episode", "1")
    code, err = _train(capsys, *args, "--recipe", "paper")
    assert code == 0, err
    cfg = json.loads((run / "config.json").read_text())
    for k, v in PAPER_RECIPE.items():
        assert cfg["train"][k] == (v if k != "backbone" else "tiny"), k  # --backbone tiny is typed
    assert cfg["train"]["recipe"] == "paper"
    assert cfg["model"]["normalize"] is False and cfg["model"]["pca"] == 0
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert first["lr"] == pytest.approx(1e-4)  # constant, no warm-up
    # and the defaults are not the paper's (what docs/model.md's table lists)
    d = TrainConfig()
    assert d.recipe == "default" and (d.model.normalize, d.model.pca, d.frame_loss, d.lr) == (True, 128, 0.5, 1e-3)
    assert (d.model.backbone, TrainConfig.for_recipe("paper").model.backbone) == ("mobilenet_v2", "mobilenet_v2")
    assert d.sampling.segment_prob == 0.5 and TrainConfig.for_recipe("paper").sampling.segment_prob == 1.0


def test_an_option_typed_beside_the_paper_recipe_wins(
    small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    args = tiny_train_args(small, run, tmp_path / "cache", "--epochs", "1", "--samples-per-episode", "1")
    code, err = _train(capsys, *args, "--recipe", "paper", "--lr", "3e-4", "--pca", "8")
    assert code == 0, err
    cfg = json.loads((run / "config.json").read_text())["train"]
    assert (cfg["lr"], cfg["pca"], cfg["normalize"], cfg["frame_loss"]) == (3e-4, 8, False, 0.0)


def test_an_unknown_recipe_is_one_line(small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    code, err = _train(capsys, *tiny_train_args(small, run, tmp_path / "cache"), "--recipe", "nanogpt")
    assert code == 1
    assert_one_line_error(err, "--recipe", "default or paper")
    assert not run.exists()


def test_for_recipe_builds_the_same_config_in_code() -> None:
    cfg = TrainConfig.for_recipe("paper", backbone="resnet18", lr=2e-4)
    assert (cfg.recipe, cfg.lr, cfg.precision) == ("paper", 2e-4, "fp32")
    assert (cfg.model.backbone, cfg.model.pca) == ("resnet18", 0)
