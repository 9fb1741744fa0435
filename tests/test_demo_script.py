"""scripts/demo.sh replaces only an earlier demo's folder: any other existing path it is given is refused
with one line on stderr, before anything is set up or written."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[1] / "scripts" / "demo.sh"


@pytest.mark.parametrize("kind", ["folder", "file"])
def test_an_existing_path_that_is_no_demo_output_is_refused(tmp_path: Path, kind: str) -> None:
    target = tmp_path / "mine"
    if kind == "folder":
        target.mkdir()
        (target / "notes.txt").write_text("keep me")
    else:
        target.write_text("keep me")
    res = subprocess.run(["bash", str(DEMO), "mine"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 1 and len(lines) == 1 and str(target) in lines[0], res.stderr
    kept = target / "notes.txt" if kind == "folder" else target
    assert kept.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # nothing else written
    if kind == "folder":
        assert [p.name for p in target.iterdir()] == ["notes.txt"]
