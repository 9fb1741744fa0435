"""LeRobot → MCAP benchmark (issue 2). Run: .venv/bin/python bench/bench_lerobot.py

A 1500-frame, 3-camera episode in LeRobot v3.0 format (AV1, written by lerobot's own writer
from the sample scenes), converted by the whole `mcapprog convert` process, against a floor
process: sequential PyAV decode of its three videos plus one cv2 JPEG encode per frame at
the same quality. Bar: ≤ 1.3×. Medians of 3, interleaved, same run. The dataset is cached in
.cache/bench/ (AV1 encoding takes about a minute).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import REAL_NOISE, MCAPPROG, PY, REPO, Report, interleaved, run_process  # noqa: E402

FLOOR = r"""
import glob, sys, av, cv2
params = [cv2.IMWRITE_JPEG_QUALITY, int(sys.argv[2])]
for path in sorted(glob.glob(sys.argv[1] + "/videos/*/*/*.mp4")):
    with av.open(path) as c:
        for frame in c.decode(c.streams.video[0]):
            cv2.imencode(".jpg", frame.to_ndarray(format="rgb24"), params)
"""


def main() -> None:
    from mcaptools.convert import DEFAULT_JPEG_QUALITY
    from mcaptools.sample.generate import generate

    root = REPO / ".cache" / "bench" / "aloha_mobile_cabinet_1500"
    if not (root / "meta" / "info.json").is_file():
        shutil.rmtree(root, ignore_errors=True)
        generate(root, count=1, frames=1500, fmt="lerobot", seed=8, sensor_noise=REAL_NOISE)
    out = REPO / ".cache" / "bench" / "lerobot_out"
    rep = Report("lerobot convert")
    floor = lambda: run_process([PY, "-c", FLOOR, root, str(DEFAULT_JPEG_QUALITY)])[0]  # noqa: E731
    conv = lambda: run_process([*MCAPPROG, "convert", root, "--out", out, "--overwrite", "--task", "cabinet"])[0]  # noqa: E731
    t_floor, t_conv = interleaved(3, floor, conv)
    rep.ratio("LeRobot → MCAP (1500 frames × 3 cameras), process", t_conv, t_floor, 1.3)
    print(f"throughput: {4500 / t_conv:.0f} images/s (floor {4500 / t_floor:.0f})")
    shutil.rmtree(out, ignore_errors=True)
    rep.done()


if __name__ == "__main__":
    main()
