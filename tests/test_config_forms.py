"""TrainConfig nests ModelConfig and Sampling, one default per knob; a run's files keep the flat
form every run so far wrote (config.json's "train", checkpoints' "train_config"), and both the
flat and the nested form load."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import torch

from progress_model.config import ModelConfig, Sampling, TrainConfig
from progress_model.train import train

# config.json's "train" as runs before the nesting wrote it (these keys, in this order)
OLD_TRAIN = json.loads(
    '{"data": ["/x/episodes"], "run_dir": "runs/old", "recipe": "default", "backbone": "tiny", '
    '"cameras": ["cam_high", "cam_right_wrist"], "weights": "none", "input_size": 0, "finetune": false, '
    '"dropout": 0.5, "output": "sigmoid", "normalize": true, "skip_readout": false, "pca": 0, "epochs": 2, '
    '"batch_size": 16, "samples_per_episode": 2, "lr": 0.001, "lr_schedule": "cosine", "warmup_steps": 50, '
    '"beta1": 0.9, "beta2": 0.999, "weight_decay": 0.0, "frame_loss": 0.5, "patience": 6, "segments": true, '
    '"segment_prob": 0.25, "min_segment": 16, "vfr": true, "vfr_max_parts": 4, "vfr_max_stride": 10, '
    '"base_stride": 1, "max_len": 0, "split_file": null, "val_fraction": 0.15, "test_fraction": 0.2, "seed": 0, '
    '"device": "auto", "num_workers": 0, "cache": true, "cache_dir": "/x/cache", "precision": "auto", '
    '"extract_batch": 32, "eval_at_end": false, "audit": true, "plot_episodes": 3}'
)

# what runs write since the noise on the head's inputs (session 13), --frame-augment (session 15) and
# --monotone (session 18): four more keys after frame_loss, one after skip_readout
NOW_TRAIN = {
    **{k: v for k, v in OLD_TRAIN.items() if list(OLD_TRAIN).index(k) <= list(OLD_TRAIN).index("skip_readout")},
    "monotone": False,
    **{
        k: v
        for k, v in OLD_TRAIN.items()
        if list(OLD_TRAIN).index("skip_readout") < list(OLD_TRAIN).index(k) <= list(OLD_TRAIN).index("frame_loss")
    },
    **dict.fromkeys(("feature_noise", "feature_shift", "view_dropout"), 0.0),
    "frame_augment": 0,
    **{k: v for k, v in OLD_TRAIN.items() if list(OLD_TRAIN).index(k) > list(OLD_TRAIN).index("frame_loss")},
}


def test_the_old_flat_form_loads_and_is_what_runs_still_write() -> None:
    cfg = TrainConfig.from_dict(OLD_TRAIN)
    assert (cfg.model.backbone, cfg.model.cameras, cfg.model.pca, cfg.epochs) == (
        "tiny",
        ("cam_high", "cam_right_wrist"),
        0,
        2,
    )
    assert (cfg.sampling.segment_prob, cfg.sampling.min_segment, cfg.sampling.vfr_max_stride) == (0.25, 16, 10)
    # a run from before the input noise trained without it, whatever today's defaults
    assert (cfg.feature_noise, cfg.feature_shift, cfg.view_dropout, cfg.frame_augment) == (0.0, 0.0, 0.0, 0)
    assert cfg.model.monotone is False and TrainConfig.from_flat(monotone=True).to_dict()["monotone"] is True
    assert cfg.to_dict() == NOW_TRAIN and list(cfg.to_dict()) == list(NOW_TRAIN)  # same keys, same order
    assert list(TrainConfig().to_dict()) == list(NOW_TRAIN)
    assert [f.name for f in TrainConfig.options()] == list(NOW_TRAIN)  # the CLI's options
    # a run from before a knob existed (no "pca"): that knob's one default; unknown keys are ignored
    older = {k: v for k, v in OLD_TRAIN.items() if k != "pca"} | {"from_a_later_version": 1}
    assert TrainConfig.from_dict(older).model.pca == ModelConfig().pca == 128


def test_the_nested_form_loads_and_flat_names_build_it() -> None:
    cfg = TrainConfig.from_dict(OLD_TRAIN)
    assert TrainConfig.from_dict(dataclasses.asdict(cfg)) == cfg
    assert TrainConfig.from_flat(**NOW_TRAIN) == cfg
    base = TrainConfig.from_flat(model=ModelConfig(backbone="tiny", pca=4), lr=0.01, min_segment=8)
    assert (base.model.backbone, base.model.pca, base.lr, base.sampling.min_segment) == ("tiny", 4, 0.01, 8)
    assert TrainConfig.from_flat(model=base.model, pca=0).model.backbone == "tiny"


def test_every_knob_has_one_name_and_one_default() -> None:
    names = [f.name for c in (TrainConfig, ModelConfig, Sampling) for f in dataclasses.fields(c)]
    assert len(names) == len(set(names))  # a flat name finds one field
    assert TrainConfig().sampling == Sampling() and TrainConfig().model == ModelConfig()
    # the model's input side: as asked in the flat form (0), resolved where the model is stored
    m = ModelConfig(backbone="tiny")
    assert (m.input_size, m.side, m.to_dict()["input_size"]) == (0, 64, 64)


def test_resume_of_a_run_in_the_old_flat_form(tiny_run: Path, tmp_path: Path) -> None:
    run = shutil.copytree(tiny_run, tmp_path / "run")
    stored = json.loads((run / "config.json").read_text())
    old = {k: stored["train"][k] for k in OLD_TRAIN}  # the old keys, in the old order, and nothing else
    assert list(stored["train"]) == list(NOW_TRAIN)
    (run / "config.json").write_text(json.dumps(stored | {"train": old}))
    ckpt = torch.load(run / "last.pt", weights_only=True)
    ckpt["train_config"] = old
    torch.save(ckpt, run / "last.pt")
    train(TrainConfig(run_dir=str(run)), resume=True, overrides={"epochs": 3})
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 3
    # written back in today's form: the run's old keys, and the knobs it predates as it trained (0)
    want = {k: old.get(k, 0.0) for k in NOW_TRAIN} | {"epochs": 3}
    assert json.loads((run / "config.json").read_text())["train"] == want
