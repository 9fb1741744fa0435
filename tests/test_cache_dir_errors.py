"""`train --cache-dir` naming a file (or a folder below one) is one line, not a NotADirectoryError traceback."""

from __future__ import annotations

from pathlib import Path

from conftest import assert_one_line_error, run_app, tiny_train_args


def test_cache_dir_that_is_a_file_is_one_line(small: Path, tmp_path: Path) -> None:
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine\n")
    for cache in (a_file, a_file / "below"):
        r = run_app(*tiny_train_args(small, tmp_path / f"run-{cache.name}", cache, "--epochs", "1"))
        assert r.returncode == 1, r.stderr
        assert_one_line_error(r.stderr, str(cache), "feature cache folder")
    assert a_file.read_text() == "mine\n"
