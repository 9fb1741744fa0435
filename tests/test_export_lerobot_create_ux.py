"""What a user of `export lerobot --create` meets: files readable as the umask says (lerobot's
videos came out 0600), the provenance in `meta/mcapprog.json`, the repo id and root to load it
with, `--from` taking files, and a bar per episode on a terminal."""

from __future__ import annotations

import json
import os
import stat

import pytest
from conftest import RULES
from typer.testing import CliRunner

from mcaptools import __version__
from mcaptools.cli import app
from mcaptools.episode.reader import EpisodeReader

runner = CliRunner()


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.annotate import annotate
    from mcaptools.convert import convert_path
    from mcaptools.sample.generate import generate

    base = tmp_path_factory.mktemp("create-ux")
    generate(base / "h5", count=2, task="cabinet", frames=100, seed=5)
    assert not convert_path(base / "h5", base / "mcap", task="cabinet").failed
    mcaps = sorted((base / "mcap" / "cabinet").glob("*.mcap"))
    annotate(base / "mcap" / "cabinet", RULES / "cabinet.toml")
    root = base / "out" / "my_set"
    old = os.umask(0o002)  # group-writable, as on a shared cluster
    mp = pytest.MonkeyPatch()
    mp.setenv("FORCE_COLOR", "1")  # stderr taken for a terminal: the bar is drawn
    try:
        res = runner.invoke(app, ["export", "lerobot", str(root), "--create", "--from", str(mcaps[0].parent)])
    finally:
        os.umask(old)
        mp.undo()
    assert res.exit_code == 0, res.output
    return root, mcaps, res


def test_files_get_the_umasks_mode(made) -> None:
    root, _, _ = made
    # two episodes or more: lerobot concatenates each camera's videos through tempfile (0600)
    modes = {str(p.relative_to(root)): stat.S_IMODE(p.stat().st_mode) for p in root.rglob("*") if p.is_file()}
    videos = [p for p in modes if p.startswith("videos/") and p.endswith(".mp4")]
    assert len(videos) == 3, modes  # one file per camera
    assert {p: m for p, m in modes.items() if m != 0o664} == {}


def test_provenance_in_meta(made) -> None:
    root, mcaps, _ = made
    doc = json.loads((root / "meta" / "mcapprog.json").read_text())
    assert doc["mcapprog_version"] == __version__ and doc["repo_id"] == "local/my_set"
    assert doc["task"] == "cabinet" and doc["progress_topic"] == "/progress"
    assert [e["mcap"] for e in doc["episodes"]] == [str(p.resolve()) for p in mcaps]  # name order
    for k, (e, p) in enumerate(zip(doc["episodes"], mcaps)):
        with EpisodeReader(p) as r:
            info = r.info
        assert e["episode_index"] == k and e["frames"] == 100
        assert (e["source_path"], e["source_episode"], e["image_digest"]) == (
            info.source_path,
            info.source_episode,
            info.image_digest,
        )


def test_summary_says_how_to_load_it_and_it_loads(made) -> None:
    root, _, res = made
    hint = f"load it with LeRobotDataset('local/my_set', root='{root.resolve()}')"
    assert hint in res.stdout, res.stdout
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/my_set", root=root.resolve(), video_backend="pyav")
    assert ds.num_episodes == 2 and len(ds) == 200


def test_a_bar_per_episode(made) -> None:
    _, _, res = made
    assert "export lerobot: episodes" in res.stderr and "2/2" in res.stderr, res.stderr


def test_from_takes_files(made, tmp_path) -> None:
    _, mcaps, _ = made
    root = tmp_path / "from_files"
    res = runner.invoke(  # two files, given in reverse order: episodes in name order all the same
        app, ["export", "lerobot", str(root), "--create", "--from", str(mcaps[1]), "--from", str(mcaps[0])]
    )
    assert res.exit_code == 0, res.output
    assert "2 episodes, 200 frames" in res.stdout
    doc = json.loads((root / "meta" / "mcapprog.json").read_text())
    assert [e["mcap"] for e in doc["episodes"]] == [str(p.resolve()) for p in mcaps]
