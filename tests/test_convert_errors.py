"""Bad input to `mcapprog convert`: one line naming the file and the cause, no traceback,
non-zero exit, nothing of that episode left under --out; --keep-going converts the rest."""

from __future__ import annotations

import resource
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error as _assert_one_line_error
from conftest import files_under, run_app, run_cli


@pytest.fixture
def src(sample_hdf5, tmp_path: Path) -> Path:
    d = tmp_path / "src" / "cabinet"
    shutil.copytree(sample_hdf5.root, d)
    return d


def _check_batch(src: Path, out: Path, bad: int, *needles: str) -> None:
    """Without --keep-going the batch stops; with it, the other episodes are converted."""
    res = run_app("convert", src, "--out", out)
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, f"episode_{bad}.hdf5", *needles)
    assert f"episode_{bad}.mcap" not in " ".join(files_under(out))
    assert not [p for p in out.rglob("*") if p.name.startswith(".mcapprog-tmp")]
    res = run_app("convert", src, "--out", out, "--keep-going")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, f"episode_{bad}.hdf5", *needles)
    good = {f"cabinet/episode_{k}.mcap" for k in range(3) if k != bad}
    assert files_under(out) == good
    # a re-run skips what was converted
    res = run_app("convert", src, "--out", out, "--keep-going")
    assert "skipped" in res.stdout and res.stdout.count("converted │") == 0


def test_truncated_hdf5(src: Path, tmp_path: Path) -> None:
    p = src / "episode_1.hdf5"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    _check_batch(src, tmp_path / "out", 1, "truncated")


def test_missing_camera(src: Path, tmp_path: Path) -> None:
    with h5py.File(src / "episode_0.hdf5", "a") as f:
        del f["/observations/images/cam_left_wrist"]
    _check_batch(src, tmp_path / "out", 0, "missing dataset /observations/images/cam_left_wrist")


def test_image_count_differs_from_qpos(src: Path, tmp_path: Path) -> None:
    with h5py.File(src / "episode_2.hdf5", "a") as f:
        rows = f["/observations/images/cam_high"][()]
        del f["/observations/images/cam_high"]
        f.create_dataset("/observations/images/cam_high", data=rows[:-5])
    _check_batch(src, tmp_path / "out", 2, "cam_high has 145 frames but qpos has 150")


def test_nan_and_inf_in_signals(src: Path, tmp_path: Path) -> None:
    with h5py.File(src / "episode_1.hdf5", "a") as f:
        f["/observations/qvel"][12, 3] = np.nan
    _check_batch(src, tmp_path / "out", 1, "NaN in /observations/qvel at frame 12")
    with h5py.File(src / "episode_1.hdf5", "a") as f:
        f["/observations/qvel"][12, 3] = 0.0
        f["/base_action"][40, 0] = np.inf
    res = run_app("convert", src, "--out", tmp_path / "out2", "--episodes", "1")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, "episode_1.hdf5", "inf in /base_action at frame 40")


def test_corrupt_jpeg_row(src: Path, tmp_path: Path) -> None:
    with h5py.File(src / "episode_0.hdf5", "a") as f:
        ds = f["/observations/images/cam_right_wrist"]
        row = ds[7]
        row[:] = np.random.default_rng(0).integers(0, 255, row.shape, dtype=np.uint8)
        ds[7] = row
    _check_batch(src, tmp_path / "out", 0, "cam_right_wrist frame 7 is not a JPEG")


def test_lerobot_root_with_missing_files(sample_lerobot, tmp_path: Path) -> None:
    root = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)
    video = next((root / "videos" / "observation.images.cam_left_wrist").rglob("*.mp4"))
    video.unlink()
    res = run_app("convert", root, "--out", tmp_path / "out", "--keep-going")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, str(root), "missing videos/observation.images.cam_left_wrist")
    assert files_under(tmp_path / "out") == set()
    (root / "meta" / "tasks.parquet").unlink()
    res = run_app("convert", root, "--out", tmp_path / "out")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, str(root), "missing meta/tasks.parquet")
    shutil.rmtree(root / "meta")
    res = run_app("convert", root, "--out", tmp_path / "out", "--task", "cabinet")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, "no episode_*.hdf5 files and no LeRobot meta/info.json")
    assert not (root / "meta").exists()  # lerobot was never asked to fetch from the hub


def test_output_folder_is_a_file(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.write_text("I am a file the user had")
    res = run_app("convert", src, "--out", out)
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, str(out), "not a folder")
    assert out.read_text() == "I am a file the user had"


def test_disk_full_like_write_error(src: Path, tmp_path: Path) -> None:
    """RLIMIT_FSIZE makes writes past 4 MB fail with EFBIG, as a full disk fails a write."""
    out = tmp_path / "out"
    out.mkdir()
    old = out / "cabinet"
    old.mkdir()
    (old / "notes.txt").write_text("keep me")

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (4 << 20, 4 << 20))

    res = run_cli("convert", src, "--out", out, "--keep-going", preexec_fn=limit)
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, "episode_0.mcap", "write failed")
    assert files_under(out) == {"cabinet/notes.txt"}
    assert (old / "notes.txt").read_text() == "keep me"


def test_failed_reconversion_keeps_the_old_file(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert run_app("convert", src, "--out", out, "--episodes", "0").returncode == 0
    good = (out / "cabinet" / "episode_0.mcap").read_bytes()
    with h5py.File(src / "episode_0.hdf5", "a") as f:  # source changes and is now bad
        f["/action"][3, 3] = np.nan
    res = run_app("convert", src, "--out", out, "--episodes", "0")
    assert res.returncode != 0
    assert (out / "cabinet" / "episode_0.mcap").read_bytes() == good


def test_bad_options(src: Path, tmp_path: Path) -> None:
    res = run_app("convert", src, "--out", tmp_path / "o", "--episodes", "3-1")
    assert res.returncode != 0 and "bad --episodes range" in res.stderr
    res = run_app("convert", tmp_path / "nowhere", "--out", tmp_path / "o")
    assert res.returncode != 0 and "no such file or folder" in res.stderr
    plain = tmp_path / "plain"
    plain.mkdir()
    shutil.copy(src / "episode_0.hdf5", plain / "episode_0.hdf5")
    res = run_app("convert", plain, "--out", tmp_path / "o")
    assert res.returncode != 0 and "cannot infer the task" in res.stderr


def test_older_lerobot_format_points_to_lerobots_converter(sample_lerobot, tmp_path: Path) -> None:
    import json

    root = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    res = run_app("convert", root, "--out", tmp_path / "out")
    assert res.returncode != 0
    _assert_one_line_error(res.stderr, str(root), "LeRobot format v2.1", "convert_dataset_v21_to_v30")
    assert files_under(tmp_path / "out") == set() if (tmp_path / "out").exists() else True
