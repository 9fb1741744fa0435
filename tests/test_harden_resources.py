"""Bounded resources and no hangs (issue 9): lazy --episodes, worker processes that die with
the batch, a killed worker reported in one line, rules limits."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO, assert_one_line_error, run_app, run_cli


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _fifo_batch(tmp_path: Path, sample_hdf5) -> Path:
    """episode_0 and episode_1 are FIFOs: a worker opening one blocks until someone writes,
    so the test decides when (and whether) each episode ends. episode_2 is a real recording."""
    src = tmp_path / "aloha_mobile_cabinet"
    src.mkdir()
    for i in (0, 1):
        os.mkfifo(src / f"episode_{i}.hdf5")
    shutil.copy(sample_hdf5.root / "episode_0.hdf5", src / "episode_2.hdf5")
    return src


def _terminal_sigint() -> None:
    # The CLI as started from a terminal. A shell's background job (`cmd &`, nohup: how CI and
    # batch scripts often run the suite) starts with SIGINT ignored, the child inherits that, and
    # Python leaves an ignored SIGINT ignored, so the Ctrl-C below would never arrive.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_convert(src: Path, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "mcaptools.cli", "convert", str(src), "--out", str(out), "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        preexec_fn=_terminal_sigint,
    )


def _wait_for_workers(proc: subprocess.Popen[str], n: int = 2, timeout: float = 60) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = [k for k in _children(proc.pid) if _alive(k)]
        if len(kids) >= n:
            time.sleep(0.5)  # both have picked up their episode (each blocks opening its FIFO)
            return kids
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("workers never started")


def _kill_all(proc: subprocess.Popen[str], workers: list[int]) -> None:
    """Whatever is left (on a regression the workers outlive their parent: not reparented here)."""
    for w in {*workers, *_children(proc.pid)}:
        if _alive(w):
            os.kill(w, signal.SIGKILL)
    proc.kill()


def _no_temps(folder: Path) -> None:
    assert not list(folder.rglob(".mcapprog-tmp-*")) if folder.exists() else True


def test_workers_die_with_a_killed_parent(tmp_path: Path, sample_hdf5) -> None:
    src = _fifo_batch(tmp_path, sample_hdf5)
    proc = _start_convert(src, tmp_path / "out")
    workers: list[int] = []
    try:
        workers += _wait_for_workers(proc)
        proc.kill()
        proc.wait(timeout=10)
        # the workers held the stdout/stderr pipes: EOF means they are all gone
        out, err = proc.communicate(timeout=15)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), workers
    finally:
        _kill_all(proc, workers)
    _no_temps(tmp_path / "out")


def test_sigint_stops_the_whole_batch_promptly(tmp_path: Path, sample_hdf5) -> None:
    src = _fifo_batch(tmp_path, sample_hdf5)
    proc = _start_convert(src, tmp_path / "out")
    workers: list[int] = []
    try:
        workers += _wait_for_workers(proc)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert time.monotonic() - t0 < 10
        assert proc.returncode == 130, err
        assert_one_line_error(err, "interrupted")
        assert not any(_alive(w) for w in workers)
    finally:
        _kill_all(proc, workers)
    _no_temps(tmp_path / "out")
    assert not list((tmp_path / "out").rglob("*.mcap"))


def test_a_killed_worker_is_one_line_naming_its_episode(tmp_path: Path, sample_hdf5) -> None:
    src = _fifo_batch(tmp_path, sample_hdf5)
    proc = _start_convert(src, tmp_path / "out")
    workers: list[int] = []
    try:
        workers += _wait_for_workers(proc)
        victim = workers[0]
        os.kill(victim, signal.SIGKILL)
        out, err = proc.communicate(timeout=30)
    finally:
        _kill_all(proc, workers)
    assert proc.returncode == 1, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, err
    assert_one_line_error(err, f"worker process {victim} was killed by SIGKILL while converting episode")
    assert "episode 0" in errors[0] or "episode 1" in errors[0]
    assert "1 failed" in out and "not run" in out
    _no_temps(tmp_path / "out")


def test_huge_episode_range_is_lazy(sample_hdf5, tmp_path: Path) -> None:
    import resource

    def cap() -> None:  # 1.5 GiB of address space: enumerating 10^11 indices would need far more
        resource.setrlimit(resource.RLIMIT_AS, (3 << 29, 3 << 29))

    res = run_cli(
        "convert",
        sample_hdf5.root,
        "--out",
        tmp_path / "out",
        "--episodes",
        "1-99999999999",
        preexec_fn=cap,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "out" / "cabinet").glob("*.mcap")) == ["episode_1.mcap", "episode_2.mcap"]
    res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "out2", "--episodes", "5-99999999999")
    assert res.returncode == 1
    assert_one_line_error(res.stderr, "no episodes match --episodes")
    assert not (tmp_path / "out2" / "cabinet").exists()
