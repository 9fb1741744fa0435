"""`--pca K`: each view's standardised SPP vectors projected on the training frames' top K
principal directions, whitened, before FC 512 (an option outside the paper)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app
from progress_model.dataset import find_episodes, select
from progress_model.features import filled_cache_source, predict_video
from progress_model.runs import open_run_for_eval

runner = CliRunner()


@pytest.mark.parametrize("normalize", ["--normalize", "--no-normalize"])
def test_pca_run_whitens_the_training_frames(small: Path, tmp_path: Path, normalize: str) -> None:
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = tiny_train_args(
        small, run_dir, cache, "--pca", "8", normalize, "--epochs", "1", "--samples-per-episode", "2"
    )
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output

    run = open_run_for_eval(run_dir)
    model = run.model
    assert model.cfg.pca == 8 and model.view_fc[0].in_features == 8
    assert tuple(model.feat_proj.shape) == (len(model.cfg.cameras), model.cfg.feature_dim, 8)

    # The saved map takes the training frames (all of them: fewer than PCA_FRAMES) to
    # uncorrelated coordinates of variance 1 (and mean 0 once standardised; without the
    # normaliser FC 512's bias takes the mean).
    cams = model.cfg.cameras
    train = select(find_episodes(run.config.data, cams), run.split["train"])
    src = filled_cache_source(model, train, cams, cache, run.precision())
    x = torch.cat([src.get(i, r.frames).float() for i, r in enumerate(train)])
    z = (x - model.feat_shift) * model.feat_scale
    for v in range(len(cams)):
        c = (z[:, v] @ model.feat_proj[v]).double()
        if normalize == "--normalize":
            assert c.mean(0).abs().max() < 1e-3
        cov = (c - c.mean(0)).T @ (c - c.mean(0)) / len(c)
        assert torch.allclose(cov, torch.eye(8, dtype=torch.float64), atol=1e-3)

    test = select(find_episodes(run.config.data, cams), run.split["test"])
    y = predict_video(model, filled_cache_source(model, test, cams, cache, run.precision()), 0, test[0].frames)
    assert y.shape == (len(test[0].frames),) and np.isfinite(y).all()


def test_pca_beyond_the_frames_keeps_what_they_span(small: Path, tmp_path: Path) -> None:
    """More directions asked for than the training frames span: the rest are zero, none blows up."""
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = tiny_train_args(small, run_dir, cache, "--pca", "2000", "--epochs", "1", "--samples-per-episode", "1")
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    run = open_run_for_eval(run_dir)
    model = run.model
    proj = model.feat_proj  # tiny: F = 896 < 2000, so K = 896
    assert proj.shape[-1] == model.cfg.feature_dim == model.view_fc[0].in_features
    train = select(find_episodes(run.config.data, model.cfg.cameras), run.split["train"])
    n_train = sum(len(r.frames) for r in train)
    used = (proj.abs().sum(1) > 0).sum(-1)  # (V,) non-zero directions
    assert (used <= n_train).all() and (used > 0).all()
    assert torch.isfinite(proj).all()


def test_pca_bad_value_is_a_one_line_error(small: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    res = runner.invoke(app, tiny_train_args(small, run_dir, tmp_path / "cache", "--pca", "5000"))
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and "bad pca" in lines[0], res.stderr
    assert not run_dir.exists() or not any(run_dir.iterdir())
