"""The episodes of a LeRobot v3.0 dataset: a folder with meta/info.json, its episodes as its
episode metadata lists them. What convert asks each format (mcaptools.sources.EpisodeFormat)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mcaptools.lerobot_v3.reader import LeRobotEpisode


@dataclass(frozen=True)
class LeRobotDatasetEpisode:
    """Episode `index` (its episode_index) of the dataset at `path` (the root)."""

    path: Path
    index: int

    @property
    def inputs(self) -> tuple[Path, ...]:
        return ()  # the dataset's files are parquet and mp4, never an episode_<N>.mcap output

    def open(self) -> LeRobotEpisode:
        from mcaptools.lerobot_v3.reader import LeRobotEpisode

        return LeRobotEpisode(self.path, self.index)


def find_episodes(path: Path) -> list[LeRobotDatasetEpisode] | None:
    """The dataset's episodes, or None when `path` is not a dataset root."""
    from mcaptools.lerobot_v3.reader import episode_indices, is_lerobot_root

    if not (path.is_dir() and is_lerobot_root(path)):
        return None
    return [LeRobotDatasetEpisode(path, ep) for ep in episode_indices(path)]
