"""`train --resume RUN` honours the options that may change on resume and refuses the rest in one
line naming the option; a resume with the allowed ones continues the run bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app

runner = CliRunner()
FAST = ("--samples-per-episode", "2", "--lr-schedule", "constant", "--warmup-steps", "0")


def train(*args: str | Path) -> tuple[int, str]:
    res = runner.invoke(app, [str(a) for a in args])
    return res.exit_code, res.stderr


@pytest.fixture(scope="module")
def one_epoch(small: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("resume-options")
    code, err = train(*tiny_train_args(small, tmp / "run", tmp / "cache", "--epochs", "1", *FAST))
    assert code == 0, err
    return tmp / "run", tmp


def _copy_run(run: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(run, dst)
    return dst


@pytest.mark.parametrize(
    ("option", "named"),
    [
        (["--batch-size", "3"], "--batch-size"),
        (["--seed", "4"], "--seed"),
        (["--no-normalize"], "--no-normalize"),
        (["--backbone", "resnet18"], "--backbone"),
        (["--data", "/elsewhere"], "--data"),
        (["--overwrite"], "--overwrite"),
    ],
)
def test_options_that_cannot_change_are_refused_in_one_line(one_epoch, option: list[str], named: str) -> None:
    run, _ = one_epoch
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    code, err = train("train", "--resume", run, "--epochs", "2", *option)
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {run}: {named}"), err
    assert "--epochs" in lines[0] or named == "--overwrite", err  # says what may change
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing written


def test_batch_size_says_why(one_epoch) -> None:
    run, _ = one_epoch
    code, err = train("train", "--resume", run, "--batch-size", "3")
    assert code == 1 and "sampling stream" in err, err


def test_allowed_options_are_honoured_and_the_run_continues_bit_for_bit(one_epoch, small: Path, tmp_path: Path) -> None:
    run, base = one_epoch
    resumed = _copy_run(run, tmp_path / "resumed")
    other_cache = tmp_path / "other-cache"
    code, err = train(
        "train", "--resume", resumed, "--epochs", "2", "--eval", "--no-audit", "--plot-episodes", "0",
        "--cache-dir", other_cache, "--num-workers", "1", "--patience", "9", "--device", "cpu",
    )  # fmt: skip
    assert code == 0, err
    cfg = json.loads((resumed / "config.json").read_text())["train"]
    assert (cfg["epochs"], cfg["eval_at_end"], cfg["audit"], cfg["plot_episodes"]) == (2, True, False, 0)
    assert (cfg["cache_dir"], cfg["num_workers"], cfg["patience"], cfg["device"]) == (str(other_cache), 1, 9, "cpu")
    assert any(other_cache.rglob("*")), "the features were cached in the new --cache-dir"
    results = json.loads((resumed / "eval" / "results.json").read_text())  # --eval: the test report
    assert results["audit"] == {}  # --no-audit
    assert not list((resumed / "eval" / "plots").glob("progress_*.png"))  # --plot-episodes 0
    # the same two epochs in one go: the same weights, bit for bit
    code, err = train(*tiny_train_args(small, tmp_path / "straight", base / "cache", "--epochs", "2", *FAST))
    assert code == 0, err
    a = torch.load(resumed / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
