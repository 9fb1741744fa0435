"""Long verbs show a progress bar on stderr when it is a terminal, and none when it is not."""

from __future__ import annotations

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
