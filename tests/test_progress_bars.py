"""Long verbs show a progress bar on stderr when it is a terminal, and none when it is not."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mcaptools.cli import app

runner = CliRunner()


@pytest.fixture
def episodes(sample: list[Path], tmp_path: Path) -> Path:
    folder = tmp_path / "eps"
    folder.mkdir()
    for p in sample[7:9]:
        shutil.copy(p, folder / p.name)
    return folder


def test_predict_bar(tiny_run: Path, episodes: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = runner.invoke(app, ["predict", str(tiny_run), str(episodes), "--dry-run"])
    assert res.exit_code == 0 and "predict" not in res.stderr, res.stderr  # not a terminal: no bar
    monkeypatch.setenv("FORCE_COLOR", "1")  # rich takes stderr for a terminal
    res = runner.invoke(app, ["predict", str(tiny_run), str(episodes), "--dry-run"])
    assert res.exit_code == 0, res.output
    assert "predict" in res.stderr and "2/2" in res.stderr, res.stderr


def test_train_bar_shows_no_nan_and_train_says_where_it_wrote(
    tiny_run: Path, small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from conftest import tiny_train_args

    monkeypatch.setenv("FORCE_COLOR", "1")
    run = tmp_path / "run"
    cache = tiny_run.parent / "cache"  # the features of these episodes and cameras are there already
    args = tiny_train_args(small, run, cache, "--epochs", "1", "--samples-per-episode", "2")
    res = runner.invoke(app, [*args, "--cameras", "cam_high,cam_right_wrist"])
    assert res.exit_code == 0, res.stderr
    err = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", res.stderr)  # the terminal's colours and cursor moves
    assert "epoch 1/1" in err and "loss –" in err, err  # the bar before its first step ends
    assert "loss nan" not in err, err
    said = " ".join(err.split())
    assert f"run in {run} (config.json, metrics.jsonl, best.pt, last.pt); no test-split report (--no-eval)" in said


def test_evaluate_bar(tiny_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "eval"
    res = runner.invoke(app, ["evaluate", str(tiny_run), "--out", str(out), "--plot-episodes", "0"])
    assert res.exit_code == 0 and "evaluate" not in res.stderr, res.stderr
    monkeypatch.setenv("FORCE_COLOR", "1")
    res = runner.invoke(app, ["evaluate", str(tiny_run), "--out", str(tmp_path / "eval2"), "--plot-episodes", "0"])
    assert res.exit_code == 0, res.output
    n = len(json.loads((out / "results.json").read_text())["test_episodes"]) * 5  # plain + 4 audit conditions
    assert "evaluate" in res.stderr and f"{n}/{n}" in res.stderr, res.stderr
