"""Read Mobile ALOHA episode_N.hdf5 recordings (the recorder's layout; see docs/contract.md)."""

from __future__ import annotations

import mmap
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import h5py
import numpy as np

from mcaptools import contract
from mcaptools.contract import Signals, episode_index_of
from mcaptools.errors import SourceError
from mcaptools.sources import (
    JpegBytes,
    check_finite,
    file_fingerprint,
    start_from_mtime,
)

SIGNAL_DATASETS: dict[str, str] = {
    "position": "/observations/qpos",
    "velocity": "/observations/qvel",
    "effort": "/observations/effort",
    "action": "/action",
}
BASE_DATASET = "/base_action"
IMAGES_GROUP = "/observations/images"
COMPRESS_LEN = "/compress_len"
_SOI = b"\xff\xd8"
_EOI = b"\xff\xd9"


def _read_rows(fd: int, offsets: np.ndarray, lens: np.ndarray) -> list[JpegBytes]:
    """Rows at (offset, length) of fd: views of one read-only map of their span when the rows
    lie close together (the recorder's layout), else one pread each."""
    lo = int(offsets.min()) // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
    hi = int((offsets + lens).max())
    if hi - lo > 2 * int(lens.sum()) + (1 << 20):
        return [os.pread(fd, int(n), int(o)) for o, n in zip(offsets, lens)]
    view = memoryview(mmap.mmap(fd, hi - lo, flags=mmap.MAP_SHARED | mmap.MAP_POPULATE, prot=mmap.PROT_READ, offset=lo))
    return [view[o - lo : o - lo + n] for o, n in zip(offsets.tolist(), lens.tolist())]


class AlohaHdf5Episode:
    """One opened episode file. Validates the layout on open; frames are read in blocks."""

    source_format = "hdf5"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r")
        except FileNotFoundError as e:
            raise SourceError(self.path, "no such file") from e
        except OSError as e:
            raise SourceError(self.path, f"not a readable HDF5 file (truncated or corrupt?): {e}") from e
        try:
            self._validate()
        except BaseException:
            self._f.close()
            raise
        self.episode_index = episode_index_of(self.path)

    def _dataset(self, name: str) -> h5py.Dataset:
        try:
            obj = self._f[name]
        except KeyError:
            raise SourceError(self.path, f"missing dataset {name}") from None
        except (OSError, RuntimeError) as e:
            raise SourceError(self.path, f"cannot read {name} (truncated or corrupt?): {e}") from e
        if not isinstance(obj, h5py.Dataset):
            raise SourceError(self.path, f"{name} is not a dataset")
        return obj

    def _validate(self) -> None:
        qpos = self._dataset(SIGNAL_DATASETS["position"])
        if qpos.ndim != 2 or qpos.shape[1] != contract.N_JOINTS:
            raise SourceError(self.path, f"/observations/qpos has shape {qpos.shape}, expected (T, 14)")
        self.frame_count = int(qpos.shape[0])
        if self.frame_count == 0:
            raise SourceError(self.path, "episode has no frames")
        for name in [*SIGNAL_DATASETS.values()]:
            ds = self._dataset(name)
            if ds.shape != (self.frame_count, contract.N_JOINTS):
                raise SourceError(self.path, f"{name} has shape {ds.shape}, expected ({self.frame_count}, 14)")
        self.has_base = BASE_DATASET in self._f
        if self.has_base and self._dataset(BASE_DATASET).shape != (self.frame_count, 2):
            raise SourceError(self.path, f"{BASE_DATASET} has shape {self._f[BASE_DATASET].shape}, expected ({self.frame_count}, 2)")
        self.cameras = contract.CAMERAS
        self._images: dict[str, h5py.Dataset] = {}
        for cam in self.cameras:
            ds = self._dataset(f"{IMAGES_GROUP}/{cam}")
            if ds.shape[0] != self.frame_count:
                raise SourceError(
                    self.path, f"{IMAGES_GROUP}/{cam} has {ds.shape[0]} frames but qpos has {self.frame_count}"
                )
            self._images[cam] = ds
        shapes = {ds.ndim for ds in self._images.values()}
        if shapes == {2}:
            self.jpeg_passthrough = True
            self.source_format = "hdf5"
            cl = self._dataset(COMPRESS_LEN)
            if cl.shape != (len(self.cameras), self.frame_count):
                raise SourceError(self.path, f"{COMPRESS_LEN} has shape {cl.shape}, expected (3, {self.frame_count})")
            lens = np.asarray(cl[()])
            check_finite(self.path, COMPRESS_LEN, lens.T)
            self._lens = lens.astype(np.int64)
            for i, cam in enumerate(self.cameras):
                width = self._images[cam].shape[1]
                bad = np.flatnonzero((self._lens[i] <= 0) | (self._lens[i] > width))
                if bad.size:
                    raise SourceError(
                        self.path, f"{COMPRESS_LEN}[{i}] (camera {cam}) is {self._lens[i][bad[0]]} at frame {bad[0]}, row width {width}"
                    )
        elif shapes == {4}:
            self.jpeg_passthrough = False
            self.source_format = "hdf5-raw"
            for cam, ds in self._images.items():
                if ds.shape[1:] != (480, 640, 3) or ds.dtype != np.uint8:
                    raise SourceError(self.path, f"{IMAGES_GROUP}/{cam} is {ds.dtype}{ds.shape}, expected uint8 (T, 480, 640, 3)")
        else:
            raise SourceError(self.path, "cameras mix compressed rows and raw frames")

    def fingerprint(self) -> str:
        return file_fingerprint(self.path)

    def default_start_ns(self) -> int:
        return start_from_mtime(self.path, self.frame_count)

    def signals(self) -> Signals:
        arrays: dict[str, np.ndarray] = {}
        for field, name in SIGNAL_DATASETS.items():
            try:
                arr = np.asarray(self._f[name][()], dtype=np.float32)
            except OSError as e:
                raise SourceError(self.path, f"cannot read {name} (truncated or corrupt?): {e}") from e
            check_finite(self.path, name, arr)
            arrays[field] = arr
        base = None
        if self.has_base:
            base = np.asarray(self._f[BASE_DATASET][()], dtype=np.float32)
            check_finite(self.path, BASE_DATASET, base)
        return Signals(base=base, **arrays)

    def _row_offsets(self, camera: str) -> np.ndarray | None:
        """File offset of each frame's row when the dataset is stored unfiltered, contiguous
        or in one-frame chunks (the recorder's layout): rows are then read straight from the
        file (JPEG rows without their zero padding). None when h5py must do the reading."""
        ds = self._images[camera]
        if ds.dtype != np.uint8 or ds.id.get_create_plist().get_nfilters() != 0:
            return None
        row = int(np.prod(ds.shape[1:]))
        if ds.chunks is None:
            base = ds.id.get_offset()
            return None if base is None else base + row * np.arange(self.frame_count, dtype=np.int64)
        if ds.chunks != (1, *ds.shape[1:]) or not hasattr(ds.id, "chunk_iter"):
            return None
        offsets = np.full(self.frame_count, -1, np.int64)

        def visit(info: object) -> None:
            k = info.chunk_offset[0]  # type: ignore[attr-defined]
            if info.filter_mask == 0 and info.size == row and k < self.frame_count:  # type: ignore[attr-defined]
                offsets[k] = info.byte_offset  # type: ignore[attr-defined]

        ds.id.chunk_iter(visit)
        return None if (offsets < 0).any() else offsets

    def _mapped_rows(self, camera: str, offsets: np.ndarray, lens: np.ndarray, block: int) -> Iterator[tuple[int, list[JpegBytes]]]:
        """(first frame, rows) per block of frames, read at their file offsets."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            for start in range(0, self.frame_count, block):
                offs, ls = offsets[start : start + block], lens[start : start + block]
                past = np.flatnonzero(offs + ls > size)
                if past.size:
                    raise SourceError(self.path, f"{camera} frame {start + past[0]}: file ends inside the row (truncated?)")
                yield start, _read_rows(fd, offs, ls)
        finally:
            os.close(fd)

    def iter_jpeg(self, camera: str, block: int) -> Iterator[list[JpegBytes]]:
        """The recorded JPEG rows cut to compress_len, checked for JPEG markers, in blocks.

        Rows stored plainly in the file come as views of a memory map of the block's
        span (no copy; the map is released with the last view), else as bytes.
        """
        ds = self._images[camera]
        lens = self._lens[self.cameras.index(camera)]
        offsets = self._row_offsets(camera)
        if offsets is None:
            for start in range(0, self.frame_count, block):
                try:
                    rows = ds[start : start + block]
                except OSError as e:
                    raise SourceError(self.path, f"cannot read {camera} rows from {start} (truncated?): {e}") from e
                yield self._checked(camera, start, [row[: lens[start + i]].tobytes() for i, row in enumerate(rows)])
            return
        for start, rows in self._mapped_rows(camera, offsets, lens, block):
            yield self._checked(camera, start, rows)

    def _checked(self, camera: str, start: int, rows: list[JpegBytes]) -> list[JpegBytes]:
        for i, data in enumerate(rows):
            if data[:2] != _SOI or data[-2:] != _EOI:
                raise SourceError(self.path, f"{camera} frame {start + i} is not a JPEG (bad start/end marker)")
        return rows

    def iter_rgb(self, camera: str, block: int) -> Iterator[Sequence[np.ndarray]]:
        """Raw frames in blocks: views of a memory map when stored plainly (no copy), else read
        by h5py into one reused buffer. Either way a block is valid until the next is asked
        for (a fresh array per block costs a page fault per 4 KiB)."""
        ds = self._images[camera]
        offsets = self._row_offsets(camera)
        if offsets is not None:
            shape = ds.shape[1:]
            lens = np.full(self.frame_count, int(np.prod(shape)), np.int64)
            for _, rows in self._mapped_rows(camera, offsets, lens, block):
                yield [np.frombuffer(r, np.uint8).reshape(shape) for r in rows]
            return
        buf = np.empty((block, *ds.shape[1:]), ds.dtype)
        for start in range(0, self.frame_count, block):
            n = min(block, self.frame_count - start)
            try:
                ds.read_direct(buf, np.s_[start : start + n], np.s_[:n])
            except OSError as e:
                raise SourceError(self.path, f"cannot read {camera} frames from {start} (truncated?): {e}") from e
            yield buf[:n]

    def close(self) -> None:
        self._f.close()
