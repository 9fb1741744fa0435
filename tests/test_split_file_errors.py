"""A split file that is no split is one short line (issue 25): nested 5 000 deep (json's
RecursionError), a run's split.json naming a path that is not an episode on resume (KeyError), and
a megabyte-long path in it is clipped in the error line (mcaptools.errors.clip)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from conftest import assert_one_line_error, run_app, tiny_train_args


def run_main(*args: str | Path) -> tuple[int, str]:
    """The app in process (conftest.run_app): exit code and stderr."""
    r = run_app(*args)
    return r.returncode, r.stderr


def one_line(code: int, stderr: str, *needles: str) -> str:
    assert code == 1, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert_one_line_error(stderr, *needles)
    return lines[0]


def test_nested_split_file(small: Path, tmp_path: Path) -> None:
    split = tmp_path / "split.json"
    split.write_text("[" * 5000 + "]" * 5000)
    args = tiny_train_args(small, tmp_path / "run", tmp_path / "cache", "--split-file", str(split))
    one_line(*run_main(*args), "split.json", "nested too deeply")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_resume_with_a_split_naming_no_episode(tiny_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, symlinks=True)
    split = json.loads((run / "split.json").read_text())
    split["train"].append(str(tmp_path / "episode_99.mcap"))
    (run / "split.json").write_text(json.dumps(split))
    last = (run / "last.pt").read_bytes()
    one_line(*run_main("train", "--resume", run, "--epochs", "3"), "split.json", "episode_99.mcap", "not among")
    assert (run / "last.pt").read_bytes() == last


def test_a_megabyte_path_is_clipped(small: Path, tmp_path: Path) -> None:
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["/x" + "y" * (1 << 20) + "/episode_0.mcap"]}))
    args = tiny_train_args(small, tmp_path / "run", tmp_path / "cache", "--split-file", str(split))
    line = one_line(*run_main(*args), "split.json", "chars cut", "episode_0.mcap", "not among")
    assert len(line) < 1200, len(line)
