"""No data loss and no writes outside the target (issue 9): run directories are recognised by
their marker, colliding episode names and a source sitting where its output goes are refused,
and data-derived file names stay inside the folder the user named."""

from __future__ import annotations

import hashlib
import os
import resource
import shutil
import signal
from pathlib import Path

import pytest
from conftest import RULES, assert_one_line_error, files_under, run_app, run_cli, tiny_train_args
from forge import forged_copy


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def tiny_train(data: Path, run_dir: Path, cache: Path, *extra: str) -> list[str]:
    return tiny_train_args(data, run_dir, cache, "--epochs", "1", *extra)


# --- 1, 11, 12: run directories -----------------------------------------------------------------


def test_overwrite_refuses_a_decoy_with_a_config_json(tmp_path: Path) -> None:
    decoy = tmp_path / "decoy"
    decoy.mkdir()
    (decoy / "config.json").write_text("{}")
    (decoy / "precious.txt").write_text("x")
    res = run_app(*tiny_train(tmp_path, decoy, tmp_path / "cache", "--overwrite"))
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "not an mcapprog run directory", "refusing to overwrite")
    assert (decoy / "precious.txt").read_text() == "x"
    assert files_under(decoy) == {"config.json", "precious.txt"}


def test_overwrite_removes_only_run_files_and_a_failed_run_can_be_rerun(tmp_path: Path, small: Path) -> None:
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    # a run that fails after writing config.json and split.json (its cache folder is a file)
    (tmp_path / "notadir").write_text("")
    res = run_app(*tiny_train(small, run_dir, tmp_path / "notadir"))
    assert res.returncode == 1, res.stderr
    assert not (run_dir / "last.pt").exists()
    # the corrected re-run is not refused: a run without a checkpoint is nothing to protect
    res = run_app(*tiny_train(small, run_dir, cache))
    assert res.returncode == 0, res.stderr
    assert (run_dir / "last.pt").is_file()
    (run_dir / "notes.txt").write_text("mine")
    res = run_app(*tiny_train(small, run_dir, cache, "--overwrite"))
    assert res.returncode == 0, res.stderr
    assert (run_dir / "notes.txt").read_text() == "mine"
    assert (run_dir / "last.pt").is_file()


def test_full_disk_during_train_leaves_no_temp_file(tmp_path: Path, small: Path) -> None:
    def small_files() -> None:  # writes past 1 KiB fail with EFBIG, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))

    run_dir = tmp_path / "run"
    res = run_cli(*tiny_train(small, run_dir, tmp_path / "cache"), preexec_fn=small_files)
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "config.json", "write failed")
    assert not [n for n in files_under(run_dir) if ".mcapprog-tmp-" in n]


# --- 2, 3: convert -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "names",
    [("episode_01.hdf5", "episode_1.hdf5"), ("episode_0.hdf5", "episode_0 copy.hdf5", "episode_0 (1).hdf5")],
)
def test_colliding_episode_names_are_refused_before_writing(
    sample_hdf5, tmp_path: Path, names: tuple[str, ...]
) -> None:
    src = tmp_path / "aloha_mobile_cabinet"
    src.mkdir()
    for n in names:
        shutil.copy(sample_hdf5.root / "episode_1.hdf5", src / n)
    res = run_app("convert", src, "--out", tmp_path / "out")
    assert res.returncode == 1
    first_two = sorted(names)[:2]  # the folder's files in name order
    assert_one_line_error(res.stderr, "two sources map to this output", *first_two)
    assert not list((tmp_path / "out").rglob("*.mcap"))


def test_a_source_where_its_output_goes_is_not_replaced(sample_hdf5, tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "cabinet").mkdir(parents=True)
    fake = out / "cabinet" / "episode_0.mcap"  # really an HDF5 recording
    shutil.copy(sample_hdf5.root / "episode_0.hdf5", fake)
    before = sha(fake)
    res = run_app("convert", fake, "--out", out, "--task", "cabinet")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "output path is the source file")
    assert sha(fake) == before
    # a hard link to a source in the output's place is the source too
    src = tmp_path / "aloha_mobile_cabinet"
    src.mkdir()
    shutil.copy(sample_hdf5.root / "episode_0.hdf5", src / "episode_0.hdf5")
    out2 = tmp_path / "out2" / "cabinet"
    out2.mkdir(parents=True)
    os.link(src / "episode_0.hdf5", out2 / "episode_0.mcap")
    res = run_app("convert", src, "--out", tmp_path / "out2", "--overwrite")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "output path is the source file")
    assert sha(src / "episode_0.hdf5") == before


# --- 4: data-derived names -----------------------------------------------------------------------


@pytest.mark.parametrize("field", ["task", "source_episode"])
def test_plot_names_from_forged_metadata_stay_inside(converted_hdf5: Path, tmp_path: Path, field: str) -> None:
    eps = tmp_path / "deep" / "eps"
    eps.mkdir(parents=True)
    value = "../../../x" if field == "task" else '"/../../../x"'
    forged_copy(converted_hdf5 / "episode_0.mcap", eps / "episode_0.mcap", **{field: value})
    plots = tmp_path / "deep" / "plots"
    res = run_app("annotate", eps, "--rules", RULES / "cabinet.toml", "--plot", plots, "--dry-run")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "episode_0.mcap", f"field {field}")
    outside = [p for p in tmp_path.rglob("*.png") if plots not in p.parents]
    assert not outside, outside
