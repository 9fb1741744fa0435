"""A small configuration learns progress from the images of held-out sample episodes."""

from __future__ import annotations

import json
from pathlib import Path

from progress_model.train import TrainConfig, train


def test_beats_the_baselines_and_fails_on_noise(tmp_path: Path, sample: list[Path]) -> None:
    cfg = TrainConfig(
        data=[str(sample[0].parent)], run_dir=str(tmp_path / "run"), backbone="tiny", weights="none",
        epochs=20, samples_per_episode=8, lr=1e-3, num_workers=0, cache_dir=str(tmp_path / "cache"),
        plot_episodes=1,
    )
    run = train(cfg)
    res = json.loads((run / "eval" / "results.json").read_text())
    s = {name: v["frame_weighted"] for name, v in res["summaries"].items()}
    model, static, avg_index = s["run"], s["Static 0.5"], s["Average-Index"]
    split = json.loads((run / "split.json").read_text())
    assert res["test_episodes"] == split["test"] and not set(split["test"]) & set(split["train"])
    # segments (each quartile fed as its own video): Average-Index only counts frames and fails
    assert model["quartiles"] < avg_index["quartiles"] - 10, (model, avg_index)
    # whole videos: better than always saying 0.5
    assert model["whole"] < static["whole"] - 5, (model, static)
    # with frames replaced by noise the model has nothing to go on: no better than Static (−3 points)
    noise = res["audit"]["run"]["noise"]["frame_weighted"]
    assert noise["whole"] >= static["whole"] - 3, (noise, static)
    # the report is there in all three forms, and the plots
    for name in ("quartiles", "actions", "audit"):
        assert (run / "eval" / f"{name}.md").is_file() and (run / "eval" / f"{name}.csv").is_file()
    assert (run / "eval" / "plots" / "quartiles.png").stat().st_size > 1000
    assert len(list((run / "eval" / "plots").glob("progress_*.png"))) == 1
