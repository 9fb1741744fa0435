"""HDF5 sources with wrong dtypes, unmatched compress_len or JPEGs of another size: one line naming the
file and the dataset, no numpy warning, nothing written. Frames of the source's own size set
image_size."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_app

from mcaptools.aloha_hdf5.writer import AlohaHdf5Writer
from mcaptools.episode.reader import EpisodeReader
from mcaptools.sample.generate import generate

FRAMES = 100


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = generate(tmp_path_factory.mktemp("src") / "cabinet", count=1, frames=FRAMES, seed=6, workers=1)
    return s.paths[0]


def _edited(source: Path, tmp_path: Path, edit) -> Path:
    path = tmp_path / "cabinet" / "episode_0.hdf5"
    path.parent.mkdir()
    shutil.copy(source, path)
    with h5py.File(path, "r+") as f:
        edit(f)
    return path


def _replace(f: h5py.File, name: str, data: np.ndarray) -> None:
    del f[name]
    f.create_dataset(name, data=data)


def _convert_fails(path: Path, tmp_path: Path, *needles: str) -> None:
    res = run_app("convert", path, "--out", tmp_path / "out")
    assert res.returncode != 0
    assert_one_line_error(res.stderr, str(path), *needles)
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # no numpy warning either
    assert not list((tmp_path / "out").rglob("*.mcap"))


BAD_QPOS = {
    "byte strings": (np.full((FRAMES, 14), b"0.5", "S3"), "holds strings"),
    "compound": (np.zeros((FRAMES, 14), [("a", "f4"), ("b", "f4")]), "compound dtype"),
    "complex": (np.full((FRAMES, 14), 0.5 + 1j), "is complex"),
    "float64 beyond float32": (np.full((FRAMES, 14), 1e39), "beyond float32's range"),
    "bool": (np.zeros((FRAMES, 14), bool), "expected numbers"),
}


@pytest.mark.parametrize("case", list(BAD_QPOS))
def test_bad_qpos_dtype_is_one_line_naming_the_dataset(source: Path, tmp_path: Path, case: str) -> None:
    data, cause = BAD_QPOS[case]
    path = _edited(source, tmp_path, lambda f: _replace(f, "/observations/qpos", data))
    _convert_fails(path, tmp_path, "/observations/qpos", cause)


def test_string_compress_len_is_one_line(source: Path, tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        _replace(f, "/compress_len", f["/compress_len"][()].astype(int).astype("S8"))

    _convert_fails(_edited(source, tmp_path, edit), tmp_path, "/compress_len", "holds strings")


def test_fractional_compress_len_is_one_line(source: Path, tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        f["/compress_len"][1, 3] += 0.5

    _convert_fails(_edited(source, tmp_path, edit), tmp_path, "/compress_len", "not a whole byte count")


def test_compress_len_shorter_than_the_episode_is_refused(source: Path, tmp_path: Path) -> None:
    path = _edited(source, tmp_path, lambda f: _replace(f, "/compress_len", f["/compress_len"][:, :-1]))
    _convert_fails(path, tmp_path, "/compress_len has shape (3, 99), expected (3, 100)")


def test_compress_len_that_ends_no_jpeg_is_refused(source: Path, tmp_path: Path) -> None:
    path = _edited(source, tmp_path, lambda f: _replace(f, "/compress_len", f["/compress_len"][()] - 1))
    _convert_fails(path, tmp_path, "/compress_len rows do not end the JPEG rows", "in any order")


def test_compress_len_fitting_two_camera_orders_is_ambiguous(source: Path, tmp_path: Path) -> None:
    """Both wrist rows carry an end marker at the other's length too: two orders fit, no guess."""

    def edit(f: h5py.File) -> None:
        lens = f["/compress_len"][()].astype(int)
        left = f["/observations/images/cam_left_wrist"][()]
        right = f["/observations/images/cam_right_wrist"][()]
        for k in range(FRAMES):
            left[k, lens[2, k] - 2 : lens[2, k]] = (0xFF, 0xD9)
            right[k, lens[1, k] - 2 : lens[1, k]] = (0xFF, 0xD9)
        f["/observations/images/cam_left_wrist"][...] = left
        f["/observations/images/cam_right_wrist"][...] = right

    _convert_fails(_edited(source, tmp_path, edit), tmp_path, "/compress_len", "ambiguous")


def _small(jpeg: bytes) -> bytes:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.imencode(".jpg", cv2.resize(img, (320, 240)), [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes()


def _rewrite(source: Path, path: Path, frame_map) -> None:
    """The source's episode written again by the recorder-layout writer, JPEGs passed through frame_map."""
    with h5py.File(source, "r") as f:
        lens = f["/compress_len"][()].astype(int)
        cams = ("cam_high", "cam_left_wrist", "cam_right_wrist")
        rows = {c: f[f"/observations/images/{c}"][()] for c in cams}
        sig = [
            f[n][()]
            for n in ("/observations/qpos", "/observations/qvel", "/observations/effort", "/action", "/base_action")
        ]
    with AlohaHdf5Writer(path, FRAMES) as w:
        for k in range(FRAMES):
            w.add_jpeg({c: frame_map(c, k, rows[c][k, : lens[i, k]].tobytes()) for i, c in enumerate(cams)})
        w.set_signals(*sig)


def test_a_frame_of_another_size_is_refused(source: Path, tmp_path: Path) -> None:
    path = tmp_path / "cabinet" / "episode_0.hdf5"
    _rewrite(source, path, lambda c, k, b: _small(b) if (c, k) == ("cam_left_wrist", 70) else b)
    _convert_fails(path, tmp_path, "cam_left_wrist frame 70 is 320×240, the episode's frames are 640×480")


def test_frames_of_one_other_size_set_image_size(source: Path, tmp_path: Path) -> None:
    path = tmp_path / "cabinet" / "episode_0.hdf5"
    _rewrite(source, path, lambda c, k, b: _small(b))
    res = run_app("convert", path, "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    r = EpisodeReader(tmp_path / "out" / "cabinet" / "episode_0.mcap")
    assert r.info.image_size == (240, 320)
    assert cv2.imdecode(np.frombuffer(r.jpeg("cam_high", 5), np.uint8), cv2.IMREAD_COLOR).shape == (240, 320, 3)
