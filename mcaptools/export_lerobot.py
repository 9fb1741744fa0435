"""Export progress to a LeRobot dataset as `sarm_progress.parquet`, the file lerobot 0.6.1's RA-BC
sample weighting reads (`lerobot.utils.sample_weighting`, `lerobot.rewards.sarm.rabc.RABCWeights`).

Columns as lerobot's own writers (`lerobot/rewards/*/compute_rabc_weights.py`) write them:
`index` (the dataset's global frame index), `episode_index`, `frame_index` (int64) and
`progress_sparse` (float32), sorted by `index`. Values are the episode MCAPs' `/progress` channel
(annotate's rule-based labels: 0 before t_S, linear, 1 after t_E, so idle stretches have zero
progress deltas and RA-BC gives them its soft weight) or, with `predicted`, `/progress/predicted`.

Each MCAP is matched to its dataset episode by the source fingerprint and episode index convert
recorded; MCAPs from another dataset, a dataset episode with no MCAP, or a frame count that
differs are refused before anything is written. The file is written atomically.

`create_dataset` makes a new LeRobot v3.0 dataset from annotated MCAPs (e.g. converted from the
recorder's HDF5 files) through lerobot's own writer, with the progress file beside it; see its
docstring for the features.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcaptools import __version__, contract
from mcaptools.atomic import atomic_write
from mcaptools.errors import ExportError, McapprogError
from mcaptools.imagesize import size_mismatch

if TYPE_CHECKING:
    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.lerobot_v3.writer import LeRobotLayout, LeRobotWriter

PROGRESS_FILE = "sarm_progress.parquet"
PROVENANCE_FILE = "meta/mcapprog.json"  # what a created dataset was made from


def episode_paths(sources: str | Path | Sequence[str | Path]) -> list[Path]:
    """The episode MCAPs of `--from`: files and folders (every *.mcap under them), each once, in
    name order per folder (episode_2 before episode_10) whatever order they were given in."""
    from mcaptools.contract import episode_index_of
    from mcaptools.inspect import episode_files

    items = [sources] if isinstance(sources, str | Path) else list(sources)
    found: dict[Path, Path] = {}
    for item in items:
        for p in episode_files(Path(item)):
            found.setdefault(p.resolve(), p)
    return sorted(found.values(), key=lambda p: (p.parent.resolve(), episode_index_of(p), p.name))


@dataclass(frozen=True)
class Exported:
    path: Path
    episodes: int
    frames: int
    topic: str


@dataclass(frozen=True)
class _DatasetEpisode:
    start: int  # global index of the episode's first frame
    length: int
    fingerprint: str


def _dataset_episodes(root: Path) -> dict[int, _DatasetEpisode]:
    """The dataset's episodes from its v3.0 metadata, read with pyarrow (importing lerobot costs
    ~5 s of CPU a process). The fingerprint is computed as `LeRobotEpisode.fingerprint` does:
    info.json, the episode index, and name/size/mtime of its data file and camera videos (in
    contract camera order); the export test fails if the two ever disagree."""
    import hashlib
    import json

    import pyarrow.parquet as pq

    from mcaptools.lerobot_v3.reader import check_path_template, fill_path_template

    try:
        info_bytes = (root / "meta" / "info.json").read_bytes()
        info = json.loads(info_bytes)
        files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise ExportError(root, "incomplete LeRobot dataset: no meta/episodes/*.parquet")
        rows = [r for f in files for r in pq.read_table(f).to_pylist()]
    except (OSError, ValueError) as e:
        raise ExportError(root, f"unreadable LeRobot metadata: {e}") from e
    templates = ("data_path", "video_path") if any("videos/" in k for r in rows for k in r) else ("data_path",)
    for key in templates:
        if not isinstance(info, dict) or not isinstance(info.get(key), str):
            raise ExportError(root / "meta" / "info.json", f"incomplete LeRobot metadata: no {key!r} template")
    out: dict[int, _DatasetEpisode] = {}
    try:
        if not isinstance(info, dict):
            raise ValueError("info.json is not a JSON object")
        data_path = check_path_template(info, "data_path") or ""
        video_path = check_path_template(info, "video_path")
    except ValueError as e:
        raise ExportError(root / "meta" / "info.json", str(e)) from None
    for row in rows:
        ep = int(row["episode_index"])
        try:
            paths = [
                fill_path_template(
                    data_path, "data_path", chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
            ]
            for cam in contract.CAMERAS:
                key = f"observation.images.{cam}"
                if f"videos/{key}/chunk_index" in row:
                    if video_path is None:
                        raise ValueError(f"episode {ep} has videos but info.json has no video_path")
                    paths.append(
                        fill_path_template(
                            video_path,
                            "video_path",
                            video_key=key,
                            chunk_index=row[f"videos/{key}/chunk_index"],
                            file_index=row[f"videos/{key}/file_index"],
                        )
                    )
        except ValueError as e:
            raise ExportError(root / "meta" / "info.json", str(e)) from None
        h = hashlib.sha256(info_bytes)
        h.update(str(ep).encode())
        for rel in paths:
            p = root / rel
            try:
                st = p.stat()
            except OSError:
                raise ExportError(root, f"incomplete LeRobot dataset: missing {rel}") from None
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
        out[ep] = _DatasetEpisode(int(row["dataset_from_index"]), int(row["length"]), h.hexdigest()[:20])
    return out


def export_progress(
    dataset_root: str | Path,
    mcap_dir: str | Path | Sequence[str | Path],
    *,
    predicted: bool = False,
    overwrite: bool = False,
) -> Exported:
    """Write DATASET_ROOT/sarm_progress.parquet from the annotated (or predicted) MCAPs under
    mcap_dir (a folder, a file, or several)."""
    import numpy as np

    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.lerobot_v3.reader import is_lerobot_root

    root = Path(dataset_root)
    if not is_lerobot_root(root):
        raise ExportError(root, "not a LeRobot dataset (no meta/info.json)")
    target = root / PROGRESS_FILE
    if target.exists() and not overwrite:
        raise ExportError(target, "exists; pass --overwrite to replace it")
    topic = contract.PREDICTED_TOPIC if predicted else contract.PROGRESS_TOPIC
    episodes = _dataset_episodes(root)
    found: dict[int, tuple[Path, np.ndarray]] = {}
    paths = episode_paths(mcap_dir)
    for path in paths:
        with EpisodeReader(path) as reader:
            info = reader.info
            ep = info.source_episode
            if info.source_format != "lerobot" or ep not in episodes:
                raise ExportError(
                    path, f"converted from another dataset ({info.source_format} {info.source_path}), not {root}"
                )
            if info.source_fingerprint != episodes[ep].fingerprint:
                raise ExportError(
                    path,
                    f"source fingerprint does not match episode {ep} of {root} (another dataset, or it changed since convert)",
                )
            if ep in found:
                raise ExportError(path, f"episode {ep} also converted as {found[ep][0]}")
            length = episodes[ep].length
            if info.frame_count != length:
                raise ExportError(path, f"has {info.frame_count} frames; episode {ep} of the dataset has {length}")
            values = reader.progress(topic)
            if values is None:
                verb = "run predict first" if predicted else "run annotate first"
                raise ExportError(path, f"no {topic} channel ({verb})")
            if len(values) != length:
                raise ExportError(path, f"{topic} has {len(values)} messages, expected {length}")
            check_labels(path, topic, values, ep)
            found[ep] = (path, values)
    missing = sorted(set(episodes) - set(found))
    if missing:
        shown = ",".join(map(str, missing[:10])) + ("…" if len(missing) > 10 else "")
        given = [mcap_dir] if isinstance(mcap_dir, str | Path) else list(mcap_dir)
        where = Path(given[0]) if len(given) == 1 else paths[0].parent
        raise ExportError(where, f"no MCAP for dataset episode(s) {shown} of {root}")
    frames = _write_progress(target, episodes, {e: v for e, (_, v) in found.items()}, topic)
    return Exported(target, len(found), frames, topic)


def check_labels(path: Path, topic: str, values: Any, episode: int | None = None) -> None:
    """Progress is a fraction: a label that is not finite or outside [0, 1] (a NaN prediction,
    a forged 7.5) is refused, naming the episode and the first such frame, before anything is written."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    bad = np.flatnonzero(~((v >= 0) & (v <= 1)))  # NaN compares false: caught too
    if len(bad):
        k = int(bad[0])
        where = f"episode {episode} " if episode is not None else ""
        raise ExportError(
            path,
            f"{topic} of {where}frame {k} is {v[k]!r}; progress labels must be finite and in [0, 1] "
            f"({len(bad)} frame(s) are not)",
        )


def _write_progress(target: Path, episodes: dict[int, _DatasetEpisode], values: dict[int, Any], topic: str) -> int:
    """Write the RA-BC progress table (every frame of `episodes`, sorted by global index)
    atomically to `target`; returns the number of rows."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    order = sorted(values, key=lambda e: episodes[e].start)
    index = np.concatenate([episodes[e].start + np.arange(episodes[e].length) for e in order]).astype(np.int64)
    table = pa.table(
        {
            "index": index,
            "episode_index": np.concatenate([np.full(episodes[e].length, e, np.int64) for e in order]),
            "frame_index": np.concatenate([np.arange(episodes[e].length, dtype=np.int64) for e in order]),
            "progress_sparse": np.concatenate([values[e] for e in order]).astype(np.float32),
        }
    )
    table = table.replace_schema_metadata({b"progress_source": f"mcapprog {__version__} {topic}".encode()})
    try:
        with atomic_write(target) as f:
            pq.write_table(table, f)
    except OSError as e:
        raise ExportError(target, f"write failed: {e.strerror or e}") from e
    return len(index)


@dataclass(frozen=True)
class Created:
    root: Path
    repo_id: str
    episodes: int
    frames: int
    topic: str
    features: tuple[str, ...]
    seconds: float


@dataclass(frozen=True)
class _Planned:
    path: Path
    info: contract.EpisodeInfo
    progress: Any  # np.ndarray (T,) float32
    velocity: bool  # recorded joint velocity (not absent, not derived)
    effort: bool
    base: bool


def _task_text(task: str) -> str:
    """The task string a dataset frame carries: the instruction of a known Mobile ALOHA task
    (as the sample datasets write it), else the task id with spaces."""
    return contract.TASK_TEXT.get(task, task.replace("_", " "))


def _plan_episodes(paths: Sequence[Path], topic: str, predicted: bool) -> list[_Planned]:
    """The episode MCAPs, checked to make one dataset: the progress channel present with a value
    per frame, one camera set and image size, one feature set."""
    from mcaptools.episode.reader import EpisodeReader

    planned: list[_Planned] = []
    first: tuple[Path, Any] | None = None
    seen: dict[str, Path] = {}
    for path in paths:
        with EpisodeReader(path) as reader:
            info = reader.info
            if info.source_fingerprint in seen:
                raise ExportError(path, f"the same source episode as {seen[info.source_fingerprint]}")
            seen[info.source_fingerprint] = path
            values = reader.progress(topic)
            if values is None:
                verb = "run predict first" if predicted else "run annotate first"
                raise ExportError(path, f"no {topic} channel ({verb})")
            if len(values) != info.frame_count:
                raise ExportError(path, f"{topic} has {len(values)} messages, expected {info.frame_count}")
            check_labels(path, topic, values)
            if first is None:
                first = (path, info)
            elif (info.cameras, info.image_size, info.fps) != (first[1].cameras, first[1].image_size, first[1].fps):
                f = first[1]
                raise ExportError(
                    path,
                    f"cameras {','.join(info.cameras)} at {info.image_size[1]}×{info.image_size[0]}, {info.fps} fps; "
                    f"{first[0].name} has {','.join(f.cameras)} at {f.image_size[1]}×{f.image_size[0]}, {f.fps} fps "
                    "(one dataset has one camera set)",
                )
            absent = set(info.absent)
            planned.append(
                _Planned(
                    path,
                    info,
                    values,
                    velocity="joint_velocity" not in absent and "joint_velocity" not in info.derived,
                    effort="joint_effort" not in absent,
                    base="base_velocity" not in absent,
                )
            )
    for name, what in (("velocity", "recorded joint velocity"), ("effort", "joint effort"), ("base", "base velocity")):
        odd = [p for p in planned if getattr(p, name) != getattr(planned[0], name)]
        if odd:
            has = getattr(planned[0], name)
            raise ExportError(
                odd[0].path,
                f"{'has no' if has else 'has'} {what}; {planned[0].path} {'has' if has else 'has none'} "
                "(one dataset has one feature set: export them separately)",
            )
    return planned


def create_dataset(
    dataset_root: str | Path,
    mcap_dir: str | Path | Sequence[str | Path],
    *,
    repo_id: str | None = None,
    predicted: bool = False,
    robot_type: str = "aloha",
    on_episode: Callable[[int, int], None] | None = None,
) -> Created:
    """`_create_dataset` with lerobot's log quiet: it logs an encoder thread's failure (a full disk:
    an "ERROR:lerobot.datasets.video_utils:Encoder thread error" line per camera) and then raises
    it, and the raise is our one line."""
    import logging

    log = logging.getLogger("lerobot")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        return _create_dataset(
            dataset_root, mcap_dir, repo_id=repo_id, predicted=predicted, robot_type=robot_type, on_episode=on_episode
        )
    finally:
        log.setLevel(level)


def _create_dataset(
    dataset_root: str | Path,
    mcap_dir: str | Path | Sequence[str | Path],
    *,
    repo_id: str | None,
    predicted: bool,
    robot_type: str,
    on_episode: Callable[[int, int], None] | None,
) -> Created:
    """Create a new LeRobot v3.0 dataset at dataset_root from the annotated MCAPs under mcap_dir
    (a folder, a file, or several), through lerobot's own writer, with `sarm_progress.parquet`
    beside it and `meta/mcapprog.json` (what it was made from: the source MCAPs, their episodes and
    recordings, the task, the progress topic, the mcapprog version). Files get the umask's mode.
    `on_episode(done, total)` after each episode written (a progress bar).

    Dataset episode k is the k-th MCAP in name order (`episode_files`). Features as lerobot's ALOHA
    datasets name them (and mcapprog's LeRobot reader maps back): `observation.state`, `action`,
    `observation.effort` (14 float32, names = contract joint names), `observation.velocity` where
    the joint velocity was recorded (not derived), `observation.base_velocity` (linear, angular)
    where the episodes have a base, and each camera as a video feature
    `observation.images.<cam>` in true RGB (lerobot encodes the videos: AV1 with libsvtav1
    through PyAV in 0.6.1). The task string is the task's instruction (`_task_text`); fps from
    the files. The dataset is built in a temp folder beside dataset_root and renamed into place
    with the progress file already in it; an existing (non-empty) dataset_root is refused.
    """
    import time

    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.lerobot_v3.writer import LeRobotLayout, aloha_mobile_features

    t0 = time.perf_counter()
    root = Path(dataset_root)
    _check_new_root(root)
    topic = contract.PREDICTED_TOPIC if predicted else contract.PROGRESS_TOPIC
    planned = _plan_episodes(episode_paths(mcap_dir), topic, predicted)
    with EpisodeReader(planned[0].path) as r:
        info0 = r.info
    h, w = info0.image_size
    layout = LeRobotLayout(
        effort=planned[0].effort, velocity=planned[0].velocity, base=planned[0].base, image_shape=(h, w, 3)
    )
    repo_id = repo_id or f"local/{root.name}"
    writer = _open_writer(root, repo_id, info0, layout, robot_type)
    frames = _write_dataset(writer, root, planned, repo_id, topic, (h, w), on_episode)
    features = tuple(aloha_mobile_features(info0.cameras, layout))
    return Created(root, repo_id, len(planned), frames, topic, features, time.perf_counter() - t0)


def _check_new_root(root: Path) -> None:
    """--create writes a new dataset: an existing non-empty root is refused."""
    from mcaptools.atomic import check_output_dir

    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise ExportError(root, "exists; --create writes a new dataset (remove it or name a new folder)")
    check_output_dir(root, "dataset", ExportError)


def _open_writer(
    root: Path, repo_id: str, info0: contract.EpisodeInfo, layout: LeRobotLayout, robot_type: str
) -> LeRobotWriter:
    """lerobot's dataset writer for the first episode's fps and cameras, its import warning quiet."""
    import logging

    from mcaptools.lerobot_v3.writer import LeRobotWriter

    quiet = logging.getLogger("lerobot.utils.import_utils")  # torchcodec's fallback warning: PyAV is used
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        return LeRobotWriter(
            root,
            repo_id,
            fps=info0.fps,
            robot_type=robot_type,
            cameras=info0.cameras,
            layout=layout,
        )
    except McapprogError as e:
        raise ExportError(e.path or root, e.cause) from e
    finally:
        quiet.setLevel(level)


def _write_dataset(
    writer: LeRobotWriter,
    root: Path,
    planned: Sequence[_Planned],
    repo_id: str,
    topic: str,
    size: tuple[int, int],
    on_episode: Callable[[int, int], None] | None,
) -> int:
    """Every planned episode (images of `size`, h × w) through the writer, then the progress and
    provenance files into the finished dataset before its rename; the frames written. Any failure
    aborts the writer (its temp folder goes) and comes out as one ExportError line."""
    import av

    # lerobot hands libav back its default logger, which prints an info line per mp4 it finishes
    av.logging.set_libav_level(av.logging.ERROR)
    frames = 0
    if on_episode is not None:
        on_episode(0, len(planned))
    try:
        for p in planned:
            frames += _write_episode(writer, p, size)
            if on_episode is not None:
                on_episode(writer.episodes, len(planned))
        writer.finalize(before_rename=lambda tmp: _add_progress(tmp, root, planned, repo_id, topic))
    except BaseException as e:
        writer.abort()
        if isinstance(e, McapprogError) and not isinstance(e, ExportError):
            raise ExportError(e.path or root, e.cause) from e
        if isinstance(e, (ValueError, RuntimeError, OSError)):  # lerobot's own checks and encoder failures
            raise ExportError(root, f"lerobot could not write the dataset: {type(e).__name__}: {e}") from e
        raise
    finally:
        av.logging.set_libav_level(av.logging.INFO)  # libav's default
    return frames


def _write_episode(writer: LeRobotWriter, p: _Planned, size: tuple[int, int]) -> int:
    """One MCAP as one dataset episode, frame by frame, its images checked to be `size` (h, w);
    its frame count."""
    from mcaptools.episode.reader import EpisodeReader

    with EpisodeReader(p.path) as reader:
        info = reader.info
        sig = reader.signals()
        text = _task_text(info.task)
        # the dataset's feature set (checked in _plan_episodes): derived velocity is left out
        vel = sig.velocity if p.velocity else None
        eff = sig.effort if p.effort else None
        base = sig.base if p.base else None
        for t in range(info.frame_count):
            writer.add_frame(
                sig.position[t],
                None if eff is None else eff[t],
                sig.action[t],
                _frame_images(reader, p.path, t, size),
                text,
                velocity=None if vel is None else vel[t],
                base=None if base is None else base[t],
            )
        writer.save_episode()
        return info.frame_count


def _frame_images(reader: EpisodeReader, path: Path, t: int, size: tuple[int, int]) -> dict[str, Any]:
    """Frame t of every camera, decoded and checked to be `size` (h, w), in true RGB."""
    import cv2

    from mcaptools.jpeg import imdecode

    info = reader.info
    h, w = size
    bgr = info.color_order.upper() == "BGR"
    images: dict[str, Any] = {}  # camera → (h, w, 3) uint8 array
    for cam in info.cameras:
        data = reader.jpeg(cam, t)
        why = size_mismatch(data, (h, w))  # before imdecode allocates what it declares
        if why is not None:
            raise ExportError(path, f"{cam} frame {t} {why}")
        img = imdecode(data)
        if img is None or img.shape[:2] != (h, w):
            why = "not a decodable JPEG" if img is None else f"{img.shape[1]}×{img.shape[0]}, not {w}×{h}"
            raise ExportError(path, f"{cam} frame {t} is {why}")
        images[cam] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if bgr else img
    return images


def _add_progress(tmp: Path, root: Path, planned: Sequence[_Planned], repo_id: str, topic: str) -> None:
    """Into the finished dataset `tmp` (not yet renamed to `root`): the progress file, after
    checking lerobot wrote the planned episode lengths, and the provenance file."""
    episodes = _dataset_episodes(tmp)
    got = [episodes[e].length for e in sorted(episodes)]
    if got != [len(p.progress) for p in planned]:
        raise ExportError(
            root, f"lerobot wrote episodes of {got} frames, expected {[len(p.progress) for p in planned]}"
        )
    _write_progress(tmp / PROGRESS_FILE, episodes, {k: p.progress for k, p in enumerate(planned)}, topic)
    _write_provenance(tmp / PROVENANCE_FILE, planned, repo_id, topic)


def _write_provenance(target: Path, planned: Sequence[_Planned], repo_id: str, topic: str) -> None:
    """meta/mcapprog.json: the dataset's episodes and where each came from."""
    import json

    tasks = sorted({p.info.task for p in planned})
    doc = {
        "producer": "mcapprog export lerobot --create",
        "mcapprog_version": __version__,
        "repo_id": repo_id,
        "task": tasks[0] if len(tasks) == 1 else tasks,
        "progress_topic": topic,
        "episodes": [
            {
                "episode_index": k,
                "mcap": str(p.path.resolve()),
                "frames": p.info.frame_count,
                "source_path": p.info.source_path,
                "source_format": p.info.source_format,
                "source_episode": p.info.source_episode,
                "source_fingerprint": p.info.source_fingerprint,
                "image_digest": p.info.image_digest,
            }
            for k, p in enumerate(planned)
        ],
    }
    try:
        with atomic_write(target) as f:
            f.write((json.dumps(doc, indent=1) + "\n").encode())
    except OSError as e:
        raise ExportError(target, f"write failed: {e.strerror or e}") from e
