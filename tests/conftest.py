"""Shared fixtures: sample data written by the project's own generator, in the real layouts.

Session-scoped and built once; tests that change files copy them first.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import logging
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from progress_model.config import TrainConfig

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
RULES = REPO / "rules"
CACHE = REPO / ".cache" / "tests"  # git-ignored (/.cache/); a fresh clone starts without it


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


def run_app(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """The same `mcapprog` entry (`mcaptools.cli.main`) in this process, shaped like `run_cli`'s result.

    For error-shape and option tests: a launch costs 0.2-5.5 s of start-up (torch, lerobot imports),
    this ~20 ms. stdout and stderr are captured as the user would see them (`user_errors` prints its
    one line to `sys.stderr` and raises SystemExit, whose code is the return code), in the repository
    as the cwd like `run_cli`; the environment, cwd, logging handlers, signal handlers and torch's thread
    count are put back afterwards and the project's memo caches emptied, so nothing leaks into the next
    call; an uncaught exception is a traceback on stderr and code 1, as the interpreter makes it. Use
    `run_cli` where the process itself is the point (signals, rlimits, worker pools, torchrun, the
    installed entry point). tests/test_in_process_cli.py checks that both give the same result.
    """
    from mcaptools.cli import main

    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    env, cwd = dict(os.environ), os.getcwd()
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    sigs = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    code: int = 0
    _clear_process_caches()
    os.chdir(REPO)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main(argv)
            except SystemExit as e:  # what the interpreter would make of it on exit
                if e.code is None or isinstance(e.code, int):
                    code = e.code or 0
                else:
                    print(e.code, file=sys.stderr)
                    code = 1
            except Exception:  # uncaught: the interpreter prints the traceback and exits 1
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(env)
        root.handlers[:] = handlers
        root.setLevel(level)
        for s, h in sigs.items():
            signal.signal(s, h)
        torch = sys.modules.get("torch")
        if torch is not None and threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    return subprocess.CompletedProcess(["mcapprog", *argv], code, out.getvalue(), err.getvalue())


def _clear_process_caches() -> None:
    """Empty the project's per-process memo caches (functools.cache/lru_cache), as a new process
    starts without them: e.g. `lerobot_v3.reader.open_metadata` keeps a dataset's metadata per root,
    so a test that deletes a file between two calls would otherwise get the first call's answer."""
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith(("mcaptools", "progress_model")):
            continue
        for value in list(vars(module).values()):
            clear = getattr(value, "cache_clear", None)
            if callable(clear) and getattr(value, "__module__", None) == name:
                clear()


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


def shared(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], object]) -> object:
    """`build(folder)`'s result, built once per test session: under pytest-xdist the workers share
    one folder per name in the run's common temp root (the first to take the lock builds, the
    others wait and read its pickled result); alone, the session's own temp folder. The folder is
    read-only to tests, as every session fixture's output is."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder, done = root / name, root / f"{name}.result.pickle"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes (or the worker dies)
        if not done.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a builder that died mid-way
            folder.mkdir()
            result = build(folder)
            tmp = done.with_suffix(".tmp")
            tmp.write_bytes(pickle.dumps(result))
            os.replace(tmp, done)
        return pickle.loads(done.read_bytes())


@pytest.fixture(scope="session")
def sample_hdf5(tmp_path_factory: pytest.TempPathFactory):
    """3 compressed cabinet episodes (150 frames), recorder layout; episode 2 never ends."""
    from mcaptools.sample.generate import generate

    return shared(
        tmp_path_factory,
        "hdf5",
        lambda d: generate(
            d / "aloha_mobile_cabinet", count=3, task="cabinet", frames=150, seed=1, no_end_episodes=[2]
        ),
    )


@pytest.fixture(scope="session")
def sample_raw(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.sample.generate import generate

    return shared(
        tmp_path_factory,
        "raw",
        lambda d: generate(d / "cabinet", count=2, task="cabinet", frames=100, raw_images=True, seed=2),
    )


@pytest.fixture(scope="session")
def sample_lerobot(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.sample.generate import generate

    return shared(
        tmp_path_factory,
        "lerobot",
        lambda d: generate(d / "aloha_mobile_cabinet", count=2, task="cabinet", fmt="lerobot", frames=100, seed=3),
    )


@pytest.fixture(scope="session")
def converted_hdf5(sample_hdf5, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mcaptools.convert import convert_path

    def build(out: Path) -> Path:
        batch = convert_path(sample_hdf5.root, out)
        assert not batch.failed, batch.failed
        return out / "cabinet"

    return shared(tmp_path_factory, "mcap", build)  # type: ignore[return-value]


@pytest.fixture(scope="session")
def sample(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """12 converted and annotated cabinet episodes: the progress model's test data."""
    from progress_model.sample_data import annotated_sample

    return shared(tmp_path_factory, "sample-cabinet-12", lambda d: annotated_sample(d, count=12))  # type: ignore[return-value]


@pytest.fixture(scope="session")
def small(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five of the sample episodes in their own folder (symlinks; read-only use)."""
    folder = tmp_path_factory.mktemp("small")
    for p in sample[:5]:
        (folder / p.name).symlink_to(p)
    return folder


def tiny_run_config(data: list[Path], tmp: Path, **extra: object) -> TrainConfig:
    """`tiny_run`'s config (two epochs of the tiny backbone, two cameras, run and cache under tmp), with `extra` changed."""
    from progress_model.config import TrainConfig

    return TrainConfig.from_flat(
        data=[str(p) for p in data],
        run_dir=str(tmp / "run"),
        backbone="tiny",
        weights="none",
        epochs=2,
        samples_per_episode=2,
        cameras=["cam_high", "cam_right_wrist"],
        num_workers=0,
        cache_dir=str(tmp / "cache"),
        eval_at_end=False,
        **extra,
    )


@pytest.fixture(scope="session")
def tiny_run(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-epoch run of the tiny backbone on five sample episodes, two cameras (read-only use)."""
    from progress_model.train import train

    def build(tmp: Path) -> Path:
        return train(tiny_run_config(sample[:5], tmp))

    return shared(tmp_path_factory, "tiny-run", build)  # type: ignore[return-value]


def content_key(*parts: str | Path) -> str:
    """sha256 (16 hex digits) of the files and values that decide what a cached folder holds: a
    folder stands for every .py file under it, in name order; any other value counts by its repr."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, Path):
            files = sorted(part.rglob("*.py")) if part.is_dir() else [part]
            for f in files:
                h.update(str(f.relative_to(REPO) if f.is_relative_to(REPO) else f).encode())
                h.update(f.read_bytes() if f.is_file() else b"<absent>")
        else:
            h.update(repr(part).encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def cached_folder(name: str, key: str, build: Callable[[Path], object]) -> Path:
    """`CACHE/<name>-<key>`, made by `build(folder)` the first time, reused while `key` holds.

    Built in a temporary sibling and renamed into place when complete, so a killed build never
    leaves a folder that a later session reuses; the same name's folders of other keys (older
    code) and the temporary folders of dead builds are removed. Two processes building at once
    (xdist workers) each build, and the second rename finds the first one's folder in place.
    """
    final = CACHE / f"{name}-{key}"
    if final.is_dir():
        return final
    CACHE.mkdir(parents=True, exist_ok=True)
    for stale in CACHE.glob(f".{name}-*.tmp"):
        with contextlib.suppress(ValueError):
            pid = int(stale.name.rsplit("-", 1)[1].removesuffix(".tmp"))
            if pid == os.getpid() or not Path(f"/proc/{pid}").exists():
                shutil.rmtree(stale, ignore_errors=True)
    tmp = CACHE / f".{name}-{key}-{os.getpid()}.tmp"
    try:
        build(tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for old in CACHE.glob(f"{name}-*"):
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


# The learns test's data: the learning benchmark's hard profile, small. Its episodes are built
# once per content key and its MobileNetV2 features cached beside them (the feature cache keys
# each entry by the episode's image digest and the weights' sha256, and marks rows valid only
# after they are flushed, so a killed extraction resumes and never serves a half-written row).
HARD_TASKS = ("cabinet", "wash_pan")
HARD_SAMPLE = {"count": 12, "frames": 200, "hard": True, "sensor_noise": 8.0}


def hard_sample_key() -> str:
    """What decides the learns test's episodes and features: the generator, converter and
    annotator (all of mcaptools), the rules, the feature code, the parameters and the weights."""
    from progress_model.model import torch_home

    weights = sorted((torch_home() / "hub" / "checkpoints").glob("mobilenet_v2-*.pth"))
    pm = REPO / "progress_model"
    return content_key(
        REPO / "mcaptools",
        *(RULES / f"{t}.toml" for t in HARD_TASKS),
        *(pm / f"{m}.py" for m in ("sample_data", "dataset", "cache", "model", "features")),
        HARD_TASKS,
        HARD_SAMPLE,
        *(weights or ["no mobilenet_v2 weights"]),
    )


@pytest.fixture(scope="session")
def hard_sample() -> Path:
    """The hard profile's folder: `episodes/` (cabinet and wash_pan, 12 episodes of 200 frames
    each) and `features/`, the feature cache to train with."""
    from progress_model.sample_data import annotated_tasks

    def build(folder: Path) -> None:
        annotated_tasks(folder / "episodes", list(HARD_TASKS), **HARD_SAMPLE)  # type: ignore[arg-type]
        (folder / "features").mkdir()

    return cached_folder("learns", hard_sample_key(), build)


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


# --- where the time goes: every test's set-up + call + tear-down, slowest first, in a file a note
# can quote (pytest's own --durations=25 prints only the slowest phases; with xdist the reports
# reach the controlling process, which writes the file).
DURATIONS = REPO / ".cache" / "test-durations.txt"
_durations: dict[str, float] = {}
_outcomes: dict[str, str] = {}
_started = time.time()


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _durations[report.nodeid] = _durations.get(report.nodeid, 0.0) + report.duration
    if report.when == "call" or report.outcome != "passed":
        _outcomes[report.nodeid] = report.outcome


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    if not _durations or hasattr(config, "workerinput"):  # an xdist worker: its controller writes
        return
    wall = time.time() - _started
    rows = sorted(_durations.items(), key=lambda kv: -kv[1])
    DURATIONS.parent.mkdir(parents=True, exist_ok=True)
    tmp = DURATIONS.with_suffix(f".{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(f"# {len(rows)} tests, wall {wall:.1f} s, tests' own time summed {sum(_durations.values()):.1f} s")
        f.write(f" ({time.strftime('%Y-%m-%d %H:%M:%S %Z')}, args: {' '.join(config.invocation_params.args)})\n")
        for nodeid, seconds in rows:
            f.write(f"{seconds:9.2f}  {_outcomes.get(nodeid, '?'):7}  {nodeid}\n")
    os.replace(tmp, DURATIONS)
    terminalreporter.write_line(f"durations of all {len(rows)} tests (wall {wall:.0f} s): {DURATIONS}")


# --- two workers (scripts/test.sh runs pytest-xdist with --dist loadfile: each file on one worker,
# so a module's fixtures are built once). The files that take longest start first, so that none
# of them is the last to begin and leaves one core idle at the end; seconds each on a clean clone
# (2-core VM, 2026-12-24, session 12, .cache/test-durations.txt): the rest are under 15 s.
SLOW_FILES = {
    "test_train_learns.py": 82,
    "test_train_distributed.py": 26,
    "test_create_stale_temps.py": 23,
    "test_train_modes.py": 22,
    "test_train_resume.py": 19,
}


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: -SLOW_FILES.get(item.path.name, 0))  # stable: each file keeps its order
