"""The episodes of the ALOHA HDF5 format under a path: one episode_<N>.hdf5 file, or a folder of
them (the recorder's layout). What convert asks each format (mcaptools.sources.EpisodeFormat)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mcaptools.contract import episode_index_of
from mcaptools.errors import SourceError

if TYPE_CHECKING:
    from mcaptools.aloha_hdf5.reader import AlohaHdf5Episode


@dataclass(frozen=True)
class Hdf5EpisodeFile:
    """One recorder file: episode `index` is the N of its name (0 when it has none)."""

    path: Path
    index: int

    @property
    def inputs(self) -> tuple[Path, ...]:
        return (self.path,)

    def open(self) -> AlohaHdf5Episode:
        from mcaptools.aloha_hdf5.reader import AlohaHdf5Episode

        return AlohaHdf5Episode(self.path)


def find_episodes(path: Path) -> list[Hdf5EpisodeFile] | None:
    """A file is one episode (whatever its name: its reader says if it is not HDF5); a folder's
    are its episode_*.hdf5 files in episode order; None for a folder with none."""
    if not path.is_dir():
        return [Hdf5EpisodeFile(path, episode_index_of(path))]
    files = sorted(path.glob("episode_*.hdf5"), key=lambda p: (episode_index_of(p), p.name))
    if not files:
        return None
    for p in files:
        if p.is_dir():
            raise SourceError(p, "is a folder, not an HDF5 file")
    return [Hdf5EpisodeFile(p, episode_index_of(p)) for p in files]
