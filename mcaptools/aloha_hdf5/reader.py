"""Read ALOHA episode_N.hdf5 recordings: every producer's layout (see docs/sources.md)."""

from __future__ import annotations

import itertools
import mmap
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import h5py
import numpy as np

from mcaptools import contract
from mcaptools.contract import Signals, episode_index_of
from mcaptools.errors import SourceError
from mcaptools.sources import (
    JpegBytes,
    check_finite,
    check_numeric_dtype,
    file_fingerprint,
    jpeg_frame_header,
    signal_array,
    start_from_mtime,
)

SIGNAL_DATASETS: dict[str, str] = {
    "position": "/observations/qpos",
    "velocity": "/observations/qvel",
    "effort": "/observations/effort",
    "action": "/action",
}
OPTIONAL_SIGNALS = ("velocity", "effort")  # early static ALOHA and ACT sim files have no effort
# Base velocity: the recorder's name, then early Mobile ALOHA's (Oct 2023); static ALOHA has none.
BASE_DATASETS = ("/base_action", "/base_vel")
IMAGES_GROUP = "/observations/images"
COMPRESS_LEN = "/compress_len"
DEPTH_MARK = "_depth"  # compress_data.py keeps depth cameras raw and out of compress_len: skipped
ORDER_CHECK_FRAMES = (8, 256)  # frames checked to match compress_len rows to cameras
_SOI = b"\xff\xd8"
_EOI = b"\xff\xd9"


def _rows_fit(rows: np.ndarray, lens: np.ndarray) -> int:
    """How many rows hold a JPEG of their length: SOI at 0, EOI at length − 2."""
    ok = (lens >= 4) & (lens <= rows.shape[1])
    k = np.flatnonzero(ok)
    r, n = rows[k], lens[k]
    j = np.arange(len(k))
    fit = (r[:, 0] == 0xFF) & (r[:, 1] == 0xD8) & (r[j, n - 2] == 0xFF) & (r[j, n - 1] == 0xD9)
    return int(fit.sum())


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

    def _numeric(self, name: str) -> h5py.Dataset:
        ds = self._dataset(name)
        check_numeric_dtype(self.path, name, ds.dtype)
        return ds

    def _validate(self) -> None:
        qpos = self._numeric(SIGNAL_DATASETS["position"])
        if qpos.ndim != 2 or qpos.shape[1] != contract.N_JOINTS:
            raise SourceError(self.path, f"/observations/qpos has shape {qpos.shape}, expected (T, 14)")
        self.frame_count = int(qpos.shape[0])
        if self.frame_count == 0:
            raise SourceError(self.path, "episode has no frames")
        self._signal_names = {
            f: name for f, name in SIGNAL_DATASETS.items() if f not in OPTIONAL_SIGNALS or name in self._f
        }
        for name in self._signal_names.values():
            ds = self._numeric(name)
            if ds.shape != (self.frame_count, contract.N_JOINTS):
                raise SourceError(self.path, f"{name} has shape {ds.shape}, expected ({self.frame_count}, 14)")
        self._base_name = next((n for n in BASE_DATASETS if n in self._f), None)
        self.has_base = self._base_name is not None
        if self._base_name is not None and self._numeric(self._base_name).shape != (self.frame_count, 2):
            raise SourceError(
                self.path,
                f"{self._base_name} has shape {self._f[self._base_name].shape}, expected ({self.frame_count}, 2)",
            )
        group = self._f.get(IMAGES_GROUP)
        if not isinstance(group, h5py.Group):
            raise SourceError(self.path, f"missing group {IMAGES_GROUP}")
        names = [k for k in group.keys() if DEPTH_MARK not in k]
        if not names:
            raise SourceError(self.path, f"no cameras under {IMAGES_GROUP}")
        # Every ALOHA recorder writes cam_high and both wrists (sim episodes none of them): a file
        # with only some of them has lost one.
        core = [c for c in contract.CAMERAS if c in names]
        if core and len(core) < len(contract.CAMERAS):
            lost = next(c for c in contract.CAMERAS if c not in names)
            raise SourceError(self.path, f"missing dataset {IMAGES_GROUP}/{lost}")
        self.cameras = contract.ordered_cameras(names)
        self._images: dict[str, h5py.Dataset] = {}
        for cam in self.cameras:
            ds = self._dataset(f"{IMAGES_GROUP}/{cam}")
            if ds.ndim < 1 or ds.shape[0] != self.frame_count:
                raise SourceError(
                    self.path,
                    f"{IMAGES_GROUP}/{cam} has {ds.shape[0] if ds.ndim else 0} frames but qpos has {self.frame_count}",
                )
            if ds.dtype != np.uint8:
                raise SourceError(self.path, f"{IMAGES_GROUP}/{cam} is {ds.dtype}, expected uint8")
            self._images[cam] = ds
        shapes = {ds.ndim for ds in self._images.values()}
        if shapes == {2}:
            self.jpeg_passthrough = True
            self.source_format = "hdf5"
            self._validate_jpeg_rows()
        elif shapes == {4}:
            self.jpeg_passthrough = False
            self.source_format = "hdf5-raw"
            sizes = {ds.shape[1:] for ds in self._images.values()}
            if len(sizes) > 1 or next(iter(sizes))[2] != 3:
                listed = ", ".join(f"{c} {ds.shape[1:]}" for c, ds in self._images.items())
                raise SourceError(self.path, f"raw camera frames must all be (H, W, 3) of one size; found {listed}")
            h, w, _ = next(iter(sizes))
            self.image_size = (int(h), int(w))
        else:
            raise SourceError(self.path, "cameras mix compressed rows and raw frames")

    def _validate_jpeg_rows(self) -> None:
        """compress_len: (cameras, T) — or (cameras, T₀ ≥ T) in truncate_data.py's files, which cut
        every dataset but copy compress_len whole: its first T columns are this episode's. Its
        rows follow the recorder's camera list or (compress_data.py) the alphabetical one, so
        each row is matched to the camera whose first frames it fits; every row width is that
        camera's own (per-camera padding is fine)."""
        n, t = len(self.cameras), self.frame_count
        cl = self._numeric(COMPRESS_LEN)
        if cl.ndim != 2 or cl.shape[0] != n or cl.shape[1] < t:
            raise SourceError(
                self.path, f"{COMPRESS_LEN} has shape {cl.shape}, expected ({n}, {t}) for {n} cameras of {t} frames"
            )
        lens = np.asarray(cl[()])[:, :t]
        check_finite(self.path, COMPRESS_LEN, lens.T)
        if (lens != np.floor(lens)).any():
            r, k = (int(i) for i in np.argwhere(lens != np.floor(lens))[0])
            raise SourceError(self.path, f"{COMPRESS_LEN}[{r}] is {lens[r, k]} at frame {k}, not a whole byte count")
        lens = lens.astype(np.int64)
        self._lens = self._match_rows(lens)
        for cam in self.cameras:
            width, row = self._images[cam].shape[1], self._lens[cam]
            bad = np.flatnonzero((row <= 0) | (row > width))
            if bad.size:
                raise SourceError(
                    self.path, f"{COMPRESS_LEN} (camera {cam}) is {row[bad[0]]} at frame {bad[0]}, row width {width}"
                )
        self._jpeg_head: dict[str, bytes] = {}
        sizes: dict[str, tuple[int, int]] = {}
        for cam in self.cameras:
            first = self._images[cam][0, : self._lens[cam][0]].tobytes()
            head = jpeg_frame_header(first)
            if head is None:
                raise SourceError(self.path, f"{cam} frame 0: no JPEG frame header (SOF marker)")
            self._jpeg_head[cam] = first[: head[0]]
            sizes[cam] = head[1:]
        if len(set(sizes.values())) > 1:
            listed = ", ".join(f"{c} {w}×{h}" for c, (h, w) in sizes.items())
            raise SourceError(self.path, f"cameras have JPEGs of different sizes: {listed}")
        self.image_size = sizes[self.cameras[0]]

    def _match_rows(self, lens: np.ndarray) -> dict[str, np.ndarray]:
        """compress_len row of each camera: the one assignment under which the most checked
        rows are whole JPEGs, each row fitting most of its frames (a corrupt frame is reported
        later, by frame). No guess: no such assignment, or two, is an error."""
        n, cams = len(self.cameras), self.cameras
        for k in ORDER_CHECK_FRAMES:
            k = min(k, self.frame_count)
            try:
                heads = {c: self._images[c][:k] for c in cams}
            except OSError as e:
                raise SourceError(self.path, f"cannot read the first image rows (truncated or corrupt?): {e}") from e
            score = [[_rows_fit(heads[c], lens[r, :k]) for c in cams] for r in range(n)]
            # Orders that differ only between rows of equal lengths (identical cameras) are one.
            orders = {
                tuple(lens[p.index(c)].tobytes() for c in range(n)): p
                for p in itertools.permutations(range(n))
                if all(2 * score[r][p[r]] > k for r in range(n))
            }
            ranked = sorted(orders.values(), key=lambda p: -sum(score[r][p[r]] for r in range(n)))
            if not ranked:
                raise SourceError(
                    self.path,
                    f"{COMPRESS_LEN} rows do not end the JPEG rows of cameras {', '.join(cams)} in any order "
                    f"(frames 0–{k - 1}); not the lengths of these images?",
                )
            best = sum(score[r][ranked[0][r]] for r in range(n))
            if len(ranked) == 1 or sum(score[r][ranked[1][r]] for r in range(n)) < best:
                return {cams[ranked[0][r]]: lens[r] for r in range(n)}
            if k == self.frame_count:
                break
        raise SourceError(
            self.path, f"{COMPRESS_LEN} rows fit {len(ranked)} camera orders equally well; ambiguous, refusing to guess"
        )

    def fingerprint(self) -> str:
        return file_fingerprint(self.path)

    def default_start_ns(self) -> int:
        return start_from_mtime(self.path, self.frame_count)

    def signals(self) -> Signals:
        arrays: dict[str, np.ndarray | None] = dict.fromkeys(SIGNAL_DATASETS)
        for field, name in self._signal_names.items():
            arrays[field] = self._read_signal(name)
        base = self._read_signal(self._base_name) if self._base_name is not None else None
        fields = cast(dict[str, Any], arrays)
        return Signals(base=base, **fields)

    def _read_signal(self, name: str) -> np.ndarray:
        try:
            arr = self._f[name][()]
        except OSError as e:
            raise SourceError(self.path, f"cannot read {name} (truncated or corrupt?): {e}") from e
        return signal_array(self.path, name, np.asarray(arr))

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

    def _mapped_rows(
        self, camera: str, offsets: np.ndarray, lens: np.ndarray, block: int
    ) -> Iterator[tuple[int, list[JpegBytes]]]:
        """(first frame, rows) per block of frames, read at their file offsets."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            for start in range(0, self.frame_count, block):
                offs, ls = offsets[start : start + block], lens[start : start + block]
                past = np.flatnonzero(offs + ls > size)
                if past.size:
                    raise SourceError(
                        self.path, f"{camera} frame {start + past[0]}: file ends inside the row (truncated?)"
                    )
                yield start, _read_rows(fd, offs, ls)
        finally:
            os.close(fd)

    def iter_jpeg(self, camera: str, block: int) -> Iterator[list[JpegBytes]]:
        """The recorded JPEG rows cut to compress_len, checked for JPEG markers, in blocks.

        Rows stored plainly in the file come as views of a memory map of the block's
        span (no copy; the map is released with the last view), else as bytes.
        """
        ds = self._images[camera]
        lens = self._lens[camera]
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
        """Each row starts and ends as a JPEG and its frame header gives the episode's size: a
        header byte-identical to frame 0's up to its SOF dimensions (the recorder's frames) is
        one compare; any other is parsed (never decoded)."""
        head = self._jpeg_head[camera]
        n = len(head)
        for i, data in enumerate(rows):
            if data[:2] != _SOI or data[-2:] != _EOI:
                raise SourceError(self.path, f"{camera} frame {start + i} is not a JPEG (bad start/end marker)")
            if data[:n] != head:
                self._check_size(camera, start + i, data)
        return rows

    def _check_size(self, camera: str, frame: int, data: JpegBytes) -> None:
        found = jpeg_frame_header(data)
        if found is None:
            raise SourceError(self.path, f"{camera} frame {frame}: no JPEG frame header (SOF marker)")
        if found[1:] != self.image_size:
            (h, w), (eh, ew) = found[1:], self.image_size
            raise SourceError(self.path, f"{camera} frame {frame} is {w}×{h}, the episode's frames are {ew}×{eh}")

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
            yield cast(Sequence[np.ndarray], buf[:n])  # an (n, H, W, 3) array: a sequence of frames

    def close(self) -> None:
        self._f.close()
