"""Convert benchmarks (issue 2). Run: .venv/bin/python bench/bench_convert.py

- compressed HDF5 → MCAP, 1500 frames × 3 cameras, whole `mcapprog convert` process, against a
  floor process that opens the file with h5py, reads the five signal arrays and every image row
  cut to its compress_len, writes the bytes to a plain file and fsyncs it: ratio ≤ 1.5;
- peak RSS of the convert process ≤ 500 MB at 1500 and at 3000 frames;
- reading the joint topic reads ≤ 5 % of the file's bytes;
- --workers 2 on 4 raw-frame episodes: throughput ≥ 1.6× --workers 1.
Medians of 5 for the whole-process ratio (3 for the workers), interleaved, same run.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import MCAPPROG, PY, REAL_NOISE, SHORT_REPEATS, Report, interleaved, run_process  # noqa: E402

FLOOR = r"""
import os, sys, h5py
with h5py.File(sys.argv[1], "r") as f, open(sys.argv[2], "wb") as out:
    for n in ("/observations/qpos", "/observations/qvel", "/observations/effort", "/action", "/base_action"):
        out.write(f[n][()].tobytes())
    lens = f["/compress_len"][()].astype(int)
    for i, cam in enumerate(("cam_high", "cam_left_wrist", "cam_right_wrist")):
        ds = f["/observations/images/" + cam]
        for s in range(0, ds.shape[0], 64):
            for k, row in enumerate(ds[s:s + 64]):
                out.write(row[: lens[i, s + k]].tobytes())
    out.flush()
    os.fsync(out.fileno())
"""


def main() -> None:
    from mcaptools import contract
    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.sample.generate import generate

    rep = Report("convert")
    tmp = Path(tempfile.mkdtemp(prefix="mcapprog-bench-"))
    try:
        s = generate(tmp / "src1500" / "cabinet", count=1, frames=1500, seed=5, sensor_noise=REAL_NOISE)
        src = s.paths[0]
        out = tmp / "out"
        floor_out = tmp / "floor.bin"
        floor = lambda: run_process([PY, "-c", FLOOR, src, floor_out])[0]  # noqa: E731
        rss: list[float] = []

        def conv() -> float:
            wall, peak = run_process([*MCAPPROG, "convert", src, "--out", out, "--overwrite"])
            rss.append(peak)
            return wall

        t_floor, t_conv = interleaved(SHORT_REPEATS, floor, conv)
        mcap = out / "cabinet" / "episode_0.mcap"
        print(f"episode: 1500 frames, {src.stat().st_size / 1e6:.0f} MB HDF5 → {mcap.stat().st_size / 1e6:.0f} MB MCAP")
        rep.ratio("compressed HDF5 → MCAP (1500 frames), process", t_conv, t_floor, 1.5)
        rep.limit("peak RSS, 1500 frames", max(rss), 500, "MB")

        r = EpisodeReader(mcap)
        r.iter_topic(contract.JOINT_STATES_TOPIC)
        frac = r.bytes_read / mcap.stat().st_size
        print(
            f"joint topic read: {r.bytes_read / 1e6:.2f} MB of {mcap.stat().st_size / 1e6:.0f} MB = {100 * frac:.2f} %"
        )
        rep.limit("joint topic bytes read, % of file", 100 * frac, 5, "%")

        s3 = generate(tmp / "src3000" / "cabinet", count=1, frames=3000, seed=6, sensor_noise=REAL_NOISE)
        _, peak3 = run_process([*MCAPPROG, "convert", s3.paths[0], "--out", tmp / "out3000"])
        rep.limit("peak RSS, 3000 frames", peak3, 500, "MB")
        shutil.rmtree(tmp / "src3000")
        shutil.rmtree(tmp / "out3000")

        raw = generate(tmp / "raw" / "cabinet", count=4, frames=300, raw_images=True, seed=7)
        n_frames = sum(e.frames for e in raw.episodes)

        def w1() -> float:
            return run_process([*MCAPPROG, "convert", raw.root, "--out", tmp / "w1", "--overwrite", "--workers", "1"])[
                0
            ]

        def w2() -> float:
            return run_process([*MCAPPROG, "convert", raw.root, "--out", tmp / "w2", "--overwrite", "--workers", "2"])[
                0
            ]

        t1, t2 = interleaved(3, w1, w2)
        print(
            f"raw episodes: 4 × 300 frames; workers 1: {n_frames / t1:.0f} frames/s, workers 2: {n_frames / t2:.0f} frames/s"
        )
        rep.ratio("--workers 2 throughput vs --workers 1", t1, t2, 1.6, higher_is_better=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rep.done()


if __name__ == "__main__":
    main()
