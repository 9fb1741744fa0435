"""`train --overwrite` removes only what the run's evaluation wrote under `eval/` (the files its
manifest lists), never the user's own `*.md`, `*.csv` or `plots/*.png` there (issue 25)."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import files_under, tiny_train_args
from typer.testing import CliRunner

from mcaptools.cli import app


def train(*args: str) -> None:
    res = CliRunner().invoke(app, list(args))
    assert res.exit_code == 0, res.stderr


def test_overwrite_keeps_the_users_files_in_eval(tmp_path: Path, small: Path) -> None:
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = tiny_train_args(
        small, run_dir, cache, "--epochs", "1", "--samples-per-episode", "2", "--cameras", "cam_high"
    )
    args.remove("--no-eval")
    train(*args, "--no-audit", "--plot-episodes", "1")
    ev = run_dir / "eval"
    written = json.loads((ev / ".mcapprog-eval.json").read_text())["files"]
    assert "quartiles.md" in written and "plots/quartiles.png" in written
    assert set(written) <= files_under(ev)
    mine = {"notes.md": "mine", "mine.csv": "a,b", "plots/photo.png": "png"}
    for name, text in mine.items():
        (ev / name).write_text(text)
    train(
        *tiny_train_args(
            small, run_dir, cache, "--epochs", "1", "--samples-per-episode", "2", "--cameras", "cam_high", "--overwrite"
        )
    )
    assert files_under(ev) == set(mine)
    assert all((ev / n).read_text() == t for n, t in mine.items())
