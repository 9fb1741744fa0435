"""Read LeRobot v3.0 datasets (e.g. lerobot/aloha_mobile_*) one episode at a time.

Metadata comes through lerobot's own `LeRobotDatasetMetadata`; signals are read
from the episode's rows of the data parquet; each camera's frames are decoded
sequentially with PyAV from the episode's span of the shared mp4 (iterating
`LeRobotDataset` item by item decodes 5–20× slower).

The hub copies of Mobile ALOHA store no joint velocity and no base velocity:
joint velocity is derived from positions (see `derive_velocity`) and flagged;
base velocity (and effort, where a dataset has none) is reported absent. Datasets made by
`mcapprog export lerobot --create` carry both as `observation.velocity` and
`observation.base_velocity` (linear, angular), read back as recorded. Joint columns
are mapped by name; cameras are the `observation.images.*` video or image features,
and image_size comes from their shape (see docs/sources.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import string
from collections.abc import Iterator
from fractions import Fraction
from functools import cache
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from mcaptools import contract
from mcaptools.contract import Signals
from mcaptools.errors import SourceError
from mcaptools.imagesize import size_mismatch
from mcaptools.sources import DEFAULT_START_NS, check_finite

STATE_KEY = "observation.state"
EFFORT_KEY = "observation.effort"
VELOCITY_KEY = "observation.velocity"
BASE_KEY = "observation.base_velocity"  # (linear m/s, angular rad/s); see lerobot_v3/writer.py
ACTION_KEY = "action"
VIDEO_PREFIX = "observation.images."
VELOCITY_DERIVATION = "np.gradient(position, 1/fps) (central differences; one-sided at the ends)"


def derive_velocity(position: np.ndarray, fps: int) -> np.ndarray:
    """Joint velocity from positions: central differences, rad/s."""
    if len(position) < 2:
        return np.zeros_like(position)
    return np.gradient(position.astype(np.float64), 1.0 / fps, axis=0).astype(np.float32)


def _image_shape(feature: dict[str, Any]) -> tuple[int, int] | None:
    """(height, width) of an image or video feature, from its shape and names."""
    shape = list(feature.get("shape") or [])
    names = list(feature.get("names") or [])
    if len(shape) != 3:
        return None
    if names[:3] == ["channel", "height", "width"] or shape[0] == 3 and shape[2] != 3:
        shape = shape[1:] + shape[:1]
    return (int(shape[0]), int(shape[1])) if shape[2] == 3 else None


# info.json's data_path / video_path are str.format templates: formatting an unchecked one can ask
# for any width (`{file_index:01500000000d}` is a 1.5 GB string) or name a file outside the root.
# Admitted: the fields lerobot writes, widths up to 20 (`{chunk_index:03d}` is lerobot's), no
# conversions, a relative path without `..`, at most 512 characters.
TEMPLATE_FIELDS = {"data_path": ("chunk_index", "file_index"), "video_path": ("video_key", "chunk_index", "file_index")}
MAX_TEMPLATE_CHARS = 512
_INDEX_SPEC = re.compile(r"(?:0?(?:[1-9]|1[0-9]|20))?d?")


def check_path_template(info: dict[str, Any], key: str) -> str | None:
    """info[key] if mcapprog can fill it safely (None: no `video_path`, a dataset without videos);
    ValueError saying what is wrong otherwise."""
    template = info.get(key)
    if template is None and key == "video_path":
        return None
    if not isinstance(template, str):
        raise ValueError(f"{key} must be a path template string, got {type(template).__name__}")
    if len(template) > MAX_TEMPLATE_CHARS:
        raise ValueError(f"{key} is {len(template)} characters; the limit is {MAX_TEMPLATE_CHARS}")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as e:
        raise ValueError(f"{key} {template!r} is not a path template ({e})") from None
    for _, name, spec, conversion in parts:
        if name is None:
            continue
        if name not in TEMPLATE_FIELDS[key]:
            known = ", ".join("{" + f + "}" for f in TEMPLATE_FIELDS[key])
            raise ValueError(f"{key} {template!r} has the field {{{name}}}; known fields are {known}")
        if conversion or not (spec == "" if name == "video_key" else _INDEX_SPEC.fullmatch(spec or "")):
            raise ValueError(
                f"{key} {template!r}: field {{{name}}} may have a width of at most 20 (like :03d), nothing else"
            )
    fill_path_template(template, key, video_key="v", chunk_index=0, file_index=0)
    return template


def fill_path_template(template: str, key: str, **fields: Any) -> str:
    """A checked template (check_path_template) filled in: a relative path inside the root."""
    try:
        rel = template.format(**fields)
    except (ValueError, TypeError, KeyError, IndexError) as e:
        raise ValueError(f"{key} {template!r} cannot be filled in ({e})") from None
    path = PurePosixPath(rel)
    if not rel or path.is_absolute() or ".." in path.parts or "\\" in rel:
        raise ValueError(f"{key} {template!r} gives {rel[:200]!r}, which is not a path inside the dataset")
    return rel


def is_lerobot_root(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def _check_root(root: Path) -> dict[str, Any]:
    """Fail with a clear message before lerobot would try the hub for missing files."""
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise SourceError(root, "not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as e:
        raise SourceError(info_path, f"unreadable: {e}") from e
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise SourceError(
            root,
            f"LeRobot format {version}; mcapprog reads v3.0 — upgrade it with lerobot's converter "
            "(python -m lerobot.scripts.convert_dataset_v21_to_v30)",
        )
    for rel in ("meta/tasks.parquet", "meta/episodes"):
        if not (root / rel).exists():
            raise SourceError(root, f"incomplete LeRobot dataset: missing {rel}")
    for key in TEMPLATE_FIELDS:
        try:
            check_path_template(info, key)
        except ValueError as e:
            raise SourceError(info_path, str(e)) from None
    return info


@cache
def open_metadata(root: str) -> Any:
    """lerobot's metadata object for a local root (offline; cached per process)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    _check_root(Path(root))
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    repo_id = f"local/{Path(root).name}"
    try:
        return LeRobotDatasetMetadata(repo_id, root=root)
    except Exception as e:  # lerobot raises many kinds; wrap them all into one line
        raise SourceError(root, f"lerobot cannot read the metadata: {type(e).__name__}: {e}") from e


def episode_indices(root: Path) -> list[int]:
    meta = open_metadata(str(root))
    return [int(i) for i in meta.episodes["episode_index"]]


def _names(feature: dict[str, Any]) -> list[str] | None:
    """A feature's value names: a list, `{"motors": [...]}` or a nested `[[...]]` (all seen on
    the hub); None when it names none."""
    names = feature.get("names")
    if isinstance(names, dict):
        names = names.get("motors") or next(iter(names.values()), None)
    while isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    return [str(n) for n in names] if isinstance(names, list) and names else None


def joint_columns(root: Path, key: str, feature: dict[str, Any]) -> np.ndarray | None:
    """Column of each contract joint (left_waist … right_gripper) in the feature's values,
    matched by name (a right-arm-first dataset is reordered); None (the values are taken in
    contract order) when the feature names no joints."""
    names = _names(feature)
    if names is None:
        return None
    norm = [n.strip().lower().replace(" ", "_").replace("-", "_") for n in names]
    missing = [j for j in contract.JOINT_NAMES if j not in norm]
    if len(norm) != contract.N_JOINTS or missing or len(set(norm)) != len(norm):
        why = f"lacks {missing[0]}" if missing else f"has {len(norm)} names"
        raise SourceError(
            root,
            f"{key} names {', '.join(names[:3])}… do not map onto the 14 ALOHA joints ({why}); expected "
            f"names {contract.JOINT_NAMES[0]} … {contract.JOINT_NAMES[-1]} in any order",
        )
    return np.array([norm.index(j) for j in contract.JOINT_NAMES])


class LeRobotEpisode:
    """One episode of a LeRobot v3.0 dataset."""

    source_format = "lerobot"
    jpeg_passthrough = False
    # Decode the three camera videos in threads (PyAV and cv2 release the GIL). HDF5 sources
    # stay single-threaded per episode: there, parallelism comes from --workers.
    parallel_cameras = True

    def __init__(self, root: str | Path, episode_index: int) -> None:
        self.root = Path(root)
        self.path = self.root
        self.episode_index = episode_index
        meta = open_metadata(str(self.root))
        self.fps = int(meta.fps)
        if self.fps != contract.FPS:
            raise SourceError(self.root, f"dataset is {self.fps} fps; Mobile ALOHA episodes are {contract.FPS}")
        # The row of this episode index: rows and indices differ in a filtered or merged dataset
        # (lerobot's get_*_file_path take a row position).
        index = {int(e): i for i, e in enumerate(meta.episodes["episode_index"])}
        if episode_index not in index:
            raise SourceError(self.root, f"no episode {episode_index} (has {len(index)})")
        self._ep = meta.episodes[index[episode_index]]
        self.frame_count = int(self._ep["length"])
        features = meta.features
        for key in (STATE_KEY, ACTION_KEY):
            if key not in features:
                raise SourceError(self.root, f"dataset has no {key!r} feature")
        self._columns = {
            k: joint_columns(self.root, k, features[k])
            for k in (STATE_KEY, ACTION_KEY, EFFORT_KEY, VELOCITY_KEY)
            if k in features
        }
        self._image_keys = {k[len(VIDEO_PREFIX) :]: k for k in meta.image_keys if k.startswith(VIDEO_PREFIX)}
        video_cams = [k[len(VIDEO_PREFIX) :] for k in meta.video_keys if k.startswith(VIDEO_PREFIX)]
        self.cameras = contract.ordered_cameras([c for c in [*video_cams, *self._image_keys] if "depth" not in c])
        if not self.cameras:
            raise SourceError(self.root, f"dataset has no camera ({VIDEO_PREFIX}* video or image feature)")
        shapes = {c: _image_shape(features[VIDEO_PREFIX + c]) for c in self.cameras}
        if len(set(shapes.values())) > 1 or None in shapes.values():
            listed = ", ".join(f"{c} {s}" for c, s in shapes.items())
            raise SourceError(self.root, f"cameras must share one (height, width, 3) shape; found {listed}")
        self.image_size: tuple[int, int] = shapes[self.cameras[0]]  # type: ignore[assignment]
        self._features = features
        try:  # the templates were checked by open_metadata (_check_root)
            self._data_file = self.root / fill_path_template(
                meta.data_path,
                "data_path",
                chunk_index=int(self._ep["data/chunk_index"]),
                file_index=int(self._ep["data/file_index"]),
            )
            self._videos = {}
            for c in self.cameras:
                if c in self._image_keys:
                    continue
                key = VIDEO_PREFIX + c
                self._videos[c] = self.root / fill_path_template(
                    meta.video_path,
                    "video_path",
                    video_key=key,
                    chunk_index=int(self._ep[f"videos/{key}/chunk_index"]),
                    file_index=int(self._ep[f"videos/{key}/file_index"]),
                )
        except ValueError as e:
            raise SourceError(self.root / "meta" / "info.json", str(e)) from None
        for p in [self._data_file, *self._videos.values()]:
            if not p.is_file():
                raise SourceError(self.root, f"incomplete LeRobot dataset: missing {p.relative_to(self.root)}")

    def fingerprint(self) -> str:
        h = hashlib.sha256((self.root / "meta" / "info.json").read_bytes())
        h.update(str(self.episode_index).encode())
        for p in [self._data_file, *self._videos.values()]:
            st = p.stat()
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
        return h.hexdigest()[:20]

    def default_start_ns(self) -> int:
        # No recording time is stored: a fixed epoch plus one hour per episode keeps them apart.
        return DEFAULT_START_NS + self.episode_index * 3600 * 1_000_000_000

    def signals(self) -> Signals:
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        cols = [STATE_KEY, ACTION_KEY, "episode_index", "frame_index"]
        has_effort = EFFORT_KEY in self._features
        has_velocity = VELOCITY_KEY in self._features
        cols += [EFFORT_KEY] if has_effort else []
        cols += [VELOCITY_KEY] if has_velocity else []
        has_base = BASE_KEY in self._features
        cols += [BASE_KEY] if has_base else []
        try:
            table = pq.read_table(self._data_file, columns=cols)
        except Exception as e:
            raise SourceError(self._data_file, f"unreadable parquet: {e}") from e
        table = table.filter(pc.equal(table["episode_index"], self.episode_index))
        table = table.sort_by("frame_index")
        if table.num_rows != self.frame_count:
            raise SourceError(
                self._data_file,
                f"episode {self.episode_index} has {table.num_rows} rows, metadata says {self.frame_count}",
            )

        def arr(key: str, width: int = contract.N_JOINTS) -> np.ndarray:
            a = np.asarray(table[key].to_pylist(), dtype=np.float32).reshape(self.frame_count, -1)
            if a.shape[1] != width:
                raise SourceError(self._data_file, f"{key} has {a.shape[1]} values per frame, expected {width}")
            check_finite(self._data_file, key, a)
            cols = self._columns.get(key)
            return a if cols is None else np.ascontiguousarray(a[:, cols])

        position = arr(STATE_KEY)
        derived: dict[str, str] = {}
        if has_velocity:
            velocity = arr(VELOCITY_KEY)
        else:
            velocity = derive_velocity(position, self.fps)
            derived["joint_velocity"] = VELOCITY_DERIVATION
        effort = arr(EFFORT_KEY) if has_effort else None  # absent, never zeros
        base = arr(BASE_KEY, len(contract.BASE_FIELDS)) if has_base else None
        return Signals(
            position=position, velocity=velocity, effort=effort, action=arr(ACTION_KEY), base=base, derived=derived
        )

    def iter_rgb(self, camera: str, block: int) -> Iterator[list[np.ndarray]]:
        """The episode's frames of one camera, decoded in order from its span of the mp4 (or
        from the data parquet's encoded images, for an image feature), RGB."""
        if camera in self._image_keys:
            yield from self._iter_image_feature(camera, block)
            return
        import av

        key = f"videos/{VIDEO_PREFIX}{camera}"
        t0 = float(self._ep[f"{key}/from_timestamp"])
        path = self._videos[camera]
        try:
            container = av.open(str(path))
        except Exception as e:
            raise SourceError(path, f"cannot open video: {e}") from e
        with container:
            stream = container.streams.video[0]
            declared = (stream.codec_context.height, stream.codec_context.width)
            if declared != self.image_size:  # checked before decoding allocates frames of that size
                raise SourceError(
                    path,
                    f"video declares {declared[1]}×{declared[0]}, the feature says {self.image_size[1]}×{self.image_size[0]}",
                )
            stream.thread_type = "AUTO"
            tb = stream.time_base or Fraction(1, 1)
            if t0 > 0:
                container.seek(int(t0 / tb), stream=stream, backward=True, any_frame=False)
            half = 0.5 / self.fps
            buf: list[np.ndarray] = []
            got = 0
            try:
                for frame in container.decode(stream):
                    if frame.pts is None or float(frame.pts * tb) < t0 - half:
                        continue
                    if (frame.height, frame.width) != self.image_size:
                        raise SourceError(
                            path,
                            f"frame {got} is {frame.width}×{frame.height}, the feature says {self.image_size[1]}×{self.image_size[0]}",
                        )
                    buf.append(frame.to_ndarray(format="rgb24"))
                    got += 1
                    if len(buf) == block:
                        yield buf
                        buf = []
                    if got == self.frame_count:
                        break
            except av.error.FFmpegError as e:
                raise SourceError(path, f"video decode failed at frame {got}: {e}") from e
            if buf:
                yield buf
        if got != self.frame_count:
            raise SourceError(
                path, f"video has {got} frames for episode {self.episode_index}, expected {self.frame_count}"
            )

    def _iter_image_feature(self, camera: str, block: int) -> Iterator[list[np.ndarray]]:
        import cv2
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from mcaptools.jpeg import imdecode

        key = self._image_keys[camera]
        try:
            table = pq.read_table(self._data_file, columns=[key, "episode_index", "frame_index"])
        except Exception as e:
            raise SourceError(self._data_file, f"unreadable parquet: {e}") from e
        table = table.filter(pc.equal(table["episode_index"], self.episode_index)).sort_by("frame_index")
        column = table[key].combine_chunks()
        data = column.field("bytes") if hasattr(column, "field") else column
        buf: list[np.ndarray] = []
        for k, item in enumerate(data.to_pylist()):
            why = size_mismatch(item or b"", self.image_size)  # before imdecode allocates what it declares
            if why is not None:
                raise SourceError(self._data_file, f"{key} frame {k} of episode {self.episode_index} {why}")
            img = imdecode(item) if item else None
            if img is None:
                raise SourceError(
                    self._data_file, f"{key} frame {k} of episode {self.episode_index} is not a decodable image"
                )
            if img.shape[:2] != self.image_size:
                raise SourceError(
                    self._data_file,
                    f"{key} frame {k} is {img.shape[1]}×{img.shape[0]}, the feature says {self.image_size[1]}×{self.image_size[0]}",
                )
            buf.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))  # stored as true-colour images
            if len(buf) == block:
                yield buf
                buf = []
        if buf:
            yield buf

    def iter_jpeg(self, camera: str, block: int) -> Iterator[list[bytes]]:
        raise NotImplementedError("LeRobot frames are video; use iter_rgb")

    def close(self) -> None:
        pass
