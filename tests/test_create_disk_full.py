"""`export lerobot --create` that cannot write its files (a full disk; here the file-size limit
RLIMIT_FSIZE, which fails the same writes with EFBIG and needs no privileges) is our one line:
none of lerobot's "ERROR:lerobot.datasets.video_utils:Encoder thread error" lines nor SVT-AV1's
"Svt[error]: deinit called without sending EOS!" (issue 25); nothing is left behind."""

from __future__ import annotations

import resource
import signal
import subprocess
import sys
from pathlib import Path

from conftest import REPO, assert_one_line_error

FSIZE = 100 << 10  # no file over 100 KiB: the episode's videos and parquet files are larger


def test_create_on_a_full_disk_is_one_line(sample: list[Path], tmp_path: Path) -> None:
    mcaps = tmp_path / "mcap"
    mcaps.mkdir()
    (mcaps / sample[0].name).symlink_to(sample[0])
    out = tmp_path / "out"
    out.mkdir()

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG), no signal
        resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE, FSIZE))

    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mcaptools.cli",
            "export",
            "lerobot",
            str(out / "new"),
            "--from",
            str(mcaps),
            "--create",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        preexec_fn=limit,
    )
    assert res.returncode == 1, res.stderr
    assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1, res.stderr
    assert_one_line_error(res.stderr, "new", "File too large")
    assert list(out.iterdir()) == []
