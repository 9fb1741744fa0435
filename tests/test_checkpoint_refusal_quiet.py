"""A refused checkpoint or weights file is our one line only (issue 25): torch's two-line
"Detected pickle protocol 4 …" UserWarning no longer comes before it. A process each: pytest
records warnings in process, so only a real process shows what a user's stderr gets."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

from conftest import assert_one_line_error, run_cli, tiny_train_args


def plain_pickle(path: Path) -> None:
    path.write_bytes(pickle.dumps({"model": {"w": [1.0]}}, protocol=4))


def only_one_line(res, *needles: str) -> None:
    assert res.returncode == 1, res.stderr
    assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1, res.stderr
    assert_one_line_error(res.stderr, *needles)


def test_refused_checkpoint(tiny_run: Path, sample: list[Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, symlinks=True)
    plain_pickle(run / "best.pt")
    res = run_cli("predict", run, sample[0], "--dry-run")
    only_one_line(res, "best.pt", "not a readable checkpoint")


def test_refused_weights_file(small: Path, tmp_path: Path) -> None:
    weights = tmp_path / "weights.pt"
    plain_pickle(weights)
    args = tiny_train_args(small, tmp_path / "run", tmp_path / "cache")
    args[args.index("--weights") + 1] = str(weights)
    only_one_line(run_cli(*args), "weights.pt", "not a readable state-dict file")
