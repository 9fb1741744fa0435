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
from mcaptools.errors import ExportError, SourceError

PROGRESS_FILE = "sarm_progress.parquet"


@dataclass(frozen=True)
class Exported:
    path: Path
    episodes: int
    frames: int
    topic: str


def _dataset_episodes(root: Path) -> dict[int, tuple[int, int]]:
    """episode index → (global index of its first frame, length), from the dataset's metadata."""
    from mcaptools.lerobot_v3.reader import open_metadata

    meta = open_metadata(str(root))
    eps = meta.episodes
    return {
        int(e): (int(start), int(n))
        for e, start, n in zip(eps["episode_index"], eps["dataset_from_index"], eps["length"])
    }


def export_progress(
    dataset_root: str | Path, mcap_dir: str | Path, *, predicted: bool = False, overwrite: bool = False
) -> Exported:
    """Write DATASET_ROOT/sarm_progress.parquet from the annotated (or predicted) MCAPs under mcap_dir."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.inspect import episode_files
    from mcaptools.lerobot_v3.reader import LeRobotEpisode, is_lerobot_root

    root = Path(dataset_root)
    if not is_lerobot_root(root):
        raise ExportError(root, "not a LeRobot dataset (no meta/info.json)")
    target = root / PROGRESS_FILE
    if target.exists() and not overwrite:
        raise ExportError(target, "exists; pass --overwrite to replace it")
    topic = contract.PREDICTED_TOPIC if predicted else contract.PROGRESS_TOPIC
    episodes = _dataset_episodes(root)
    fingerprints: dict[int, str] = {}
    found: dict[int, tuple[Path, np.ndarray]] = {}
    for path in episode_files(Path(mcap_dir)):
        with EpisodeReader(path) as reader:
            info = reader.info
            ep = info.source_episode
            if info.source_format != "lerobot" or ep not in episodes:
                raise ExportError(path, f"converted from another dataset ({info.source_format} {info.source_path}), not {root}")
            if ep not in fingerprints:
                try:
                    source = LeRobotEpisode(root, ep)
                    fingerprints[ep] = source.fingerprint()
                    source.close()
                except SourceError as e:
                    raise ExportError(root, f"episode {ep}: {e.cause}") from e
            if info.source_fingerprint != fingerprints[ep]:
                raise ExportError(
                    path, f"source fingerprint does not match episode {ep} of {root} (another dataset, or it changed since convert)"
                )
            if ep in found:
                raise ExportError(path, f"episode {ep} also converted as {found[ep][0]}")
            length = episodes[ep][1]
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
    order = sorted(found, key=lambda e: episodes[e][0])
    index = np.concatenate([episodes[e][0] + np.arange(episodes[e][1]) for e in order]).astype(np.int64)
    table = pa.table(
        {
            "index": index,
            "episode_index": np.concatenate([np.full(episodes[e][1], e, np.int64) for e in order]),
            "frame_index": np.concatenate([np.arange(episodes[e][1], dtype=np.int64) for e in order]),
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
