"""SIGKILL mid-training, --resume, and the weights end bit-identical to an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from progress_model.runs import load_checkpoint

EPOCHS = 4


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "progress_model", "train", *args]


def train_args(data: Path, run: Path, cache: Path) -> list[str]:
    return [
        "--data",
        str(data),
        "--run-dir",
        str(run),
        "--backbone",
        "tiny",
        "--weights",
        "none",
        "--epochs",
        str(EPOCHS),
        "--samples-per-episode",
        "6",
        "--lr",
        "1e-3",
        "--cache-dir",
        str(cache),
        "--num-workers",
        "0",
        "--no-eval",
        "--seed",
        "3",
    ]


def test_killed_then_resumed_equals_uninterrupted(tmp_path: Path, sample: list[Path]) -> None:
    data, cache = sample[0].parent, tmp_path / "cache"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        cli(*train_args(data, killed, cache)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    deadline = time.monotonic() + 240
    while not (killed / "last.pt").exists():  # the first checkpoint (written by atomic rename)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    epoch_at_kill = load_checkpoint(killed / "last.pt")["epoch"]
    assert 1 <= epoch_at_kill < EPOCHS  # after the first checkpoint, before the last epoch

    resumed = subprocess.run(cli("--resume", str(killed)), capture_output=True, env=env)
    assert resumed.returncode == 0, resumed.stderr.decode()[-2000:]
    straight = tmp_path / "straight"
    full = subprocess.run(cli(*train_args(data, straight, cache)), capture_output=True, env=env)
    assert full.returncode == 0, full.stderr.decode()[-2000:]

    a, b = load_checkpoint(killed / "last.pt"), load_checkpoint(straight / "last.pt")
    assert a["epoch"] == b["epoch"] == EPOCHS and a["step"] == b["step"]
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k  # bit-identical
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in ("exp_avg", "exp_avg_sq"))
    la = (killed / "metrics.jsonl").read_text().splitlines()
    lb = (straight / "metrics.jsonl").read_text().splitlines()
    assert len(la) == len(lb) == EPOCHS

    def strip(line: str) -> dict:
        return {k: v for k, v in __import__("json").loads(line).items() if k not in ("seconds", "frames_per_s")}

    assert [strip(x) for x in la] == [strip(x) for x in lb]
