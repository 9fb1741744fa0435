"""`train` under torchrun (gloo, 2 CPU processes): the same steps as one process with the same
global batch; a SIGKILLed rank fails the job with a clear message and --resume continues it;
a one-process run resumes under torchrun."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from progress_model.distributed import shard_of
from progress_model.runs import load_checkpoint
from progress_model.train import TrainConfig, train

EPOCHS = 4
# 3 training episodes × 3 sequences in batches of 4: the last global batch (1 sequence) leaves rank 1 none
OPTIONS: dict[str, object] = dict(
    backbone="tiny",
    weights="none",
    epochs=EPOCHS,
    samples_per_episode=3,
    batch_size=4,
    max_len=12,
    cameras="cam_high",
    num_workers=0,
    dropout=0.0,  # the ranks' dropout masks come from each rank's own RNG: equal only without dropout (README)
    feature_noise=0.0,  # so does the noise on the head's inputs
    feature_shift=0.0,
    view_dropout=0.0,
    precision="fp32",
    seed=3,
    audit=False,
    plot_episodes=0,
    lr_schedule="constant",  # a run resumed with more --epochs then takes the steps of a straight one
)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def torchrun(*args: str | Path, ranks: int = 2, module: str = "progress_model") -> list[str]:
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        str(ranks),
        "-m",
        module,
        "train",
        *map(str, args),
    ]


def cli_args(data: Path, run: Path, cache: Path, **changes: object) -> list[str]:
    out = ["--data", str(data), "--run-dir", str(run), "--cache-dir", str(cache)]
    for k, v in {**OPTIONS, **changes}.items():
        flag = "--" + k.replace("_", "-")
        out += [flag] if v is True else [f"--no-{k.replace('_', '-')}"] if v is False else [flag, str(v)]
    return out


def one_process(data: Path, run: Path, cache: Path, **changes: object) -> Path:
    """The same run in this process, without torchrun."""
    opts = {**OPTIONS, **changes}
    opts["cameras"] = str(opts["cameras"]).split(",")
    return train(TrainConfig.from_flat(data=[str(data)], run_dir=str(run), cache_dir=str(cache), **opts))


def run_ok(cmd: list[str]) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def metrics(run: Path) -> list[dict[str, object]]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def assert_close_weights(a: Path, b: Path, exact: bool = False) -> None:
    ca, cb = load_checkpoint(a / "last.pt"), load_checkpoint(b / "last.pt")
    assert ca["epoch"] == cb["epoch"] == EPOCHS and ca["step"] == cb["step"]
    assert ca["model"].keys() == cb["model"].keys()
    for k in ca["model"]:
        if exact:
            assert torch.equal(ca["model"][k], cb["model"][k]), k
        else:
            torch.testing.assert_close(ca["model"][k], cb["model"][k], rtol=1e-4, atol=1e-5, msg=k)


@pytest.fixture(scope="module")
def runs(small: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A one-process run and the same run on 2 ranks, each with its own (fresh) feature cache."""
    root = tmp_path_factory.mktemp("ddp")
    one = one_process(small, root / "one", root / "cache-one")
    run_ok(torchrun(*cli_args(small, root / "two", root / "cache-two")))
    return {"root": root, "one": one, "two": root / "two"}


def test_two_ranks_take_the_steps_of_one_process(runs: dict[str, Path]) -> None:
    one, two = runs["one"], runs["two"]
    m1, m2 = metrics(one), metrics(two)
    assert [m["epoch"] for m in m2] == list(range(1, EPOCHS + 1))  # one line per epoch: rank 0 alone wrote
    assert [m["step"] for m in m1] == [m["step"] for m in m2]
    assert m2[0]["train_loss"] == pytest.approx(m1[0]["train_loss"], rel=1e-5)  # first epoch, global batch
    assert [m["train_loss"] for m in m2] == pytest.approx([m["train_loss"] for m in m1], rel=1e-4)
    assert_close_weights(one, two)
    assert json.loads((two / "config.json").read_text())["world_size"] == 2
    assert "world_size" not in json.loads((one / "config.json").read_text())  # without torchrun: as before
    assert (two / "eval" / "results.json").is_file()  # rank 0 evaluated the test split
    assert not [p for p in two.iterdir() if p.name.startswith(".mcapprog-tmp-")]
    # the 2 ranks filled the cache between them: every entry, the same features as one process
    e1 = sorted(p.name for p in (runs["root"] / "cache-one" / "v1").iterdir())
    e2 = sorted(p.name for p in (runs["root"] / "cache-two" / "v1").iterdir())
    assert e1 == e2 and e1
    for name in e1:
        if name.endswith(".npy"):
            a = np.load(runs["root"] / "cache-one" / "v1" / name)
            b = np.load(runs["root"] / "cache-two" / "v1" / name)
            np.testing.assert_allclose(a.astype(np.float32), b.astype(np.float32), rtol=1e-3, atol=1e-3)


def _rank_pid(launcher: subprocess.Popen[str], rank: int) -> int | None:
    kids = subprocess.run(["pgrep", "-P", str(launcher.pid)], capture_output=True, text=True).stdout.split()
    for pid in kids:
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"RANK={rank}".encode() in env:
            return int(pid)
    return None


def test_killed_rank_fails_the_job_and_resume_continues(runs: dict[str, Path], small: Path) -> None:
    run = runs["root"] / "killed"
    job = subprocess.Popen(
        torchrun(*cli_args(small, run, runs["root"] / "cache-two")),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    deadline = time.monotonic() + 240
    while not (run / "last.pt").exists():  # the first checkpoint (atomic rename)
        assert job.poll() is None, job.communicate()[1][-3000:]
        assert time.monotonic() < deadline
        time.sleep(0.005)
    victim = _rank_pid(job, 1)
    assert victim is not None
    os.kill(victim, signal.SIGKILL)
    _, err = job.communicate(timeout=120)
    assert job.returncode != 0
    lines = [ln for ln in err.splitlines() if ln.startswith("error: rank 0 of 2:")]
    assert lines and "--resume" in lines[0], err[-3000:]  # the surviving rank says what happened, in one line
    assert "Signal 9 (SIGKILL)" in err and "rank      : 1" in err  # torchrun's report names the killed rank
    done = load_checkpoint(run / "last.pt")["epoch"]
    assert 1 <= done < EPOCHS
    assert not [p for p in run.iterdir() if p.name.startswith(".mcapprog-tmp-")]

    run_ok(torchrun("--resume", run))
    assert_close_weights(run, runs["two"], exact=True)  # the uninterrupted 2-rank run, bit for bit
    strip = lambda m: {k: v for k, v in m.items() if k not in ("seconds", "frames_per_s")}  # noqa: E731
    assert [strip(m) for m in metrics(run)] == [strip(m) for m in metrics(runs["two"])]


def test_one_process_run_resumes_under_torchrun(runs: dict[str, Path], small: Path) -> None:
    half = one_process(small, runs["root"] / "half", runs["root"] / "cache-one", epochs=EPOCHS // 2)
    assert "world_size" not in json.loads((half / "config.json").read_text())
    run_ok(torchrun("--resume", half, "--epochs", str(EPOCHS), module="mcaptools.cli"))  # through mcapprog train
    assert json.loads((half / "config.json").read_text())["world_size"] == 2
    assert [m["epoch"] for m in metrics(half)] == list(range(1, EPOCHS + 1))
    assert_close_weights(half, runs["one"])  # the same steps as the straight one-process run


def test_shards_of_the_cache_are_disjoint_balanced_and_cover_all() -> None:
    items = list(range(11))
    weights = [100, 5, 70, 70, 3, 60, 1, 1, 90, 40, 40]
    shares = [shard_of(items, weights, r, 3) for r in range(3)]
    assert sorted(i for s in shares for i in s) == items  # every entry once
    loads = [sum(weights[i] for i in s) for s in shares]
    assert max(loads) - min(loads) <= max(weights) // 2
    assert shares == [shard_of(items, weights, r, 3) for r in range(3)]  # deterministic
    assert shard_of(items, weights, 0, 1) == items
