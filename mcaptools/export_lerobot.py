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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcaptools import __version__, contract
from mcaptools.atomic import atomic_write
from mcaptools.errors import ExportError

PROGRESS_FILE = "sarm_progress.parquet"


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

    try:
        info_bytes = (root / "meta" / "info.json").read_bytes()
        info = json.loads(info_bytes)
        files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise ExportError(root, "incomplete LeRobot dataset: no meta/episodes/*.parquet")
        rows = [r for f in files for r in pq.read_table(f).to_pylist()]
    except (OSError, ValueError) as e:
        raise ExportError(root, f"unreadable LeRobot metadata: {e}") from e
    out: dict[int, _DatasetEpisode] = {}
    for row in rows:
        ep = int(row["episode_index"])
        paths = [info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])]
        for cam in contract.CAMERAS:
            key = f"observation.images.{cam}"
            if f"videos/{key}/chunk_index" in row:
                paths.append(info["video_path"].format(
                    video_key=key, chunk_index=row[f"videos/{key}/chunk_index"], file_index=row[f"videos/{key}/file_index"]
                ))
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
    dataset_root: str | Path, mcap_dir: str | Path, *, predicted: bool = False, overwrite: bool = False
) -> Exported:
    """Write DATASET_ROOT/sarm_progress.parquet from the annotated (or predicted) MCAPs under mcap_dir."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.inspect import episode_files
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
    for path in episode_files(Path(mcap_dir)):
        with EpisodeReader(path) as reader:
            info = reader.info
            ep = info.source_episode
            if info.source_format != "lerobot" or ep not in episodes:
                raise ExportError(path, f"converted from another dataset ({info.source_format} {info.source_path}), not {root}")
            if info.source_fingerprint != episodes[ep].fingerprint:
                raise ExportError(
                    path, f"source fingerprint does not match episode {ep} of {root} (another dataset, or it changed since convert)"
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
            found[ep] = (path, values)
    missing = sorted(set(episodes) - set(found))
    if missing:
        shown = ",".join(map(str, missing[:10])) + ("…" if len(missing) > 10 else "")
        raise ExportError(Path(mcap_dir), f"no MCAP for dataset episode(s) {shown} of {root}")
    order = sorted(found, key=lambda e: episodes[e].start)
    index = np.concatenate([episodes[e].start + np.arange(episodes[e].length) for e in order]).astype(np.int64)
    table = pa.table(
        {
            "index": index,
            "episode_index": np.concatenate([np.full(episodes[e].length, e, np.int64) for e in order]),
            "frame_index": np.concatenate([np.arange(episodes[e].length, dtype=np.int64) for e in order]),
            "progress_sparse": np.concatenate([found[e][1] for e in order]).astype(np.float32),
        }
    )
    table = table.replace_schema_metadata({b"progress_source": f"mcapprog {__version__} {topic}".encode()})
    try:
        with atomic_write(target) as f:
            pq.write_table(table, f)
    except OSError as e:
        raise ExportError(target, f"write failed: {e.strerror or e}") from e
    return Exported(target, len(order), len(index), topic)
