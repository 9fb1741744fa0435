"""bench/gpu_check.sh's steps run end to end (tiny backbone, CPU), so the GPU check cannot rot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from conftest import REPO


def test_gpu_check_runs_on_cpu_with_tiny_settings(small: Path, tmp_path: Path) -> None:
    root = tmp_path / "gc"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "bench" / "gpu_check.py"),
            "--tiny",
            "--data",
            str(small),
            "--epochs",
            "1",
            "--root",
            str(root),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((root / "gpu_check.json").read_text())
    assert out["images"] > 0 and out["extraction_images_per_s"] > 0 and out["bare_forward_images_per_s"] > 0
    assert 0 < out["extraction_vs_bare"] < 10
    for name in ("frozen", "finetune"):  # both runs trained and were scored on the test split
        assert out[name]["frames_per_s"] > 0 and 0 <= out[name]["whole"] <= 100
    assert "extraction" in proc.stdout and "finetune:" in proc.stdout
