"""Which rules `--rules` names (issue 25, docs/rules.md "Naming the rules"): a bare shipped name
is always the shipped rules, even with a file of that name in the working directory (a note on
stderr says so; `./NAME` is the file); and predict refuses rules of another task, as annotate does."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest
from conftest import RULES, assert_one_line_error

from mcaptools.cli import main


def run_main(*args: str | Path) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as e:
            code = int(e.code or 0)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def chair_file_named_cabinet(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A file `cabinet` in the working directory holding the chair rules."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    (cwd / "cabinet").write_text((RULES / "chair.toml").read_text())
    return cwd / "cabinet"


def test_bare_name_is_the_shipped_rules(chair_file_named_cabinet: Path) -> None:
    code, out, err = run_main("rules", "check", "cabinet")
    assert code == 0, err
    assert out.startswith("task cabinet: cabinet.toml"), out
    assert err.startswith("note: --rules cabinet is the shipped cabinet rules") and "./cabinet" in err, err


def test_dot_slash_is_the_file(chair_file_named_cabinet: Path) -> None:
    code, out, err = run_main("rules", "check", "./cabinet")
    assert code == 0, err
    assert out.startswith("task chair: cabinet#"), out
    assert err == "", err


def test_annotate_bare_name_uses_shipped(chair_file_named_cabinet: Path, converted_copy: Path) -> None:
    code, out, err = run_main("annotate", converted_copy / "episode_0.mcap", "--rules", "cabinet", "--dry-run")
    assert code == 0, err  # the chair rules would refuse a cabinet episode
    assert "note: --rules cabinet is the shipped" in err, err


def test_predict_refuses_rules_of_another_task(tiny_run: Path, sample: list[Path]) -> None:
    code, out, err = run_main("predict", tiny_run, sample[0], "--rules", "chair", "--dry-run")
    assert code == 1, err
    assert len(err.strip().splitlines()) == 1, err
    assert_one_line_error(err, sample[0].name, "is task 'cabinet'", "chair.toml is for 'chair'")


def test_a_folder_named_like_the_task_is_no_rules(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """convert writes OUT/cabinet/: from OUT, `--rules cabinet` is the shipped rules, no note."""
    (tmp_path / "cabinet").mkdir()
    monkeypatch.chdir(tmp_path)
    code, out, err = run_main("rules", "check", "cabinet")
    assert code == 0, err
    assert out.startswith("task cabinet: cabinet.toml"), out
    assert err == "", err
