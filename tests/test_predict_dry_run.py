"""`predict --dry-run` says it would write and writes nothing; a real run says it wrote."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from mcaptools import contract
from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader

runner = CliRunner()


def test_dry_run_says_so_and_writes_nothing(tiny_run: Path, sample: list[Path], tmp_path: Path) -> None:
    ep = tmp_path / sample[7].name
    shutil.copy(sample[7], ep)
    before = ep.read_bytes()
    res = runner.invoke(app, ["predict", str(tiny_run), str(ep), "--dry-run"])
    assert res.exit_code == 0, res.output
    line = res.stdout.strip()
    assert line.startswith(f"{ep}: ") and f"would write {contract.PREDICTED_TOPIC}, nothing written" in line, line
    assert "; wrote" not in line
    assert ep.read_bytes() == before
    res = runner.invoke(app, ["predict", str(tiny_run), str(ep)])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip().endswith(f"; wrote {contract.PREDICTED_TOPIC}"), res.stdout
    with EpisodeReader(ep) as r:
        assert r.progress(contract.PREDICTED_TOPIC) is not None
