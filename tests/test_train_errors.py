"""Bad input through the CLI verbs: one line on stderr, exit code 1, nothing half-written."""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import shutil
from pathlib import Path

import torch
from conftest import tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app as mcapprog
from progress_model import cli
from progress_model.train import TrainConfig

runner = CliRunner()
app = mcapprog


def run(*args: str) -> tuple[int, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stderr


def one_line_error(code: int, err: str) -> str:
    assert code == 1, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def tiny_args(data: Path, run_dir: Path, cache: Path, *extra: str) -> list[str]:
    return tiny_train_args(data, run_dir, cache, "--samples-per-episode", "2", *extra)


def test_cli_defaults_are_the_train_config_defaults() -> None:
    import inspect

    params = inspect.signature(cli.train).parameters
    defaults = TrainConfig().to_dict()
    for f in TrainConfig.options():  # every knob is an option, with the field's default
        if f.name in ("data", "cameras", "split_file", "cache_dir"):
            continue
        assert params[f.name].default == defaults[f.name], f.name
    assert params["cameras"].default.split(",") == defaults["cameras"]
    assert params["data"].default is None and params["split_file"].default is None


def test_existing_run_dir_is_refused_unless_resume_or_overwrite(tmp_path: Path, small: Path, tiny_run: Path) -> None:
    args = tiny_args(small, tmp_path / "run", tmp_path / "cache", "--epochs", "1")
    shutil.copytree(tiny_run, tmp_path / "run")  # a finished run
    code, err = run(*args)
    line = one_line_error(code, err)
    assert (
        line
        == f"error: {tmp_path / 'run'}: run directory exists; pass --resume to continue it or --overwrite to replace it"
    )
    code, err = run(*args, "--overwrite")
    assert code == 0, err
    (tmp_path / "notarun").mkdir()
    (tmp_path / "notarun" / "precious.txt").write_text("keep me")
    code, err = run(*tiny_args(small, tmp_path / "notarun", tmp_path / "cache", "--overwrite"))
    assert "refusing to overwrite" in one_line_error(code, err)
    assert (tmp_path / "notarun" / "precious.txt").read_text() == "keep me"
    # --resume of a finished run with more epochs continues it
    code, err = run("train", "--resume", str(tmp_path / "run"), "--epochs", "2")
    assert code == 0, err
    assert len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()) == 2


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path: Path, tiny_run: Path) -> None:
    run_dir = shutil.copytree(tiny_run, tmp_path / "run")  # two epochs
    good = hashlib.sha256((run_dir / "last.pt").read_bytes()).hexdigest()
    # an absurd learning rate blows the weights up; the next forward pass gives NaN
    code, err = run("train", "--resume", str(run_dir), "--epochs", "4", "--lr", "1e30")
    line = one_line_error(code, err)
    assert re.search(r"(loss|validation score) became nan", line, re.IGNORECASE) and "training stopped" in line
    assert f"kept last good checkpoint {run_dir / 'last.pt'} (epoch 2)" in line
    assert hashlib.sha256((run_dir / "last.pt").read_bytes()).hexdigest() == good
    ckpt = torch.load(run_dir / "last.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())


def test_bad_data_and_model_choices(tmp_path: Path, small: Path) -> None:
    code, err = run(*tiny_args(small, tmp_path / "a", tmp_path / "c", "--cameras", "cam_high,cam_top"))
    assert "lacks requested cam_top" in one_line_error(code, err)
    code, err = run(*tiny_args(small, tmp_path / "b", tmp_path / "c", "--backbone", "resnet19"))
    assert "unknown backbone 'resnet19'" in one_line_error(code, err)
    empty = tmp_path / "empty"
    empty.mkdir()
    code, err = run(*tiny_args(empty, tmp_path / "d", tmp_path / "c"))
    assert "no .mcap episodes found" in one_line_error(code, err)
    wrong = tmp_path / "wrong.pth"
    torch.save({"fc.weight": torch.zeros(3, 3)}, wrong)
    code, err = run(*tiny_args(small, tmp_path / "e", tmp_path / "c", "--weights", str(wrong)))
    assert "weights do not fit backbone tiny" in one_line_error(code, err)
    code, err = run("train", "--resume", str(tmp_path / "nowhere"))
    assert "nothing to resume" in one_line_error(code, err)


class Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("this must never run",))


def test_corrupt_and_foreign_checkpoints_are_refused(tmp_path: Path, small: Path, tiny_run: Path) -> None:
    run_dir = shutil.copytree(tiny_run, tmp_path / "run")
    best = run_dir / "best.pt"
    data = best.read_bytes()

    best.write_bytes(data[: len(data) // 2])  # truncated
    code, err = run("evaluate", str(run_dir), "--no-audit", "--out", str(tmp_path / "o"))
    assert f"{best}: not a readable checkpoint" in one_line_error(code, err)

    torch.save({"state_dict": {"w": torch.zeros(2)}}, best)  # someone else's checkpoint
    code, err = run("evaluate", str(run_dir), "--no-audit", "--out", str(tmp_path / "o"))
    assert one_line_error(code, err) == f"error: {best}: not an mcapprog progress-model checkpoint (foreign file)"

    torch.save({"x": Evil()}, best)  # arbitrary objects are never unpickled
    code, err = run("evaluate", str(run_dir), "--no-audit", "--out", str(tmp_path / "o"))
    assert "not a readable checkpoint" in one_line_error(code, err)

    with open(best, "wb") as f:
        pickle.dump({"format": "x"}, f)
    code, err = run("predict", str(run_dir), str(small))
    assert "not a readable checkpoint" in one_line_error(code, err)

    ckpt = torch.load(run_dir / "last.pt", weights_only=True)  # right format, wrong tensors
    ckpt["model"]["out.weight"] = torch.zeros(5, 5)
    torch.save(ckpt, best)
    code, err = run("evaluate", str(run_dir), "--no-audit", "--out", str(tmp_path / "o"))
    assert "checkpoint weights do not fit its model config" in one_line_error(code, err)
    assert json.loads((run_dir / "config.json").read_text())["model"]["backbone"] == "tiny"
