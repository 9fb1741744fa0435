"""`convert --plan` exits non-zero when episodes are unreadable (issue 25: exit 0), still listing
every episode, and names each unreadable one on stderr as a run would; it writes nothing."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from mcaptools.cli import app


def test_plan_with_an_unreadable_episode_exits_1(sample_hdf5, tmp_path: Path) -> None:
    src = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_hdf5.root, src)
    bad = sorted(src.glob("episode_*.hdf5"))[1]
    bad.write_bytes(b"not an hdf5 file")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["convert", str(src), "--out", str(out), "--plan"])
    assert res.exit_code == 1, res.stderr
    assert "2 to convert, 0 up to date, 1 unreadable" in res.stdout
    errors = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(errors) == 1 and errors[0].startswith("error: ") and bad.name in errors[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()
