"""`convert --shard K/N` (a job array with no coordination) and `convert --plan`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import REPO, assert_one_line_error, files_under, run_app


def test_shards_in_parallel_write_exactly_what_one_run_writes(
    sample_hdf5, converted_hdf5: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    jobs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "mcaptools.cli",
                "convert",
                str(sample_hdf5.root),
                "--out",
                str(out),
                "--shard",
                f"{k}/2",
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    results = [j.communicate(timeout=300) for j in jobs]
    assert [j.returncode for j in jobs] == [0, 0], results
    assert "2 converted" in results[0][0] and "1 converted" in results[1][0]  # episodes 0, 2 | 1: index mod 2
    one = converted_hdf5.parent  # the fixture's single run of the same source
    assert files_under(out) == files_under(one)
    for name in files_under(one):
        assert (out / name).read_bytes() == (one / name).read_bytes(), name


def test_plan_and_rerun_of_a_shard_redo_only_what_is_missing(sample_hdf5, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = run_app("convert", sample_hdf5.root, "--out", out, "--shard", "0/2", "--plan")
    assert res.returncode == 0, res.stderr
    assert "2 to convert, 0 up to date" in res.stdout
    assert "episode_0.hdf5" in res.stdout and "episode_2.hdf5" in res.stdout and "episode_1.hdf5" not in res.stdout
    assert not out.exists()  # a plan writes nothing
    assert run_app("convert", sample_hdf5.root, "--out", out, "--shard", "0/2").returncode == 0
    (out / "cabinet" / "episode_2.mcap").unlink()  # a failed task of the array, half done
    res = run_app("convert", sample_hdf5.root, "--out", out, "--shard", "0/2", "--plan")
    assert "1 to convert, 1 up to date" in res.stdout
    res = run_app("convert", sample_hdf5.root, "--out", out, "--shard", "0/2")
    assert res.returncode == 0, res.stderr
    assert "1 converted, 1 skipped, 0 failed" in res.stdout
    assert sorted(p.name for p in (out / "cabinet").iterdir()) == ["episode_0.mcap", "episode_2.mcap"]


def test_more_shards_than_episodes_and_bad_specs(sample_hdf5, tmp_path: Path) -> None:
    res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "o", "--shard", "5/8")  # no episode 5
    assert res.returncode == 0, res.stderr
    assert "0 converted, 0 skipped, 0 failed" in res.stdout
    for spec in ("2/2", "1/0", "a/3", "1-3"):
        res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "o", "--shard", spec)
        assert res.returncode != 0
        assert_one_line_error(res.stderr, "bad --shard", spec)
