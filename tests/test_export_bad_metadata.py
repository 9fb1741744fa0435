"""`export lerobot` over damaged inputs is one line naming the file (issue 25): a `/progress`
channel whose values are strings (was a ValueError traceback), and a dataset whose
meta/info.json lacks its `data_path` template (was a KeyError)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import RULES, assert_one_line_error, run_app
from forge import replaced_topic

from mcaptools import contract


def run_main(*args: str | Path) -> tuple[int, str]:
    """The app in process (conftest.run_app): exit code and stderr."""
    r = run_app(*args)
    return r.returncode, r.stderr


def one_line(code: int, stderr: str, *needles: str) -> None:
    assert code == 1, stderr
    assert len([ln for ln in stderr.splitlines() if ln.strip()]) == 1, stderr
    assert_one_line_error(stderr, *needles)


@pytest.fixture(scope="module")
def annotated(sample_lerobot, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A copy of the LeRobot sample, converted and annotated (overrides: it has no base)."""
    base = tmp_path_factory.mktemp("export-bad")
    root = base / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)  # copy2 keeps mtimes: same source fingerprint
    assert run_main("convert", root, "--out", base / "mcap")[0] == 0
    overrides = base / "lerobot.overrides.toml"
    overrides.write_text(
        'task = "cabinet"\n'
        + "".join(
            f'[[episode]]\nepisode = {e}\nstart_frame = 20\nend_frame = 70\nreason = "set from the video"\n'
            for e in (0, 1)
        )
    )
    mcaps = base / "mcap" / "cabinet"
    code, err = run_main("annotate", mcaps, "--rules", RULES / "cabinet.toml", "--overrides", overrides)
    assert code == 0, err
    return root, mcaps


def test_string_progress_values(annotated: tuple[Path, Path], tmp_path: Path) -> None:
    root, mcaps = annotated
    forged = tmp_path / "mcap"
    shutil.copytree(mcaps, forged)

    def as_strings(payloads: list[bytes]) -> list[bytes]:
        return [json.dumps({**json.loads(d), "progress": str(json.loads(d)["progress"])}).encode() for d in payloads]

    replaced_topic(mcaps / "episode_1.mcap", forged / "episode_1.mcap", contract.PROGRESS_TOPIC, as_strings)
    one_line(*run_main("export", "lerobot", root, "--from", forged), "episode_1.mcap", "numeric 'progress'")
    assert not (root / "sarm_progress.parquet").exists()


def test_info_json_without_data_path(annotated: tuple[Path, Path], tmp_path: Path) -> None:
    root, mcaps = annotated
    copy = tmp_path / root.name
    shutil.copytree(root, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    del info["data_path"]
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    one_line(*run_main("export", "lerobot", copy, "--from", mcaps), "info.json", "'data_path'")
    assert not (copy / "sarm_progress.parquet").exists()
