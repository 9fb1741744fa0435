"""Write a LeRobot v3.0 dataset shaped like the hub's `lerobot/aloha_mobile_*` copies.

Everything goes through lerobot's own writer (`LeRobotDataset.create` / `add_frame` /
`save_episode` / `finalize`), so the files are what lerobot itself produces: parquet data, meta/
and AV1 mp4 videos. Features as on the hub: `observation.state`, `observation.effort`, `action`
(14 float32 each, names = JOINT_NAMES) and three camera videos; no joint velocity and no base
velocity (the hub copies have neither). `LeRobotLayout` gives the other layouts seen in the
wild: no effort, right arm first, names as `{"motors": […]}` or `[[…]]`, image features; and,
for datasets made from the recordings (`mcapprog export lerobot --create`), the recorded joint
velocity as `observation.velocity` (names as the state's) and the base velocity as
`observation.base_velocity` (2 float32, names `linear`, `angular`: m/s, rad/s), which the reader
reads back.

`LeRobotDataset.create` refuses an existing root, so the dataset is built in a temp folder
beside the target and renamed into place by `finalize` (the target may be absent or an empty
folder).

Streaming encoding (frames go straight to per-camera PyAV encoder threads) is used when the
installed lerobot has it. Its queues drop frames when full; `add_frame` waits for room instead,
so no frame is ever dropped (checked again before each episode is saved).
"""

from __future__ import annotations

import contextlib
import inspect
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcaptools import contract
from mcaptools.atomic import TMP_PREFIX, fsync_dir, honour_umask, remove_stale_temp_dirs
from mcaptools.errors import ConvertError

IMAGE_SHAPE = (480, 640, 3)
VELOCITY_KEY = "observation.velocity"
BASE_KEY = "observation.base_velocity"
BASE_NAMES: tuple[str, ...] = contract.BASE_FIELDS  # linear m/s, angular rad/s


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


@dataclass(frozen=True)
class LeRobotLayout:
    """How a dataset lays ALOHA data out; the defaults are the hub's `lerobot/aloha_mobile_*`."""

    effort: bool = True  # an observation.effort feature
    joint_order: tuple[str, ...] = contract.JOINT_NAMES  # order of the 14 values (right arm first in some)
    names_style: str = "list"  # joint names as a list | "motors" ({"motors": [...]}) | "nested" ([[...]])
    video: bool = True  # cameras as video features | image features (images in the parquet)
    image_shape: tuple[int, int, int] = IMAGE_SHAPE
    velocity: bool = False  # an observation.velocity feature (recorded joint velocity)
    base: bool = False  # an observation.base_velocity feature (linear, angular)


HUB = LeRobotLayout()


def aloha_mobile_features(
    cameras: tuple[str, ...] = contract.CAMERAS, layout: LeRobotLayout = HUB
) -> dict[str, dict[str, Any]]:
    """The feature spec of the hub's `lerobot/aloha_mobile_*` datasets (or another layout)."""
    order = list(layout.joint_order)
    names: Any = {"list": order, "motors": {"motors": order}, "nested": [order]}[layout.names_style]
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (contract.N_JOINTS,), "names": names},
        "action": {"dtype": "float32", "shape": (contract.N_JOINTS,), "names": names},
    }
    if layout.velocity:
        features[VELOCITY_KEY] = {"dtype": "float32", "shape": (contract.N_JOINTS,), "names": names}
    if layout.effort:
        features["observation.effort"] = {"dtype": "float32", "shape": (contract.N_JOINTS,), "names": names}
    if layout.base:
        features[BASE_KEY] = {"dtype": "float32", "shape": (len(BASE_NAMES),), "names": list(BASE_NAMES)}
    for cam in cameras:
        features[image_key(cam)] = {
            "dtype": "video" if layout.video else "image",
            "shape": layout.image_shape,
            "names": ["height", "width", "channel"],
        }
    return features


def _release_freed_memory() -> None:
    """Hand freed heap back to the OS (glibc's malloc_trim; nothing elsewhere). Each episode's
    encoder threads leave their buffers in fresh malloc arenas: without this the process grew
    ~140 MB per 100-frame, 3-camera episode; with it, it stays flat (~850 MB)."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None).malloc_trim(0)


class LeRobotWriter:
    """Builds one dataset, episode by episode: `add_frame`…, `save_episode`, …, `finalize`."""

    def __init__(
        self,
        root: str | Path,
        repo_id: str,
        *,
        fps: int = contract.FPS,
        robot_type: str = "aloha",
        cameras: tuple[str, ...] = contract.CAMERAS,
        streaming: bool = True,
        layout: LeRobotLayout = HUB,
    ) -> None:
        self.root = Path(root)
        self.repo_id = repo_id
        self.cameras = cameras
        self.layout = layout
        self._order = np.array([contract.JOINT_NAMES.index(j) for j in layout.joint_order])
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise ConvertError(
                self.root, "already exists and is not empty; LeRobot datasets are written to a new folder"
            )
        # SVT-AV1 prints its whole configuration per encoder at info level, and on a failed write
        # (a full disk) "Svt[error]: deinit called without sending EOS!": fatal messages only (0);
        # a failed encode reaches us as PyAV's exception, which the caller reports in one line.
        os.environ.setdefault("SVT_LOG", "0")
        # Imported here: lerobot pulls in torch and datasets (seconds), needed only by this writer.
        from datasets.utils import logging as ds_logging
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.root.with_name(f"{TMP_PREFIX}{os.getpid()}-{self.root.name}")
        remove_stale_temp_dirs(self.root.parent, self.root.name)  # a killed run's, and this pid's
        if self._tmp.is_symlink() or self._tmp.is_file():  # this pid's name, but not a folder it made
            self._tmp.unlink()
        # datasets draws a "Map" progress bar per saved episode; off while we write.
        self._bars_were_on = ds_logging.is_progress_bar_enabled()
        ds_logging.disable_progress_bar()
        kwargs: dict[str, Any] = {}
        self.streaming = (
            layout.video and streaming and "streaming_encoding" in inspect.signature(LeRobotDataset.create).parameters
        )
        if self.streaming:
            kwargs.update(streaming_encoding=True, encoder_queue_maxsize=60)
        try:
            self._ds = LeRobotDataset.create(
                repo_id,
                fps=fps,
                features=aloha_mobile_features(cameras, layout),
                root=self._tmp,
                robot_type=robot_type,
                use_videos=layout.video,
                **kwargs,
            )
        except Exception as e:
            self._cleanup()
            raise ConvertError(self.root, f"lerobot could not create the dataset: {e}") from e
        self.episodes = 0

    def _queues(self) -> list[Any]:
        """The streaming encoder's per-camera frame queues (private lerobot state; [] if absent)."""
        enc = getattr(getattr(self._ds, "writer", None), "_streaming_encoder", None)
        queues = getattr(enc, "_frame_queues", None)
        return list(queues.values()) if isinstance(queues, dict) else []

    def add_frame(
        self,
        state: np.ndarray,
        effort: np.ndarray | None,
        action: np.ndarray,
        images: Mapping[str, np.ndarray],
        task: str,
        *,
        velocity: np.ndarray | None = None,
        base: np.ndarray | None = None,
    ) -> None:
        """One frame: (14,) float32 arrays in contract order and one RGB uint8 image per camera
        of the layout's image_shape; velocity (14,) and base (2,) where the layout has them."""
        for q in self._queues():
            while q.maxsize and q.qsize() >= q.maxsize - 1:
                time.sleep(0.002)
        o = self._order  # contract order → the layout's
        frame: dict[str, Any] = {
            "observation.state": np.asarray(state, np.float32)[o],
            "action": np.asarray(action, np.float32)[o],
            "task": task,
        }
        if self.layout.effort:
            frame["observation.effort"] = np.asarray(effort, np.float32)[o]
        if self.layout.velocity:
            frame[VELOCITY_KEY] = np.asarray(velocity, np.float32)[o]
        if self.layout.base:
            frame[BASE_KEY] = np.asarray(base, np.float32)
        for cam in self.cameras:
            frame[image_key(cam)] = images[cam]
        self._ds.add_frame(frame)

    def save_episode(self) -> None:
        enc = getattr(getattr(self._ds, "writer", None), "_streaming_encoder", None)
        dropped = getattr(enc, "_dropped_frames", {}) or {}
        if any(dropped.values()):
            raise ConvertError(self.root, f"the video encoder dropped frames in episode {self.episodes}: {dropped}")
        self._ds.save_episode()
        self.episodes += 1
        self._frames_in_episode = 0
        _release_freed_memory()

    def finalize(self, before_rename: Callable[[Path], None] | None = None) -> Path:
        """Flush lerobot's writers and move the dataset to `root`; returns `root`.
        `before_rename` is called with the finished temp folder, to add files that must appear
        with the dataset (an error there leaves the temp folder for `abort`)."""
        try:
            self._ds.finalize()
            if before_rename is not None:
                before_rename(self._tmp)
            honour_umask(self._tmp)  # lerobot's videos come out of tempfile at 0600
            if self.root.exists():
                self.root.rmdir()  # empty, checked in __init__
            os.replace(self._tmp, self.root)
            fsync_dir(self.root.parent)
        except OSError as e:
            raise ConvertError(self.root, f"cannot finish the dataset: {e}") from e
        finally:
            self._restore_bars()
        return self.root

    def abort(self) -> None:
        """Stop lerobot's writer and remove the temp folder; `root` is left as it was."""
        with contextlib.suppress(Exception):
            self._ds.writer.cancel_pending_videos()
        with contextlib.suppress(Exception):
            self._ds.finalize()
        self._cleanup()

    def _cleanup(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._restore_bars()

    def _restore_bars(self) -> None:
        from datasets.utils import logging as ds_logging

        if getattr(self, "_bars_were_on", False):
            ds_logging.enable_progress_bar()
