"""Reading frames for training: mcapprog's MCAP path vs LeRobotDataset (issue 4).

The same sample episodes in both formats: a LeRobot v3.0 dataset written by lerobot's own
writer, and its mcapprog conversion. Both read every frame of the three cameras in order, at
the dataset's resolution (480×640), into float CHW tensors in [0, 1] (what a LeRobotDataset
item holds): LeRobotDataset item by item with the pyav backend (torchcodec cannot load here)
against EpisodeReader.jpeg (one pread through the MCAP index) + cv2.imdecode. One process,
one thread each side (cv2.setNumThreads(1), torch.set_num_threads(1)). Bar: ≥ 5×. Medians of
3, interleaved, same run.

    .venv/bin/python bench/bench_vs_lerobot_dataset.py
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import Report, interleaved  # noqa: E402


def main() -> None:
    import cv2
    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from mcaptools import contract
    from mcaptools.convert import convert_path
    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.sample.generate import generate

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    rep = Report("frames for training: MCAP vs LeRobotDataset")
    tmp = Path(tempfile.mkdtemp(prefix="mcapprog-bench-"))
    try:
        s = generate(tmp / "aloha_mobile_cabinet", count=2, frames=150, fmt="lerobot", seed=4)
        convert_path(s.root, tmp / "mcap")
        ds = LeRobotDataset(s.repo_id or "local/x", root=s.root, video_backend="pyav")
        readers = [EpisodeReader(tmp / "mcap" / "cabinet" / f"episode_{k}.mcap") for k in range(2)]
        n_items = len(ds)
        keys = [f"observation.images.{c}" for c in contract.CAMERAS]

        def lerobot() -> float:
            t = time.perf_counter()
            for i in range(n_items):
                item = ds[i]
                for k in keys:
                    assert item[k].shape == (3, 480, 640)
            return 3 * n_items / (time.perf_counter() - t)

        def mcap() -> float:
            t = time.perf_counter()
            n = 0
            for r in readers:
                for f in range(r.frame_count):
                    for cam in contract.CAMERAS:
                        img = cv2.imdecode(np.frombuffer(r.jpeg(cam, f), np.uint8), cv2.IMREAD_UNCHANGED)
                        x = torch.from_numpy(img).permute(2, 0, 1).float().div_(255)
                        assert x.shape == (3, 480, 640)
                        n += 1
            return n / (time.perf_counter() - t)

        f_lerobot, f_mcap = interleaved(3, lerobot, mcap)
        print(f"{n_items} frames × 3 cameras; LeRobotDataset {f_lerobot:.0f} images/s, MCAP {f_mcap:.0f} images/s")
        rep.ratio("MCAP images/s vs LeRobotDataset (pyav)", f_mcap, f_lerobot, 5.0, higher_is_better=True, unit="img/s")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rep.done()


if __name__ == "__main__":
    main()
