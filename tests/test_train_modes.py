"""Training without the cache: --finetune (backbone trained) and --no-cache (frozen, recomputed)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from progress_model.model import ModelConfig, build_model
from progress_model.runs import load_checkpoint
from progress_model.train import TrainConfig, train


def config(sample: list[Path], run_dir: Path, **kw: object) -> TrainConfig:
    base = dict(
        data=[str(p) for p in sample[:5]],
        run_dir=str(run_dir),
        backbone="tiny",
        weights="none",
        epochs=1,
        samples_per_episode=1,
        batch_size=2,
        max_len=12,
        cameras=["cam_high"],
        num_workers=2,
        cache_dir=str(run_dir.parent / "cache"),
        audit=False,
        plot_episodes=0,
    )
    base.update(kw)
    return TrainConfig.from_flat(**base)


def test_finetune_trains_the_backbone(tmp_path: Path, sample: list[Path]) -> None:
    run = train(config(sample, tmp_path / "ft", finetune=True))
    torch.manual_seed(0)
    initial = build_model(ModelConfig(backbone="tiny", weights="none", cameras=("cam_high",), finetune=True))
    trained = load_checkpoint(run / "last.pt")["model"]
    assert not torch.equal(trained["backbone.net.layers.0.weight"], initial.backbone.net.layers[0].weight)
    assert json.loads((run / "config.json").read_text())["model"]["finetune"] is True
    assert (run / "eval" / "quartiles.md").is_file()  # evaluated with features recomputed by its backbone
    assert not (tmp_path / "cache").exists()  # a finetuned backbone never touches the feature cache


def test_no_cache_recomputes_the_frozen_features(tmp_path: Path, sample: list[Path]) -> None:
    run = train(config(sample, tmp_path / "nc", cache=False, eval_at_end=False))
    trained = load_checkpoint(run / "last.pt")["model"]
    torch.manual_seed(0)
    initial = build_model(ModelConfig(backbone="tiny", weights="none", cameras=("cam_high",)))
    assert torch.equal(trained["backbone.net.layers.0.weight"], initial.backbone.net.layers[0].weight)  # frozen
    assert not torch.equal(trained["view_fc.0.weight"], initial.view_fc[0].weight)  # head trained
    assert not (tmp_path / "cache").exists()
