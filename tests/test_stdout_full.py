"""A verb whose stdout cannot be written (a full disk, here /dev/full) says so in one line and
exits 1, no traceback and no "Exception ignored" at exit (issue 25); a closed pipe exits 141
quietly; `layout --out FILE` writes the layout atomically, where `layout > FILE` on a full disk
leaves a truncated file the shell made."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, assert_one_line_error


def run_to_dev_full(*args: str | Path) -> subprocess.CompletedProcess[str]:
    with open("/dev/full", "w") as full:
        return subprocess.run(
            [sys.executable, "-m", "mcaptools.cli", *map(str, args)],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            cwd=REPO,
        )


@pytest.mark.parametrize("verb", [["rules", "show", "cabinet"], ["rules", "list"], ["layout"], ["inspect", "--json"]])
def test_full_stdout_is_one_line(verb: list[str], converted_hdf5: Path) -> None:
    if verb[0] == "inspect":
        verb = [*verb, str(converted_hdf5)]  # the folder: JSON of every episode, over the 4 KiB buffer
    res = run_to_dev_full(*verb)
    assert res.returncode == 1, res.stderr
    assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1, res.stderr
    assert_one_line_error(res.stderr, "<stdout>", "No space left on device")


def test_layout_out_writes_the_file(tmp_path: Path) -> None:
    from mcaptools.foxglove_layout import build_layout

    out = tmp_path / "layout.json"
    out.write_text("the user's old layout")
    res = subprocess.run(
        [sys.executable, "-m", "mcaptools.cli", "layout", "--out", str(out), "--cameras", "cam_high"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text()) == build_layout(("cam_high",), base=True)
    assert [p.name for p in tmp_path.iterdir()] == ["layout.json"]  # no temp file left


def test_closed_pipe_is_quiet() -> None:
    """`mcapprog rules show cabinet | head -0`: the reader left; no message, exit 141 (SIGPIPE's)."""
    r, w = os.pipe()
    os.close(r)
    try:
        res = subprocess.run(
            [sys.executable, "-m", "mcaptools.cli", "rules", "show", "cabinet"],
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            cwd=REPO,
        )
    finally:
        os.close(w)
    assert res.returncode == 141, res.stderr
    assert res.stderr == "", res.stderr
