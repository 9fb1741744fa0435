"""Convert Mobile ALOHA episodes (HDF5 recordings or a LeRobot v3.0 dataset) to MCAP.

One MCAP per episode at OUT/<task>/episode_<N>.mcap, written to a temp name,
fsynced and renamed, so a failed episode leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Container, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any


from mcaptools import __version__
from mcaptools.atomic import atomic_write, remove_stale_temps
from mcaptools.contract import EpisodeInfo, Signals, episode_index_of
from mcaptools.episode.writer import EpisodeWriter
from mcaptools.errors import ConvertError, EpisodeError, McapprogError, SourceError
from mcaptools.sources import EpisodeSource, JpegBytes, task_from_path

if TYPE_CHECKING:
    from concurrent.futures import Future
    from multiprocessing.context import BaseContext

DEFAULT_JPEG_QUALITY = 90
BLOCK_FRAMES = 64  # frames per image chunk: ~2–6 MB chunks, bounded memory
RAW_READ_FRAMES = 16  # raw frames decoded or read per call (~15 MB of 480×640×3 per camera)
_TASK_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")


@dataclass(frozen=True)
class ConvertOptions:
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    start_time_ns: int | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class Job:
    """One episode to convert: an HDF5 file, or (root, episode index) of a LeRobot dataset."""

    kind: str  # "hdf5" | "lerobot"
    source: Path
    episode: int
    out: Path
    task: str


@dataclass
class Result:
    job: Job
    status: str  # "converted" | "skipped" | "failed"
    frames: int = 0
    seconds: float = 0.0
    bytes: int = 0
    error: str = ""


@dataclass(frozen=True)
class EpisodeSelection:
    """`--episodes 0-9,12` as ranges, tested lazily: a huge range costs nothing."""

    ranges: tuple[tuple[int, int], ...]
    spec: str = ""

    def __contains__(self, episode: object) -> bool:
        return isinstance(episode, int) and any(lo <= episode <= hi for lo, hi in self.ranges)


_MAX_EPISODE_DIGITS = 12  # an index beyond 10^12 is a typo, not an episode


def parse_episodes(spec: str) -> EpisodeSelection:
    """`0-9,12` → the episodes 0..9 and 12 (as ranges; nothing is enumerated)."""
    ranges: list[tuple[int, int]] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(rf"(\d{{1,{_MAX_EPISODE_DIGITS}}})(?:-(\d{{1,{_MAX_EPISODE_DIGITS}}}))?", part)
        if not m:
            raise ConvertError(None, f"bad --episodes {spec!r}: expected e.g. 0-9,12")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise ConvertError(None, f"bad --episodes range {part!r}")
        ranges.append((lo, hi))
    if not ranges:
        raise ConvertError(None, f"bad --episodes {spec!r}: expected e.g. 0-9,12")
    return EpisodeSelection(tuple(ranges), spec)


@dataclass(frozen=True)
class Shard:
    """`--shard K/N`: the episodes whose index is K modulo N (0 ≤ K < N). Decided by the episode
    index alone, so N independent jobs (a Slurm / Kubernetes job array) split a dataset with no
    coordination and a re-run of shard K picks the same episodes."""

    index: int
    count: int

    def __contains__(self, episode: object) -> bool:
        return isinstance(episode, int) and episode % self.count == self.index

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_shard(spec: str) -> Shard:
    """`3/8` → Shard(3, 8)."""
    m = re.fullmatch(r"\s*(\d{1,9})\s*/\s*(\d{1,9})\s*", spec)
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)):
        raise ConvertError(None, f"bad --shard {spec!r}: K/N with 0 ≤ K < N, e.g. 0/4 (the job array index / its size)")
    return Shard(int(m.group(1)), int(m.group(2)))


MAX_TASK_LEN = 64


def check_task(task: str) -> None:
    """A task id names a folder: letters, digits, '_' and '-', at most MAX_TASK_LEN characters."""
    if len(task) > MAX_TASK_LEN:
        raise ConvertError(None, f"bad task id {task[:20]!r}…: longer than {MAX_TASK_LEN} characters")
    if not _TASK_RE.fullmatch(task):
        raise ConvertError(None, f"bad task id {task!r}: letters, digits, '_' and '-' only")


def _check_outputs(jobs: Sequence[Job]) -> None:
    """Before anything is written: two sources never share an output, and no output is
    (or hard-links to) a source file."""
    by_out: dict[Path, Job] = {}
    for j in jobs:
        other = by_out.setdefault(j.out, j)
        if other is not j:
            raise ConvertError(
                j.out,
                f"two sources map to this output, {other.source} and {j.source}; rename one "
                "(episode files are named episode_<N>.hdf5, one per index N)",
            )
    inputs: dict[tuple[int, int], Path] = {}
    for j in jobs:
        if j.kind == "hdf5":
            with contextlib.suppress(OSError):
                st = os.stat(j.source)
                inputs[(st.st_dev, st.st_ino)] = j.source
    for j in jobs:
        try:
            st = os.stat(j.out)
        except OSError:
            continue
        src = inputs.get((st.st_dev, st.st_ino))
        if src is not None:
            raise ConvertError(
                j.out, f"output path is the source file {src} (or a hard link to it); refusing to replace a source"
            )


def plan(
    src: Path, out: Path, *, task: str | None = None, episodes: Container[int] | None = None, shard: Shard | None = None
) -> list[Job]:
    """The episodes under `src` (HDF5 file, folder of episode_*.hdf5, or LeRobot root); with
    `shard`, only that shard's (possibly none: a job array may have more tasks than episodes)."""
    from mcaptools.lerobot_v3.reader import episode_indices, is_lerobot_root

    src = Path(src)
    if not src.exists():
        raise SourceError(src, "no such file or folder")
    if out.exists() and not out.is_dir():
        raise ConvertError(out, "output path exists and is not a folder")
    task = task or task_from_path(src)
    if task is None:
        raise ConvertError(src, "cannot infer the task from the path; pass --task (e.g. --task cabinet)")
    check_task(task)
    jobs: list[Job] = []
    if src.is_dir() and is_lerobot_root(src):
        for ep in episode_indices(src):
            jobs.append(Job("lerobot", src, ep, out / task / f"episode_{ep}.mcap", task))
    elif src.is_dir():
        files = sorted(src.glob("episode_*.hdf5"), key=lambda p: (episode_index_of(p), p.name))
        if not files:
            raise SourceError(src, "no episode_*.hdf5 files and no LeRobot meta/info.json")
        for p in files:
            if p.is_dir():
                raise SourceError(p, "is a folder, not an HDF5 file")
            ep = episode_index_of(p)
            jobs.append(Job("hdf5", p, ep, out / task / f"episode_{ep}.mcap", task))
    else:
        ep = episode_index_of(src)
        jobs.append(Job("hdf5", src, ep, out / task / f"episode_{ep}.mcap", task))
    if episodes is not None:
        jobs = [j for j in jobs if j.episode in episodes]
        if not jobs:
            raise ConvertError(src, "no episodes match --episodes")
    _check_outputs(jobs)  # over every shard's jobs: all shards of a job array fail or pass alike
    if shard is not None:
        jobs = [j for j in jobs if j.episode in shard]
    return jobs


def job_status(job: Job, opts: ConvertOptions) -> str:
    """What converting `job` would do now: "convert", "skip" (up to date) or "failed: <why>"."""
    try:
        source = open_source(job)
        try:
            if not opts.overwrite and is_up_to_date(job.out, source.fingerprint()):
                return "skip"
        finally:
            source.close()
    except McapprogError as e:
        return f"failed: {e}"
    except Exception as e:  # noqa: BLE001 - as convert_episode: one line, whatever the library raised
        return f"failed: {job.source}: {type(e).__name__}: {e}"
    return "convert"


def open_source(job: Job) -> EpisodeSource:
    if job.kind == "lerobot":
        from mcaptools.lerobot_v3.reader import LeRobotEpisode

        return LeRobotEpisode(job.source, job.episode)
    from mcaptools.aloha_hdf5.reader import AlohaHdf5Episode

    return AlohaHdf5Episode(job.source)


def is_up_to_date(out: Path, fingerprint: str) -> bool:
    """A complete mcapprog episode recording the same source fingerprint and converter version."""
    if not out.is_file():
        return False
    from mcaptools.episode.reader import EpisodeReader

    try:
        info = EpisodeReader(out).info
    except EpisodeError:
        return False
    return info.source_fingerprint == fingerprint and info.converter_version == __version__


def _jpeg_blocks(source: EpisodeSource, camera: str, quality: int) -> Iterator[Sequence[JpegBytes]]:
    if source.jpeg_passthrough:
        yield from source.iter_jpeg(camera, BLOCK_FRAMES)
        return
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    out: list[bytes] = []
    for frames in source.iter_rgb(camera, RAW_READ_FRAMES):
        # Encoded as a viewer expects (cv2 takes BGR): true colours; imdecode gives BGR (docs/contract.md).
        out.extend(cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR), params)[1].tobytes() for f in frames)
        if len(out) >= BLOCK_FRAMES:
            yield out[:BLOCK_FRAMES]
            out = out[BLOCK_FRAMES:]
    if out:
        yield out


def _interleaved(gens: dict[str, Iterator[Sequence[JpegBytes]]]) -> Iterator[tuple[str, Sequence[JpegBytes]]]:
    """Round-robin blocks over cameras, so memory holds one block per camera at most."""
    live = dict(gens)
    while live:
        for cam in list(live):
            try:
                yield cam, next(live[cam])
            except StopIteration:
                del live[cam]


class _Threaded:
    """Runs a block generator in a thread, a few blocks ahead (PyAV decode and cv2 encode
    release the GIL, so the three camera streams of a video source decode concurrently)."""

    _END = object()

    def __init__(self, gen: Iterator[Sequence[JpegBytes]], ahead: int = 2) -> None:
        self._q: queue.Queue[object] = queue.Queue(maxsize=ahead)
        self._stop = threading.Event()
        self._gen = gen
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        try:
            for block in self._gen:
                while not self._stop.is_set():
                    try:
                        self._q.put(block, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
            self._q.put(self._END)
        except BaseException as e:  # handed to the consumer
            self._q.put(e)

    def __iter__(self) -> Iterator[Sequence[JpegBytes]]:
        return self

    def __next__(self) -> Sequence[JpegBytes]:
        item = self._q.get()
        if item is self._END:
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item  # type: ignore[return-value]

    def close(self) -> None:
        self._stop.set()
        self._t.join()


def _write_episode(writer: EpisodeWriter, source: EpisodeSource, signals: Signals, opts: ConvertOptions) -> None:
    counts = dict.fromkeys(source.cameras, 0)
    gens: dict[str, Iterator[Sequence[JpegBytes]]] = {
        c: _jpeg_blocks(source, c, opts.jpeg_quality) for c in source.cameras
    }
    threads: list[_Threaded] = []
    if getattr(source, "parallel_cameras", False):
        threads = [_Threaded(g) for g in gens.values()]
        gens = dict(zip(gens, threads))
    try:
        _write_images(writer, gens, counts)
    finally:
        for t in threads:
            t.close()
    for cam, n in counts.items():
        if n != source.frame_count:
            raise SourceError(source.path, f"camera {cam} has {n} frames, signals have {source.frame_count}")
    writer.write_signals(signals)


def _write_images(
    writer: EpisodeWriter, gens: dict[str, Iterator[Sequence[JpegBytes]]], counts: dict[str, int]
) -> None:
    for cam, block in _interleaved(gens):
        writer.write_images(cam, block)
        counts[cam] += len(block)


def _drop_cached(path: Path) -> None:
    """Drop the cached pages of an output about to be replaced. The rename would free them at
    the end; freed now, they are reused for the new file's pages (on a VM that hands freed
    memory back to the host, fresh pages cost a host fault each), and the episode takes half
    the page cache. The file itself is untouched until the rename."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def convert_episode(job: Job, opts: ConvertOptions) -> Result:
    """Convert one episode; every failure comes back as a failed Result with a one-line reason."""
    t0 = time.perf_counter()
    try:
        source = open_source(job)
        try:
            fp = source.fingerprint()
            if not opts.overwrite and is_up_to_date(job.out, fp):
                return Result(job, "skipped", frames=source.frame_count, bytes=job.out.stat().st_size)
            signals = source.signals()
            start = opts.start_time_ns if opts.start_time_ns is not None else source.default_start_ns()
            try:
                job.out.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ConvertError(job.out.parent, f"cannot create output folder: {e.strerror or e}") from e
            try:
                info = EpisodeInfo(
                    task=job.task,
                    source_path=str(Path(source.path).resolve()),
                    source_format=source.source_format,
                    source_fingerprint=fp,
                    source_episode=job.episode,
                    frame_count=source.frame_count,
                    start_time_ns=start,
                    image_digest="",  # filled in by the writer
                    converter_version=__version__,
                    cameras=tuple(source.cameras),
                    image_size=(source.image_size[0], source.image_size[1]),
                    jpeg_quality="passthrough" if source.jpeg_passthrough else str(opts.jpeg_quality),
                    derived=dict(signals.derived),
                    absent=signals.absent,
                )
                _drop_cached(job.out)
                with atomic_write(job.out) as f:
                    # Recorded JPEGs decode as RGB (the recorder's arrays went in unchanged): tagged
                    # for viewers, bytes kept; re-encoded frames went in as BGR (episode/colour.py).
                    passthrough = source.jpeg_passthrough
                    writer = EpisodeWriter(
                        f, start, source.cameras, color_order="RGB" if passthrough else "BGR", icc_tag=passthrough
                    )
                    _write_episode(writer, source, signals, opts)
                    writer.finish(info)
            except OSError as e:
                raise ConvertError(job.out, f"write failed: {e.strerror or e}") from e
        finally:
            source.close()
    except McapprogError as e:
        return Result(job, "failed", seconds=time.perf_counter() - t0, error=str(e))
    except Exception as e:  # a bug or an unexpected library error: still one line, still no file
        return Result(job, "failed", seconds=time.perf_counter() - t0, error=f"{job.source}: {type(e).__name__}: {e}")
    return Result(
        job, "converted", frames=source.frame_count, seconds=time.perf_counter() - t0, bytes=job.out.stat().st_size
    )


@dataclass
class Batch:
    results: list[Result] = field(default_factory=list)

    @property
    def failed(self) -> list[Result]:
        return [r for r in self.results if r.status == "failed"]


def _pool_context() -> BaseContext:
    """The worker pool's start method (mcaptools.workers: fork when safe, else forkserver)."""
    from mcaptools.workers import worker_context

    return worker_context(["mcaptools.convert"])


def convert_jobs(
    jobs: Sequence[Job],
    opts: ConvertOptions,
    *,
    workers: int = 1,
    keep_going: bool = False,
    on_result: Callable[[Result], None] | None = None,
) -> Batch:
    """Run jobs in-process (workers=1) or in a process pool, one episode per worker at a time."""
    for folder in {j.out.parent for j in jobs}:
        remove_stale_temps(folder)
    batch = Batch()

    def record(r: Result) -> bool:
        batch.results.append(r)
        if on_result:
            on_result(r)
        return r.status == "failed" and not keep_going

    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            if record(convert_episode(job, opts)):
                break
        return batch
    _convert_in_pool(jobs, opts, workers, record)
    return batch


# --- worker processes ---------------------------------------------------------------------------
# Each worker dies with the batch: PR_SET_PDEATHSIG (its parent, the CLI or the forkserver, dies)
# and a thread waiting on a pidfd of the CLI process (it dies, however). Either way, and on the
# SIGTERM the CLI sends when interrupted, the worker removes its temp file before it exits.
# Workers ignore SIGINT: a Ctrl-C reaches the CLI, which stops them all.

_SLOTS: Any = None  # shared array: pid of the worker running job slot i
_STOPPED_EXIT = 143
_STOP_GRACE_S = 3.0  # how long an interrupted batch waits for SIGTERMed workers before SIGKILL


def _stop_worker(*_: object) -> None:
    from mcaptools.atomic import remove_live_temps

    remove_live_temps()
    os._exit(_STOPPED_EXIT)


def _worker_init(parent_pid: int, slots: Any) -> None:
    import ctypes
    import select
    import signal

    global _SLOTS
    _SLOTS = slots
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    try:
        pidfd = os.pidfd_open(parent_pid)
    except ProcessLookupError:
        _stop_worker()
    except (OSError, AttributeError):
        return

    def watch() -> None:
        select.select([pidfd], [], [])  # readable once the CLI process has exited
        _stop_worker()

    threading.Thread(target=watch, name="mcapprog-parent-watch", daemon=True).start()


def _run_slot(slot: int, job: Job, opts: ConvertOptions) -> Result:
    _SLOTS[slot] = os.getpid()
    return convert_episode(job, opts)


def _signal_name(code: int | None) -> str:
    import signal

    if code is None:
        return "died"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-code).name}"
        return f"was killed by signal {-code}"
    return f"exited with status {code}"


def _convert_in_pool(jobs: Sequence[Job], opts: ConvertOptions, workers: int, record: Callable[[Result], bool]) -> None:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = _pool_context()
    slots = ctx.Array("i", len(jobs), lock=False)
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(), slots)
    )
    folders = {j.out.parent for j in jobs}
    procs: dict[int, Any] = {}  # pid → Process, kept to read exit codes after a worker died
    try:
        running: dict[Future[Result], int] = {}
        todo = list(range(len(jobs)))
        stop = False
        while (todo and not stop) or running:
            while todo and not stop and len(running) < workers:
                i = todo.pop(0)
                running[pool.submit(_run_slot, i, jobs[i], opts)] = i
            procs.update(getattr(pool, "_processes", None) or {})
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                i = running.pop(fut)
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    _report_lost(jobs, [i, *running.values()], slots, procs, pool, record)
                    return
                if record(result):
                    stop = True
    except KeyboardInterrupt:
        live = list(procs.values()) + list((getattr(pool, "_processes", None) or {}).values())
        for p in live:
            with contextlib.suppress(Exception):
                p.terminate()  # SIGTERM: the worker removes its temp file and exits
        # A worker stuck in C code that retries on EINTR (e.g. a library opening a FIFO or a hung
        # network file) never runs its handler; without this the pool's shutdown would wait on it.
        deadline = time.monotonic() + _STOP_GRACE_S
        for p in live:
            with contextlib.suppress(Exception):
                p.join(timeout=max(0.0, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()  # its temp file goes with remove_stale_temps below
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        for folder in folders:  # whatever a killed worker left (its process is gone now)
            remove_stale_temps(folder)


def _report_lost(
    jobs: Sequence[Job],
    in_flight: list[int],
    slots: Any,
    procs: dict[int, Any],
    pool: Any,
    record: Callable[[Result], bool],
) -> None:
    """A worker died (killed, out of memory): the pool is broken. The episode it was converting
    is reported as failed, one line; those stopped with it are left as not run."""
    pool.shutdown(wait=True, cancel_futures=True)
    codes = {}
    for pid, p in procs.items():
        with contextlib.suppress(Exception):
            p.join(timeout=5)
            codes[pid] = p.exitcode
    started = [i for i in in_flight if slots[i]]
    lost = [i for i in started if codes.get(slots[i]) not in (_STOPPED_EXIT, -15, 0)] or started or in_flight
    for i in lost:
        pid = slots[i]
        how = _signal_name(codes.get(pid))
        record(
            Result(
                jobs[i],
                "failed",
                error=f"{jobs[i].source}: worker process {pid} {how} while converting "
                f"episode {jobs[i].episode}; nothing written for it",
            )
        )


def convert_path(
    src: str | Path,
    out: str | Path,
    *,
    task: str | None = None,
    episodes: Container[int] | None = None,
    workers: int = 1,
    keep_going: bool = False,
    opts: ConvertOptions | None = None,
    on_result: Callable[[Result], None] | None = None,
    shard: Shard | None = None,
) -> Batch:
    """Library entry point: plan and convert. Raises McapprogError for batch-level problems."""
    out = Path(out)
    jobs = plan(Path(src), out, task=task, episodes=episodes, shard=shard)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConvertError(out, f"cannot create output folder: {e.strerror or e}") from e
    return convert_jobs(jobs, opts or ConvertOptions(), workers=workers, keep_going=keep_going, on_result=on_result)
