"""`train --resume` checks the run before writing (issue 25): a config.json edited since last.pt
(cameras changed) is refused in one line with last.pt, metrics and config left as they were; and
the run directory is locked (flock) while a train or resume writes it, so a second one fails."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path

from conftest import assert_one_line_error, tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app


def run(*args: str | Path) -> tuple[int, str]:
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, res.stderr


def digests(run_dir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in run_dir.iterdir() if p.is_file()}


def test_resume_refuses_an_edited_config(tiny_run: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    cfg["train"]["cameras"] = ["cam_high"]
    (run_dir / "config.json").write_text(json.dumps(cfg))
    before = digests(run_dir)
    before.pop(".mcapprog-lock", None)
    code, err = run("train", "--resume", run_dir, "--epochs", "3")
    assert code == 1, err
    assert_one_line_error(err, "config.json", "edited since last.pt", "nothing written")
    after = digests(run_dir)
    after.pop(".mcapprog-lock", None)
    assert after == before


def test_a_locked_run_is_refused(tiny_run: Path, small: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    before = digests(run_dir)
    before.pop(".mcapprog-lock", None)
    fd = os.open(run_dir / ".mcapprog-lock", os.O_RDWR | os.O_CREAT)  # another train holds the run
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        code, err = run("train", "--resume", run_dir, "--epochs", "3")
        assert code == 1, err
        assert_one_line_error(err, str(run_dir), "in use by another mcapprog train")
        code, err = run(*tiny_train_args(small, run_dir, tmp_path / "cache", "--epochs", "1", "--overwrite"))
        assert code == 1, err
        assert_one_line_error(err, str(run_dir), "in use by another mcapprog train")
    finally:
        os.close(fd)
    after = digests(run_dir)
    after.pop(".mcapprog-lock", None)
    assert after == before
    code, err = run("train", "--resume", run_dir, "--epochs", "3")  # released: the resume runs
    assert code == 0, err
    epochs = [json.loads(ln)["epoch"] for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert epochs == sorted(set(epochs))
