"""Synthetic Mobile ALOHA sample data in the real layouts (HDF5 recorder files, LeRobot v3.0)."""

from mcaptools.sample.generate import (
    DEFAULT_FRAMES_LEROBOT,
    TRUTH_FILE,
    EpisodeTruth,
    SampleSet,
    generate,
    repo_id_for,
)
from mcaptools.sample.signals import DEFAULT_FRAMES, Trap

__all__ = [
    "DEFAULT_FRAMES",
    "DEFAULT_FRAMES_LEROBOT",
    "TRUTH_FILE",
    "EpisodeTruth",
    "SampleSet",
    "Trap",
    "generate",
    "repo_id_for",
]
