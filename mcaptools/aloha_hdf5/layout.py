"""How a producer lays an ALOHA episode file out (no heavy imports: the sample variants use it)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Hdf5Layout:
    """How a producer lays an episode out; the defaults are today's Mobile ALOHA recorder."""

    row_order: str = "recorder"  # compress_len rows: camera-list order | "alphabetical" (compress_data.py)
    padding: str = "global"  # rows padded to the longest JPEG of all cameras | "per_camera"
    chunked: bool = True  # image rows in (1, P) chunks | contiguous (truncate/compress_data.py)
    compress_len_extra: int = 0  # compress_len columns of frames cut off (truncate_data.py); < 0: × T
    dtype: str = "float32"  # numeric datasets; "float64" as in some released files
    attrs: bool = True  # the sim / compress attributes
    base: str | None = "base_action"  # "base_vel" (Mobile ALOHA, Oct 2023); None: no base
    effort: bool = True  # False: static ALOHA before 2023-03-22, ACT sim episodes


RECORDER = Hdf5Layout()
