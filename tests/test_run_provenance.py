"""A run's config.json records what produced it: versions, the source commit, the resolved device
and precision, the cache folder and the episodes' image digests; a config.json from before (no
provenance) still evaluates and resumes."""

from __future__ import annotations

import json
import re
import shutil
from importlib import metadata
from pathlib import Path

import torch
from conftest import REPO, tiny_train_args
from typer.testing import CliRunner

from mcaptools import __version__
from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader

runner = CliRunner()


def test_config_records_provenance_and_old_configs_still_load(small: Path, tmp_path: Path) -> None:
    run, cache = tmp_path / "run", tmp_path / "cache"
    res = runner.invoke(app, tiny_train_args(small, run, cache, "--epochs", "1", "--samples-per-episode", "2"))
    assert res.exit_code == 0, res.stderr
    stored = json.loads((run / "config.json").read_text())
    prov = stored["provenance"]
    assert prov["mcapprog"] == __version__ and prov["torch"] == torch.__version__
    assert prov["lerobot"] == metadata.version("lerobot")
    if (REPO / ".git").exists():  # a checkout: its commit
        assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"]), prov
    assert prov["device"] == "cpu" and prov["precision"] in ("fp32", "bf16")
    assert prov["cache_dir"] == str(cache.resolve())
    split = json.loads((run / "split.json").read_text())
    paths = [p for part in ("train", "val", "test") for p in split[part]]
    assert sorted(prov["image_digests"]) == sorted(paths) and len(paths) == 5
    for p in paths:
        with EpisodeReader(Path(p)) as r:
            assert prov["image_digests"][p] == r.info.image_digest
    # a run from before provenance: evaluate and resume read it
    old = tmp_path / "old"
    shutil.copytree(run, old)
    stored.pop("provenance")
    (old / "config.json").write_text(json.dumps(stored))
    res = runner.invoke(app, ["evaluate", str(old), "--no-audit", "--plot-episodes", "0"])
    assert res.exit_code == 0, res.stderr
    res = runner.invoke(app, ["train", "--resume", str(old), "--epochs", "2"])
    assert res.exit_code == 0, res.stderr
    assert json.loads((old / "config.json").read_text())["provenance"]["device"] == "cpu"
