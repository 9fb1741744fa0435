"""info.json's `data_path` / `video_path` are checked before they are formatted (issue 25): a
field padded to 1.5e9 characters, an unknown field, a path out of the dataset or an absolute one
is one line naming info.json in `convert` and `export lerobot`, within bounded memory (the
commands run under RLIMIT_AS in one driver process: before, convert aborted with bad_alloc)."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, assert_one_line_error, files_under

AS_LIMIT = 3 << 30

DRIVER = r"""
import contextlib, io, json, sys, traceback
from mcaptools.cli import main
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                main(argv)
                code = 0
            except SystemExit as e:
                code = e.code
    except BaseException:
        code, err = -1, io.StringIO(traceback.format_exc())
    print(json.dumps({"code": code, "stderr": err.getvalue()}), flush=True)
"""

BAD = {
    "data_path": [
        ("data/chunk-{chunk_index:03d}/file-{file_index:01500000000d}.parquet", "width"),
        ("data/{episode_index}.parquet", "{episode_index}"),
        ("/etc/{chunk_index}{file_index}.parquet", "not a path inside"),
        ("data/chunk-{chunk_index!r}/file-{file_index}.parquet", "width"),
        ("data/{chunk_index", "not a path template"),
    ],
    "video_path": [
        ("../../{video_key}/{chunk_index}-{file_index}.mp4", "not a path inside"),
        ("videos/{video_key:>1500000000}/{chunk_index}/{file_index}.mp4", "width"),
    ],
}
CASES = [(key, t, needle) for key, rows in BAD.items() for t, needle in rows]


def limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


@pytest.fixture
def forged(sample_lerobot, tmp_path: Path) -> list[Path]:
    roots = []
    for i, (key, template, _) in enumerate(CASES):
        root = tmp_path / f"ds{i}" / "aloha_mobile_cabinet"
        shutil.copytree(sample_lerobot.root, root)
        info = json.loads((root / "meta" / "info.json").read_text())
        info[key] = template
        (root / "meta" / "info.json").write_text(json.dumps(info))
        roots.append(root)
    return roots


def test_bad_path_templates_are_one_line(forged: list[Path], tmp_path: Path) -> None:
    empty = tmp_path / "no-mcaps"
    empty.mkdir()
    runs = []
    for i, root in enumerate(forged):
        runs += [
            ["convert", str(root), "--out", str(tmp_path / f"out{i}")],
            ["export", "lerobot", str(root), "--from", str(empty)],
        ]
    before = {root: files_under(root) for root in forged}
    res = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(runs)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        preexec_fn=limit_memory,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    results = [json.loads(line) for line in res.stdout.splitlines()]
    assert len(results) == len(runs), res.stderr[-3000:]
    for k, r in enumerate(results):
        key, template, needle = CASES[k // 2]
        assert r["code"] == 1, (runs[k], template, r)
        assert_one_line_error(r["stderr"], "info.json", key, needle)
    for i, root in enumerate(forged):
        assert files_under(root) == before[root]
        assert not files_under(tmp_path / f"out{i}") if (tmp_path / f"out{i}").exists() else True
