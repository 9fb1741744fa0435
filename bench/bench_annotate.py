"""Annotate benchmark (issue 3). Run: .venv/bin/python bench/bench_annotate.py

Annotating a converted 1500-frame, 3-camera episode, whole `mcapprog annotate` process, against
`cp --reflink=never` of the same file followed by `sync` of the copy. Bar ≤ 2×; detection reads
≤ 5 % of the file's bytes. Medians of 5, interleaved, same run.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import MCAPPROG, REAL_NOISE, REPO, SHORT_REPEATS, Report, interleaved, run_process  # noqa: E402


def main() -> None:
    from mcaptools.convert import convert_path
    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.rules import load_rules
    from mcaptools.rules.engine import detect
    from mcaptools.sample.generate import generate

    rep = Report("annotate")
    tmp = Path(tempfile.mkdtemp(prefix="mcapprog-bench-"))
    try:
        s = generate(tmp / "src" / "cabinet", count=1, frames=1500, seed=9, sensor_noise=REAL_NOISE)
        convert_path(s.root, tmp / "mcap")
        path = tmp / "mcap" / "cabinet" / "episode_0.mcap"
        rules = REPO / "rules" / "cabinet.toml"
        copy = tmp / "copy.mcap"

        def cp_sync() -> float:
            copy.unlink(missing_ok=True)
            a, _ = run_process(["cp", "--reflink=never", path, copy])
            b, _ = run_process(["sync", copy])
            return a + b

        annotate = lambda: run_process([*MCAPPROG, "annotate", path, "--rules", rules])[0]  # noqa: E731
        t_cp, t_ann = interleaved(SHORT_REPEATS, cp_sync, annotate)
        print(f"episode: {path.stat().st_size / 1e6:.0f} MB")
        rep.ratio("annotate (1500 frames), process", t_ann, t_cp, 2.0)

        r = EpisodeReader(path)
        det = detect(load_rules(rules), r.signals())
        frac = 100 * r.bytes_read / path.stat().st_size
        print(f"detection: {det.status}, {r.bytes_read / 1e6:.2f} MB read")
        rep.limit("detection bytes read, % of file", frac, 5, "%")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rep.done()


if __name__ == "__main__":
    main()
