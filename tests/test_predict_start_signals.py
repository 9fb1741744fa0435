"""`predict` on an episode without the signal its start rule reads: one line, before the model loads.

A stationary four-camera recording (`sample --variant static4`: no base) with the cabinet rules,
whose start is the base driving. The check runs on the episodes' metadata before anything is
loaded: a run whose checkpoint is broken gives the same line.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from conftest import assert_one_line_error
from typer.testing import CliRunner

from mcaptools.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def static4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mcaptools.convert import convert_path
    from mcaptools.sample.generate import generate

    tmp = tmp_path_factory.mktemp("static4")
    generate(tmp / "hdf5", count=1, task="cabinet", frames=100, variant="static4")
    assert not convert_path(tmp / "hdf5", tmp / "mcap", task="cabinet").failed
    return tmp / "mcap" / "cabinet" / "episode_0.mcap"


def test_missing_start_signal_is_one_line_saying_what_to_do(static4: Path, tiny_run: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["predict", str(tiny_run), str(static4), "--rules", "cabinet", "--dry-run"])
    assert res.exit_code == 1, res.output
    assert_one_line_error(res.stderr, str(static4), "no base velocity", "base.linear", "--from-start", "--rules FILE")
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    # before loading anything: a run whose checkpoints are broken gives the same line
    broken = tmp_path / "run"
    shutil.copytree(tiny_run, broken)
    for ck in ("best.pt", "last.pt"):
        (broken / ck).write_bytes(b"not a checkpoint")
    res = runner.invoke(app, ["predict", str(broken), str(static4), "--rules", "cabinet", "--dry-run"])
    assert res.exit_code == 1 and "--from-start" in res.stderr and "checkpoint" not in res.stderr, res.stderr


def test_from_start_predicts_it(static4: Path, tiny_run: Path) -> None:
    res = runner.invoke(app, ["predict", str(tiny_run), str(static4), "--from-start", "--dry-run"])
    assert res.exit_code == 0, res.output
    assert f"{static4}: 100 frames" in res.stdout
