"""lerobot's own `LeRobotDataset(...)` on a dataset mcapprog made loads without a traceback.

torchcodec, which needs the system's FFmpeg shared libraries, is left out of the pinned set
(pyproject.toml), so lerobot 0.6.1 picks its PyAV decoder (`get_safe_default_video_backend`)
with at most its one-line notice, instead of a ~90-line libtorchcodec loading traceback. In a
subprocess: the user's own script, with lerobot's logging as it comes.
"""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/sample", root=sys.argv[1])
item = ds[0]
print(len(ds), tuple(item["observation.images.cam_high"].shape))
"""


def test_lerobot_dataset_loads_without_a_traceback(sample_lerobot) -> None:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(sample_lerobot.root)], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.split()[0] == "200" and "(3, 480, 640)" in res.stdout, res.stdout
    assert "Traceback" not in res.stderr and "libtorchcodec" not in res.stderr, (
        "lerobot printed a torchcodec traceback (a .venv from before torchcodec left the pinned set: "
        "rerun scripts/setup.sh)\n" + res.stderr[-3000:]
    )
    assert len(res.stderr.strip().splitlines()) <= 1, res.stderr  # at most lerobot's "falling back to 'pyav'"
