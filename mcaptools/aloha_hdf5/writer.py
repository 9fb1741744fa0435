"""Write episode_N.hdf5 files in the Mobile ALOHA recorder's layout (see docs/contract.md).

Layout, as `record_episodes.py` writes it:
  attrs sim=False, compress=True|False
  /observations/images/<cam>  compress: uint8 (T, P) JPEG rows (cv2 quality 50) zero-padded to
                              P = the longest JPEG over all cameras and frames, chunks (1, P);
                              raw: uint8 (T, 480, 640, 3), chunks (1, 480, 640, 3)
  /observations/qpos|qvel|effort, /action  float32 (T, 14); /base_action float32 (T, 2)
  /compress_len               float32 (3, T), rows in camera order (compress only)
Numeric datasets are made with `create_dataset(name, shape)` (default float32, contiguous).
Frames are passed to cv2 unchanged (the recorder's frames are RGB, so the JPEGs decode to RGB).

`Hdf5Layout` gives the other producers' layouts (see docs/sources.md): act-plus-plus
`truncate_data.py` (contiguous, compress_len of the uncut recording), `compress_data.py`
(alphabetical compress_len rows, per-camera padding, contiguous), stationary ALOHA (no base,
cam_low), early recordings (no effort; `/base_vel`), float64 arrays, no attributes.

The file is written to a temp name beside the target and renamed on success. Frames stream in:
with compression only the JPEG bytes are kept until `close()` (P is known only then); raw frames
go to disk as they arrive.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import cv2
import h5py
import numpy as np

from mcaptools import contract
from mcaptools.aloha_hdf5.layout import RECORDER, Hdf5Layout
from mcaptools.atomic import fsync_dir, temp_path_for
from mcaptools.errors import ConvertError

JPEG_QUALITY = 50
ROW_BLOCK = 64  # padded rows written per h5py call
IMAGE_SHAPE = (480, 640, 3)
_F32 = "float32"


def encode_jpeg(frame: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """cv2.imencode('.jpg', frame, quality) exactly as the recorder calls it (no colour swap)."""
    ok, buf = cv2.imencode(".jpg", frame, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    if not ok:
        raise ValueError("cv2.imencode failed")
    return buf.tobytes()


class AlohaHdf5Writer:
    """Streams one episode into a recorder-layout HDF5 file.

    Call `add_frame` once per frame (all cameras), `set_signals` once, then `close`.
    As a context manager it closes on a normal exit; on an exception it removes the temp file
    and leaves the target untouched.
    """

    def __init__(
        self,
        path: str | Path,
        frames: int,
        *,
        compress: bool = True,
        cameras: Sequence[str] = contract.CAMERAS,
        jpeg_quality: int = JPEG_QUALITY,
        sim: bool = False,
        layout: Hdf5Layout = RECORDER,
    ) -> None:
        self.path = Path(path)
        self.frames = int(frames)
        self.compress = compress
        self.cameras = tuple(cameras)
        self.jpeg_quality = jpeg_quality
        self.sim = sim
        self.layout = layout
        self._count = 0
        self._jpegs: dict[str, list[bytes]] = {c: [] for c in self.cameras}
        self._signals: dict[str, np.ndarray] | None = None
        self._closed = False
        self._tmp = temp_path_for(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = h5py.File(self._tmp, "w")
        except OSError as e:
            raise ConvertError(self.path, f"cannot create the file: {e}") from e
        if layout.attrs:
            self._f.attrs["sim"] = sim
            self._f.attrs["compress"] = compress
        obs = self._f.create_group("observations")
        self._images = obs.create_group("images")
        if not compress:
            chunks = (1, *IMAGE_SHAPE) if layout.chunked else None
            for cam in self.cameras:
                self._images.create_dataset(cam, (self.frames, *IMAGE_SHAPE), dtype="uint8", chunks=chunks)

    def add_frame(self, images: Mapping[str, np.ndarray]) -> None:
        """One frame per camera: (480, 640, 3) uint8 arrays, RGB as the recorder receives them."""
        if self._count >= self.frames:
            raise ValueError(f"more than {self.frames} frames")
        for cam in self.cameras:
            frame = images[cam]
            if frame.shape != IMAGE_SHAPE or frame.dtype != np.uint8:
                raise ValueError(f"{cam}: expected uint8 {IMAGE_SHAPE}, got {frame.dtype}{frame.shape}")
            if self.compress:
                self._jpegs[cam].append(encode_jpeg(frame, self.jpeg_quality))
            else:
                self._images[cam][self._count] = frame
        self._count += 1

    def add_jpeg(self, jpegs: Mapping[str, bytes]) -> None:
        """One frame of already encoded JPEGs (compress mode only)."""
        if not self.compress:
            raise ValueError("add_jpeg needs compress=True")
        if self._count >= self.frames:
            raise ValueError(f"more than {self.frames} frames")
        for cam in self.cameras:
            self._jpegs[cam].append(bytes(jpegs[cam]))
        self._count += 1

    def set_signals(
        self,
        qpos: np.ndarray,
        qvel: np.ndarray,
        effort: np.ndarray,
        action: np.ndarray,
        base_action: np.ndarray,
    ) -> None:
        """The (T, 14) joint arrays and the (T, 2) base velocities [linear m/s, angular rad/s]."""
        arrays = {"qpos": qpos, "qvel": qvel, "effort": effort, "action": action, "base_action": base_action}
        for name, arr in arrays.items():
            want = (self.frames, 2 if name == "base_action" else contract.N_JOINTS)
            if np.shape(arr) != want:
                raise ValueError(f"{name}: expected shape {want}, got {np.shape(arr)}")
        self._signals = arrays

    def close(self) -> Path:
        """Write the remaining datasets and move the file into place; returns its path."""
        if self._count != self.frames:
            raise ValueError(f"{self._count} frames added, {self.frames} declared")
        if self._signals is None:
            raise ValueError("set_signals was not called")
        f = self._f
        obs = f["observations"]
        lay = self.layout
        # Same order and calls as the recorder: create (T, 14), then assign. The recorder relies on
        # h5py's default dtype (float32); it is named here only because h5py now warns without it.
        joints = ("qpos", "qvel", "effort") if lay.effort else ("qpos", "qvel")
        for name in joints:
            obs.create_dataset(name, (self.frames, contract.N_JOINTS), dtype=lay.dtype)
        f.create_dataset("action", (self.frames, contract.N_JOINTS), dtype=lay.dtype)
        if lay.base is not None:
            f.create_dataset(lay.base, (self.frames, 2), dtype=lay.dtype)
        for name in joints:
            obs[name][...] = self._signals[name]
        f["action"][...] = self._signals["action"]
        if lay.base is not None:
            f[lay.base][...] = self._signals["base_action"]
        if self.compress:
            self._write_jpeg_rows()
        try:
            f.close()
            fd = os.open(self._tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(self._tmp, self.path)
            fsync_dir(self.path.parent)
        except OSError as e:
            self.abort()
            raise ConvertError(self.path, f"cannot write the file: {e}") from e
        self._closed = True
        return self.path

    def _write_jpeg_rows(self) -> None:
        lay = self.layout
        lens = np.array([[len(b) for b in self._jpegs[c]] for c in self.cameras], dtype=np.int64)
        if lay.compress_len_extra:  # the cut-off frames' lengths: here those of the first frames again
            extra = lens[:, np.arange(lay.compress_len_extra) % self.frames]
            lens = np.concatenate([lens, extra], axis=1)
        widths = {c: int(lens.max()) for c in self.cameras}
        if lay.padding == "per_camera":
            widths = {c: int(lens[i].max()) for i, c in enumerate(self.cameras)}
        for cam in self.cameras:
            padded = widths[cam]
            chunks = (1, padded) if lay.chunked else None
            ds = self._images.create_dataset(cam, (self.frames, padded), dtype="uint8", chunks=chunks)
            rows = self._jpegs[cam]
            for first in range(0, self.frames, ROW_BLOCK):
                chunk = rows[first : first + ROW_BLOCK]
                block = np.zeros((len(chunk), padded), np.uint8)
                for k, data in enumerate(chunk):
                    block[k, : len(data)] = np.frombuffer(data, np.uint8)
                ds[first : first + len(chunk)] = block
            self._jpegs[cam] = []
        if lay.row_order == "alphabetical":
            lens = lens[np.argsort(self.cameras, kind="stable")]
        self._f.create_dataset("compress_len", lens.shape, dtype=_F32)
        self._f["compress_len"][...] = lens

    def abort(self) -> None:
        """Drop the temp file; the target path is left as it was."""
        with contextlib.suppress(Exception):
            self._f.close()
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()

    def __enter__(self) -> AlohaHdf5Writer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._closed:
            self.close()
