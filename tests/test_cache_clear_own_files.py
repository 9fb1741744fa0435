"""`cache clear|info` touch only what the cache wrote (issue 25): a `v1/` holding anything else,
a `v1` that is a link, or an entry name that is a link is refused in one line, nothing removed."""

from __future__ import annotations

import shutil
from pathlib import Path

from conftest import assert_one_line_error, files_under
from typer.testing import CliRunner

from mcaptools.cli import app

KEY = "0123456789abcdef0123456789abcdef01234567"


def cache(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, ["cache", *args])
    return res.exit_code, res.stdout, res.stderr


def test_a_folder_that_is_not_a_cache_is_refused_whole(tmp_path: Path) -> None:
    v1 = tmp_path / "v1"
    (v1 / "src").mkdir(parents=True)
    (v1 / "notes.txt").write_text("mine")
    (v1 / "src" / "main.py").write_text("print()")
    (v1 / f"{KEY}.json").write_text("{}")  # an entry-like name beside them is no licence
    for verb in ("clear", "info"):
        code, _, err = cache(verb, "--cache-dir", str(tmp_path))
        assert code == 1, err
        assert_one_line_error(err, "not a feature cache", "nothing touched")
    assert files_under(v1) == {"notes.txt", "src/main.py", f"{KEY}.json"}


def test_a_linked_v1_and_linked_entries_are_not_followed(tmp_path: Path) -> None:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    (tmp_path / "c1").mkdir()
    (tmp_path / "c1" / "v1").symlink_to(mine)
    (tmp_path / "c2" / "v1").mkdir(parents=True)
    (tmp_path / "c2" / "v1" / f"{KEY}.npy").symlink_to(mine / "notes.txt")
    for c in ("c1", "c2"):
        for verb in ("clear", "info"):
            code, _, err = cache(verb, "--cache-dir", str(tmp_path / c))
            assert code == 1, err
            assert_one_line_error(err, "nothing touched")
    assert (mine / "notes.txt").read_text() == "mine"
    assert (tmp_path / "c2" / "v1" / f"{KEY}.npy").is_symlink()


def test_a_real_cache_is_cleared_with_its_temps(tmp_path: Path, tiny_run: Path) -> None:
    root = tmp_path / "cache"
    shutil.copytree(tiny_run.parent / "cache", root)
    (root / "v1" / f".mcapprog-tmp-999999-{KEY}.mask.npy").write_bytes(b"x")  # a killed run's temp
    (root / "README").write_text("beside v1/, not the cache's: stays")
    code, out, err = cache("info", "--cache-dir", str(root))
    assert code == 0, err
    assert " 0 entries" not in out
    code, out, err = cache("clear", "--cache-dir", str(root))
    assert code == 0, err
    assert "0 B freed" not in out
    assert not (root / "v1").exists()
    assert files_under(root) == {"README"}
