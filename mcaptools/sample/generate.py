"""Generate a synthetic Mobile ALOHA sample set in the real on-disk layouts, with its ground truth.

hdf5:    out/episode_0.hdf5 … episode_{count-1}.hdf5 in the recorder's layout (see
         mcaptools.aloha_hdf5.writer), episodes written in parallel by a process pool.
lerobot: one LeRobot v3.0 dataset at out (repo_id mcapprog/aloha_mobile_<task>), written through
         lerobot's own writer; like the hub copies it has no joint velocity and no base velocity.
Both:    out/sample_truth.json — per episode the scripted start/end frames and the traps
         (see mcaptools.sample.signals for the conditions and the traps).

Default lengths are demo-sized (`DEFAULT_FRAMES`; real recordings are 1100–8500 frames, pass
`frames=` for those). LeRobot sets default to fewer frames (`DEFAULT_FRAMES_LEROBOT`) because AV1
encoding runs at only ~30 frames (×3 cameras) per second on 2 cores.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mcaptools import __version__, contract
from mcaptools.aloha_hdf5.layout import RECORDER, Hdf5Layout
from mcaptools.atomic import atomic_write, remove_stale_temps
from mcaptools.errors import ConvertError, SourceError
from mcaptools.sample.signals import (
    CONDITION_TEXT,
    DEFAULT_FRAMES,
    MIN_FRAMES,
    EpisodePlan,
    EpisodeSignals,
    Trap,
    plan_set,
    script_episode,
)

TRUTH_FILE = "sample_truth.json"
TRUTH_VERSION = 1
FORMATS: tuple[str, ...] = ("hdf5", "lerobot")
DEFAULT_FRAMES_LEROBOT: dict[str, int] = {task: min(200, n // 2) for task, n in DEFAULT_FRAMES.items()}
LEROBOT_ABSENT: tuple[str, ...] = ("velocity", "base_velocity")
_EPISODE_FILE = re.compile(r"^episode_(\d+)\.hdf5$")


@dataclass(frozen=True)
class Variant:
    """An HDF5 layout found in the wild that `sample --variant` writes (docs/sources.md)."""

    note: str
    cameras: tuple[str, ...] = contract.CAMERAS
    layout: Hdf5Layout = RECORDER
    raw: bool | None = None  # the producer's image storage; None: --raw chooses
    sim: bool = False

    @property
    def absent(self) -> list[str]:
        """EpisodeInfo.absent of an episode of this variant."""
        lay = self.layout
        return [n for n, gone in (("joint_effort", not lay.effort), ("base_velocity", lay.base is None)) if gone]


_STATIC = contract.CAMERA_ORDER
VARIANTS: dict[str, Variant] = {
    "mobile": Variant("Mobile ALOHA record_episodes.py, today"),
    "truncated": Variant(
        "act-plus-plus truncate_data.py of a mobile recording: contiguous, compress_len of the uncut recording (3, 3T)",
        layout=Hdf5Layout(chunked=False, compress_len_extra=-2),
        raw=False,
    ),
    "static4": Variant(
        "stationary ALOHA / ALOHA 2 record_episodes.py: cam_low, no base", _STATIC, Hdf5Layout(base=None)
    ),
    "compress_data": Variant(
        "act-plus-plus compress_data.py of stationary recordings (aloha_compressed_dataset): alphabetical "
        "compress_len rows, per-camera padding, contiguous, no base",
        _STATIC,
        Hdf5Layout(row_order="alphabetical", padding="per_camera", chunked=False, base=None),
        raw=False,
    ),
    "no_effort": Variant(
        "tonyzhaozh/aloha before 2023-03-22: no effort, no base, cam_low", _STATIC, Hdf5Layout(base=None, effort=False)
    ),
    "base_vel": Variant("Mobile ALOHA, Oct 2023: base velocity as /base_vel", layout=Hdf5Layout(base="base_vel")),
    "float64": Variant("float64 arrays (some released files)", layout=Hdf5Layout(dtype="float64")),
    "no_attrs": Variant("no sim / compress attributes", layout=Hdf5Layout(attrs=False)),
    "sim": Variant(
        "ACT sim episodes: one raw 'top' camera, no effort, no base, sim=True",
        ("top",),
        Hdf5Layout(base=None, effort=False),
        raw=True,
        sim=True,
    ),
}


# LeRobot layouts (`--format lerobot --variant …`); "mobile" is the hub's.
_RIGHT_FIRST = contract.JOINT_NAMES[7:] + contract.JOINT_NAMES[:7]
LEROBOT_VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "mobile": ("the hub's lerobot/aloha_mobile_*", {}),
    "no_effort": ("no observation.effort", {"effort": False}),
    "right_first": (
        "right arm first, names nested [[...]] (community ALOHA datasets)",
        {"joint_order": _RIGHT_FIRST, "names_style": "nested"},
    ),
    "motors": ("names as {'motors': [...]}", {"names_style": "motors"}),
    "images": ("image features (no video), 240×320", {"video": False, "image_shape": (240, 320, 3)}),
}


def _float64_detail(a: np.ndarray) -> np.ndarray:
    """float64 values float32 cannot hold (≈1e-12 apart), so a round trip shows their precision."""
    return a.astype(np.float64) + 1e-12 * (1 + np.arange(a.size) % 7).reshape(a.shape)


def _views(rendered: list[np.ndarray], cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The renderer's three views under the variant's camera names: cam_low looks at the lower
    half of the scene (its own JPEG sizes), a sim's 'top' is the high view."""
    import cv2

    views = dict(zip(contract.CAMERAS, rendered))
    high = views["cam_high"]
    if "cam_low" in cameras:
        h, w = high.shape[:2]
        views["cam_low"] = np.ascontiguousarray(cv2.resize(high[h // 2 :], (w, h))[::-1])
    views["top"] = high
    return {c: views[c] for c in cameras}


def repo_id_for(task: str) -> str:
    return f"mcapprog/aloha_mobile_{task}"


def episode_filename(index: int) -> str:
    return f"episode_{index}.hdf5"


@dataclass(frozen=True)
class EpisodeTruth:
    """Ground truth of one generated episode."""

    index: int
    task: str
    frames: int
    start_frame: int  # first frame of the first held run of the start condition
    end_frame: int  # first frame of the final run of the end condition (where the task is done)
    no_end: bool  # True: the end condition never holds at the end (end_frame is where it would)
    traps: tuple[Trap, ...]
    file: str | None  # hdf5: the episode file name; lerobot: None (episode_index = index)

    @property
    def length(self) -> int:
        return self.end_frame - self.start_frame

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "task": self.task,
            "frames": self.frames,
            "start_frame": self.start_frame,
            "end_frame": self.end_frame,
            "no_end": self.no_end,
            "file": self.file,
            "traps": [t.to_json() for t in self.traps],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeTruth:
        return cls(
            index=int(data["index"]),
            task=str(data["task"]),
            frames=int(data["frames"]),
            start_frame=int(data["start_frame"]),
            end_frame=int(data["end_frame"]),
            no_end=bool(data.get("no_end", False)),
            traps=tuple(
                Trap(str(t["kind"]), int(t["first"]), int(t["last"]), str(t.get("note", "")))
                for t in data.get("traps", [])
            ),
            file=data.get("file"),
        )


@dataclass
class SampleSet:
    """What `generate` wrote: where, in which format, and each episode's ground truth."""

    root: Path
    fmt: str  # "hdf5" | "lerobot"
    task: str
    seed: int
    raw_images: bool
    episodes: list[EpisodeTruth]
    repo_id: str | None = None  # lerobot only
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def truth_path(self) -> Path:
        return self.root / TRUTH_FILE

    @property
    def paths(self) -> list[Path]:
        """The episode files (hdf5) or the dataset folder (lerobot)."""
        if self.fmt == "hdf5":
            return [self.root / str(ep.file) for ep in self.episodes]
        return [self.root]

    def to_json(self) -> dict[str, Any]:
        start, end = CONDITION_TEXT[self.task]
        return {
            "generator": f"mcapprog {__version__} sample",
            "truth_version": TRUTH_VERSION,
            "format": self.fmt,
            "raw_images": self.raw_images,
            "task": self.task,
            "task_text": contract.TASK_TEXT[self.task],
            "seed": self.seed,
            "fps": contract.FPS,
            "repo_id": self.repo_id,
            "conditions": {"start": start, "end": end},
            "absent": list(LEROBOT_ABSENT) if self.fmt == "lerobot" else [],
            "episodes": [ep.to_json() for ep in self.episodes],
            **self.extra,
        }

    def write_truth(self) -> Path:
        with atomic_write(self.truth_path) as f:
            f.write((json.dumps(self.to_json(), indent=2) + "\n").encode())
        return self.truth_path

    @classmethod
    def load(cls, root: str | Path) -> SampleSet:
        """Read `root/sample_truth.json`."""
        root = Path(root)
        path = root / TRUTH_FILE
        try:
            data = json.loads(path.read_text())
            return cls(
                root=root,
                fmt=str(data["format"]),
                task=str(data["task"]),
                seed=int(data["seed"]),
                raw_images=bool(data.get("raw_images", False)),
                episodes=[EpisodeTruth.from_json(e) for e in data["episodes"]],
                repo_id=data.get("repo_id"),
            )
        except FileNotFoundError:
            raise SourceError(path, "no such file (not a generated sample set?)") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SourceError(path, f"unreadable sample truth: {e}") from e


def _truth(sig: EpisodeSignals, file: str | None) -> EpisodeTruth:
    p = sig.plan
    return EpisodeTruth(p.index, p.task, p.frames, p.start, p.end, p.no_end, tuple(sig.traps), file)


def _write_hdf5_episode(
    plan: EpisodePlan, path: str, raw_images: bool, sensor_noise: float = 0.0, variant: str = "mobile"
) -> EpisodeTruth:
    """Script, render and write one episode (runs in a worker process)."""
    from mcaptools.aloha_hdf5.writer import AlohaHdf5Writer
    from mcaptools.sample.scenes import SceneRenderer

    v = VARIANTS[variant]
    layout = v.layout
    if layout.compress_len_extra < 0:  # a multiple of the episode's length
        layout = dataclasses.replace(layout, compress_len_extra=-layout.compress_len_extra * plan.frames)
    sig = script_episode(plan)
    renderer = SceneRenderer(plan.task, sig.scene, plan.seed, sensor_noise, plan.hard)
    arrays = [sig.qpos, sig.qvel, sig.effort, sig.action, sig.base]
    if layout.dtype == "float64":
        arrays = [_float64_detail(a) for a in arrays]
    with AlohaHdf5Writer(path, plan.frames, compress=not raw_images, cameras=v.cameras, sim=v.sim, layout=layout) as w:
        for t in range(plan.frames):
            w.add_frame(_views(renderer.render(t), v.cameras))
        w.set_signals(*arrays)
    return _truth(sig, Path(path).name)


def _check_args(task: str, fmt: str, count: int, frames: int, no_end: Sequence[int]) -> None:
    if task not in contract.TASKS:
        raise ConvertError(None, f"unknown task {task!r}; expected one of {', '.join(contract.TASKS)}")
    if fmt not in FORMATS:
        raise ConvertError(None, f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if count < 1:
        raise ConvertError(None, f"count must be at least 1, got {count}")
    if frames < MIN_FRAMES:
        raise ConvertError(None, f"frames must be at least {MIN_FRAMES}, got {frames}")
    bad = [k for k in no_end if not 0 <= k < count]
    if bad:
        raise ConvertError(None, f"no_end_episodes {bad} out of range for {count} episodes")


def _check_variant(fmt: str, variant: str, raw_images: bool) -> Variant | None:
    if fmt != "hdf5":
        if variant not in LEROBOT_VARIANTS:
            raise ConvertError(
                None, f"unknown lerobot variant {variant!r}; expected one of {', '.join(LEROBOT_VARIANTS)}"
            )
        return None
    v = VARIANTS.get(variant)
    if v is None:
        raise ConvertError(None, f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    if raw_images and v.raw is False:
        raise ConvertError(None, f"variant {variant} stores compressed images; drop --raw")
    return v


def _prepare_hdf5_dir(out: Path, count: int) -> None:
    """Create out; drop stale episode files and truth of an earlier sample run, refuse foreign ones."""
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)
    extra = [p for p in out.iterdir() if (m := _EPISODE_FILE.match(p.name)) and int(m.group(1)) >= count]
    if extra:
        if not (out / TRUTH_FILE).exists():
            names = ", ".join(sorted(p.name for p in extra)[:3])
            raise ConvertError(out, f"holds other episode files ({names}…) that this sample would not overwrite")
        for p in extra:
            p.unlink()
    # A run that fails half-way must not leave the previous run's truth beside new files.
    (out / TRUTH_FILE).unlink(missing_ok=True)


def _generate_hdf5(
    out: Path,
    plans: list[EpisodePlan],
    raw_images: bool,
    workers: int,
    progress: Callable[[int], None] | None,
    sensor_noise: float = 0.0,
    variant: str = "mobile",
) -> list[EpisodeTruth]:
    _prepare_hdf5_dir(out, len(plans))
    truths: dict[int, EpisodeTruth] = {}
    jobs = [(p, str(out / episode_filename(p.index)), raw_images, sensor_noise, variant) for p in plans]
    if workers <= 1 or len(plans) == 1:
        for job in jobs:
            truths[job[0].index] = _write_hdf5_episode(*job)
            if progress is not None:
                progress(len(truths))
    else:
        from mcaptools.workers import worker_context

        ctx = worker_context(["mcaptools.sample.generate"])
        with ProcessPoolExecutor(max_workers=min(workers, len(plans)), mp_context=ctx) as pool:
            pending: set[Future[EpisodeTruth]] = {pool.submit(_write_hdf5_episode, *job) for job in jobs}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    truth = fut.result()
                    truths[truth.index] = truth
                    if progress is not None:
                        progress(len(truths))
    return [truths[i] for i in sorted(truths)]


def _quiet_lerobot() -> list[tuple[logging.Logger, int]]:
    """Silence lerobot's torchcodec fallback warning (PyAV is used instead; expected here)."""
    saved = []
    for name in ("lerobot.utils.import_utils",):
        lg = logging.getLogger(name)
        saved.append((lg, lg.level))
        lg.setLevel(logging.ERROR)
    return saved


def _generate_lerobot(
    out: Path,
    plans: list[EpisodePlan],
    task: str,
    progress: Callable[[int], None] | None,
    sensor_noise: float = 0.0,
    variant: str = "mobile",
) -> list[EpisodeTruth]:
    import cv2

    saved = _quiet_lerobot()
    try:
        from mcaptools.lerobot_v3.writer import LeRobotLayout, LeRobotWriter
        from mcaptools.sample.scenes import SceneRenderer

        layout = LeRobotLayout(**LEROBOT_VARIANTS[variant][1])
        writer = LeRobotWriter(out, repo_id_for(task), layout=layout)
    finally:
        for lg, level in saved:
            lg.setLevel(level)
    truths: list[EpisodeTruth] = []
    text = contract.TASK_TEXT[task]
    try:
        for plan in plans:
            sig = script_episode(plan)
            renderer = SceneRenderer(plan.task, sig.scene, plan.seed, sensor_noise, plan.hard)
            for t in range(plan.frames):
                views = dict(zip(contract.CAMERAS, renderer.render(t)))
                h, w, _ = layout.image_shape
                if views["cam_high"].shape[:2] != (h, w):
                    views = {c: cv2.resize(v, (w, h), interpolation=cv2.INTER_AREA) for c, v in views.items()}
                writer.add_frame(sig.qpos[t], sig.effort[t], sig.action[t], views, text)
            writer.save_episode()
            truths.append(_truth(sig, None))
            if progress is not None:
                progress(len(truths))
        writer.finalize()
    except BaseException:
        writer.abort()
        raise
    return truths


def generate(
    out: Path,
    *,
    count: int = 6,
    task: str = "cabinet",
    fmt: str = "hdf5",
    frames: int | None = None,
    raw_images: bool = False,
    seed: int = 0,
    workers: int = 2,
    progress: Callable[[int], None] | None = None,
    no_end_episodes: Sequence[int] = (),
    sensor_noise: float = 0.0,
    variant: str = "mobile",
    hard: bool = False,
) -> SampleSet:
    """Write a sample set of `count` episodes of `task` to `out`; returns what was written.

    frames: per-episode length (default per task and format, see the module doc).
    raw_images: hdf5 only; uncompressed (T, 480, 640, 3) images, no compress_len.
    workers: processes writing hdf5 episodes in parallel (lerobot writes in-process).
    progress: called after each episode with the number of episodes written so far.
    no_end_episodes: indices whose end condition never holds at the end of the recording.
    sensor_noise: σ (levels) of per-frame camera noise; 32 gives about real Mobile ALOHA JPEG sizes
    (~60–70 KB a frame) for I/O benchmarks; 0 (default) keeps sample sets small.
    variant: hdf5 only; a producer's layout from VARIANTS (default: today's Mobile ALOHA recorder).
    hard: the learning benchmark's profile: action lengths spread 3.4× (counting frames fails as on
    real data), object cues on a per-episode random pace, per-camera auto-exposure changes.
    Deterministic given (task, count, frames, seed, no_end_episodes).
    """
    out = Path(out)
    if frames is None:
        frames = (DEFAULT_FRAMES if fmt == "hdf5" else DEFAULT_FRAMES_LEROBOT).get(task, MIN_FRAMES)
    _check_args(task, fmt, count, frames, no_end_episodes)
    if fmt == "lerobot" and raw_images:
        raise ConvertError(None, "raw_images applies to the hdf5 format only")
    v = _check_variant(fmt, variant, raw_images)
    if v is not None and v.raw is not None:
        raw_images = v.raw
    plans = plan_set(task, count, frames, seed, no_end_episodes, hard)
    extra: dict[str, Any] = {}
    if fmt == "hdf5":
        episodes = _generate_hdf5(out, plans, raw_images, workers, progress, sensor_noise, variant)
        repo_id = None
        assert v is not None
        extra = {"variant": variant, "cameras": list(v.cameras), "absent": v.absent}
    else:
        episodes = _generate_lerobot(out, plans, task, progress, sensor_noise, variant)
        repo_id = repo_id_for(task)
        absent = [*LEROBOT_ABSENT, *(["joint_effort"] if variant == "no_effort" else [])]
        extra = {"variant": variant, "absent": absent}
    sample = SampleSet(out, fmt, task, seed, raw_images, episodes, repo_id, extra)
    sample.write_truth()
    return sample
