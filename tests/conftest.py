"""Shared fixtures: sample data written by the project's own generator, in the real layouts.

Session-scoped and built once; tests that change files copy them first.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
RULES = REPO / "rules"


def run_cli(*args: str | Path, preexec_fn=None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """The real `mcapprog` CLI in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "mcaptools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=preexec_fn,
        cwd=REPO,
    )


def tiny_train_args(data: Path, run_dir: Path, cache: Path, *extra: str) -> list[str]:
    """`mcapprog train` arguments of a quick tiny-backbone run without the final evaluation."""
    return [
        "train",
        "--data",
        str(data),
        "--run-dir",
        str(run_dir),
        "--backbone",
        "tiny",
        "--weights",
        "none",
        "--cache-dir",
        str(cache),
        "--num-workers",
        "0",
        "--no-eval",
        *extra,
    ]


@pytest.fixture(scope="session")
def sample_hdf5(tmp_path_factory: pytest.TempPathFactory):
    """3 compressed cabinet episodes (150 frames), recorder layout; episode 2 never ends."""
    from mcaptools.sample.generate import generate

    out = tmp_path_factory.mktemp("hdf5") / "aloha_mobile_cabinet"
    return generate(out, count=3, task="cabinet", frames=150, seed=1, no_end_episodes=[2])


@pytest.fixture(scope="session")
def sample_raw(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.sample.generate import generate

    out = tmp_path_factory.mktemp("raw") / "cabinet"
    return generate(out, count=2, task="cabinet", frames=100, raw_images=True, seed=2)


@pytest.fixture(scope="session")
def sample_lerobot(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.sample.generate import generate

    out = tmp_path_factory.mktemp("lerobot") / "aloha_mobile_cabinet"
    return generate(out, count=2, task="cabinet", fmt="lerobot", frames=100, seed=3)


@pytest.fixture(scope="session")
def converted_hdf5(sample_hdf5, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mcaptools.convert import convert_path

    out = tmp_path_factory.mktemp("mcap")
    batch = convert_path(sample_hdf5.root, out)
    assert not batch.failed, batch.failed
    return out / "cabinet"


@pytest.fixture(scope="session")
def sample(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """12 converted and annotated cabinet episodes: the progress model's test data."""
    from progress_model.sample_data import annotated_sample

    return annotated_sample(tmp_path_factory.getbasetemp() / "sample-cabinet-12", count=12)


@pytest.fixture(scope="session")
def small(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five of the sample episodes in their own folder (symlinks; read-only use)."""
    folder = tmp_path_factory.mktemp("small")
    for p in sample[:5]:
        (folder / p.name).symlink_to(p)
    return folder


@pytest.fixture(scope="session")
def tiny_run(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-epoch run of the tiny backbone on five sample episodes, two cameras (read-only use)."""
    from progress_model.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("tiny-run")
    cfg = TrainConfig(
        data=[str(p) for p in sample[:5]],
        run_dir=str(tmp / "run"),
        backbone="tiny",
        weights="none",
        epochs=2,
        samples_per_episode=2,
        cameras=["cam_high", "cam_right_wrist"],
        num_workers=0,
        cache_dir=str(tmp / "cache"),
        eval_at_end=False,
    )
    return train(cfg)


@pytest.fixture(scope="session")
def hard_sample(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The learning benchmark's hard profile, small: cabinet and wash_pan, 12 episodes of 200 frames each."""
    from progress_model.sample_data import annotated_tasks

    root = tmp_path_factory.getbasetemp() / "sample-hard"
    return annotated_tasks(root, ["cabinet", "wash_pan"], 12, frames=200, hard=True, sensor_noise=8.0)


@pytest.fixture
def converted_copy(converted_hdf5: Path, tmp_path: Path) -> Path:
    """A private copy of the converted episodes (for tests that rewrite them)."""
    dst = tmp_path / "cabinet"
    shutil.copytree(converted_hdf5, dst)
    return dst


def files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def assert_one_line_error(stderr: str, *needles: str) -> None:
    """An `error: …` line on stderr holding every needle, and no traceback."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("error:")]
    assert lines, stderr
    assert "Traceback" not in stderr, stderr
    for n in needles:
        assert any(n in ln for ln in lines), (n, stderr)
