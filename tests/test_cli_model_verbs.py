"""The shipped `mcapprog train|evaluate|predict|cache` wiring, through the CLI's entry (`mcaptools.cli.main`,
in process: conftest.run_app).

`python -m progress_model` is the same app: `cache info` is spelled the same both ways (a real process).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO, assert_one_line_error, run_app

SLOW = 900  # seconds for a subprocess that imports torch and trains: generous for a loaded machine


def test_train_evaluate_predict_cache_through_the_shipped_cli(tmp_path: Path, small: Path) -> None:
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    res = run_app(
        "train",
        "--data",
        small,
        "--run-dir",
        run_dir,
        "--backbone",
        "tiny",
        "--weights",
        "none",
        "--epochs",
        "1",
        "--samples-per-episode",
        "2",
        "--cache-dir",
        cache,
        "--num-workers",
        "0",
        "--no-eval",
    )
    assert res.returncode == 0, res.stderr
    assert (run_dir / "best.pt").is_file() and json.loads((run_dir / "config.json").read_text())["model"][
        "backbone"
    ] == "tiny"

    res = run_app(
        "evaluate",
        run_dir,
        "--no-audit",
        "--plot-episodes",
        "0",
        "--cache-dir",
        cache,
        "--out",
        tmp_path / "eval",
    )
    assert res.returncode == 0, res.stderr
    assert "| model | MAE [0-25]%" in res.stdout and (tmp_path / "eval" / "results.json").is_file()

    eps = tmp_path / "eps"
    eps.mkdir()
    ep = eps / "episode_9.mcap"
    shutil.copy(sorted(small.glob("*.mcap"))[0], ep)
    res = run_app("predict", run_dir, eps, "--from-start")
    assert res.returncode == 0, res.stderr
    assert f"{ep}:" in res.stdout and "ms/frame" in res.stdout

    res = run_app("cache", "info", "--cache-dir", cache)
    assert res.returncode == 0 and "tiny:" in res.stdout, res.stderr
    alias = subprocess.run(
        [sys.executable, "-m", "progress_model", "cache", "info", "--cache-dir", str(cache)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=SLOW,
    )
    assert alias.returncode == 0 and alias.stdout == res.stdout, alias.stderr
    res = run_app("cache", "clear", "--cache-dir", cache)
    assert res.returncode == 0 and "freed" in res.stdout
    assert ": 0 entries" in run_app("cache", "info", "--cache-dir", cache).stdout


def test_model_verbs_report_one_line_errors(tmp_path: Path, small: Path) -> None:
    res = run_app("predict", tmp_path / "nope", small)
    assert res.returncode == 1
    assert_one_line_error(res.stderr, str(tmp_path / "nope"), "run directory not found")
    res = run_app("evaluate", tmp_path / "nope", "--out", tmp_path / "o")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, str(tmp_path / "nope"))
    assert not (tmp_path / "o").exists()
    res = run_app("train", "--data", small, "--run-dir", tmp_path / "r", "--cameras", "cam_high,cam_high")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "bad --cameras", "cam_high given twice")
    assert not (tmp_path / "r").exists()
