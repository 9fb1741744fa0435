"""LeRobot → MCAP benchmark (issue 2). Run: .venv/bin/python bench/bench_lerobot.py

A 1500-frame, 3-camera episode in LeRobot v3.0 format (AV1, written by lerobot's own writer
from the sample scenes). The floor: sequential PyAV decode of its three videos plus one cv2
JPEG encode per frame at the same quality. Bar ≤ 1.3×, on the conversion work: both sides run
in this process, after their imports (importing lerobot's metadata API pulls in torch, ~3 s,
once per process, however many episodes follow). The whole-process figures, start-up
included, are printed too. Medians of 3, interleaved, same run. The dataset is cached in
.cache/bench/ (AV1 encoding takes about a minute).
"""

from __future__ import annotations

import glob
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import MCAPPROG, PY, REPO, Report, interleaved, run_process  # noqa: E402

FLOOR = r"""
import glob, sys, av, cv2
params = [cv2.IMWRITE_JPEG_QUALITY, int(sys.argv[2])]
for path in sorted(glob.glob(sys.argv[1] + "/videos/*/*/*.mp4")):
    with av.open(path) as c:
        for frame in c.decode(c.streams.video[0]):
            cv2.imencode(".jpg", frame.to_ndarray(format="rgb24"), params)
"""


def floor_in_process(root: Path, quality: int) -> float:
    import av
    import cv2

    t0 = time.perf_counter()
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    for path in sorted(glob.glob(str(root / "videos" / "*" / "*" / "*.mp4"))):
        with av.open(path) as c:
            for frame in c.decode(c.streams.video[0]):
                cv2.imencode(".jpg", frame.to_ndarray(format="rgb24"), params)
    return time.perf_counter() - t0


def main() -> None:
    from mcaptools.convert import DEFAULT_JPEG_QUALITY, ConvertOptions, convert_episode, plan
    from mcaptools.sample.generate import generate

    root = REPO / ".cache" / "bench" / "aloha_mobile_cabinet_1500"
    if not (root / "meta" / "info.json").is_file():
        shutil.rmtree(root, ignore_errors=True)
        generate(root, count=1, frames=1500, fmt="lerobot", seed=8)
    out = REPO / ".cache" / "bench" / "lerobot_out"
    rep = Report("lerobot convert")
    (job,) = plan(root, out, task="cabinet")  # imports lerobot's metadata API once

    def conv() -> float:
        t0 = time.perf_counter()
        r = convert_episode(job, ConvertOptions(overwrite=True))
        assert r.status == "converted", r.error
        return time.perf_counter() - t0

    t_floor, t_conv = interleaved(3, lambda: floor_in_process(root, DEFAULT_JPEG_QUALITY), conv)
    rep.ratio("LeRobot → MCAP (1500 frames × 3 cameras), conversion", t_conv, t_floor, 1.3)
    print(f"throughput: {4500 / t_conv:.0f} images/s (floor {4500 / t_floor:.0f})")
    p_floor, p_conv = interleaved(
        3,
        lambda: run_process([PY, "-c", FLOOR, root, str(DEFAULT_JPEG_QUALITY)])[0],
        lambda: run_process([*MCAPPROG, "convert", root, "--out", out, "--overwrite", "--task", "cabinet"])[0],
    )
    print(
        f"whole processes (start-up and lerobot import included): {p_conv:.2f} s vs {p_floor:.2f} s → {p_conv / p_floor:.2f}× (reported, no bar)"
    )
    shutil.rmtree(out, ignore_errors=True)
    rep.done()


if __name__ == "__main__":
    main()
