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

from mcaptools import __version__
from mcaptools.aloha_hdf5 import episodes as aloha_hdf5
from mcaptools.atomic import atomic_write, remove_stale_temps
from mcaptools.contract import EpisodeInfo, Signals
from mcaptools.episode.writer import EpisodeWriter
from mcaptools.errors import ConvertError, EpisodeError, McapprogError, SourceError
from mcaptools.lerobot_v3 import episodes as lerobot_v3
from mcaptools.sources import EpisodeFormat, EpisodeSource, FoundEpisode, JpegBytes, task_from_path
from mcaptools.workers import run_pool

DEFAULT_JPEG_QUALITY = 90
BLOCK_FRAMES = 64  # frames per image chunk: ~2–6 MB chunks, bounded memory
RAW_READ_FRAMES = 16  # raw frames decoded or read per call (~15 MB of 480×640×3 per camera)
_TASK_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")
# The source formats, asked in this order which one a path is: a LeRobot root first (a dataset
# folder with stray episode_*.hdf5 files is still the dataset); the HDF5 format takes any file.
FORMATS: tuple[EpisodeFormat, ...] = (lerobot_v3, aloha_hdf5)


@dataclass(frozen=True)
class ConvertOptions:
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    start_time_ns: int | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class Job:
    """One episode to convert, as its format found it (an HDF5 file, or an episode of a LeRobot
    dataset), and where its MCAP goes."""

    found: FoundEpisode
    out: Path
    task: str

    @property
    def source(self) -> Path:
        """The episode's file, or the dataset root holding it."""
        return self.found.path

    @property
    def episode(self) -> int:
        return self.found.index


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
        for source_file in j.found.inputs:
            with contextlib.suppress(OSError):
                st = os.stat(source_file)
                inputs[(st.st_dev, st.st_ino)] = source_file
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


def find_episodes(src: Path) -> Sequence[FoundEpisode]:
    """The episodes under `src`, found by the first format it is (FORMATS)."""
    for fmt in FORMATS:
        found = fmt.find_episodes(src)
        if found is not None:
            return found
    raise SourceError(src, "no episode_*.hdf5 files and no LeRobot meta/info.json")


def plan(
    src: Path, out: Path, *, task: str | None = None, episodes: Container[int] | None = None, shard: Shard | None = None
) -> list[Job]:
    """The episodes under `src` (HDF5 file, folder of episode_*.hdf5, or LeRobot root); with
    `shard`, only that shard's (possibly none: a job array may have more tasks than episodes)."""
    src = Path(src)
    if not src.exists():
        raise SourceError(src, "no such file or folder")
    if out.exists() and not out.is_dir():
        raise ConvertError(out, "output path exists and is not a folder")
    task = task or task_from_path(src)
    if task is None:
        raise ConvertError(src, "cannot infer the task from the path; pass --task (e.g. --task cabinet)")
    check_task(task)
    jobs = [Job(ep, out / task / f"episode_{ep.index}.mcap", task) for ep in find_episodes(src)]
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
        source = job.found.open()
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
        source = job.found.open()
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


def _convert_in_pool(jobs: Sequence[Job], opts: ConvertOptions, workers: int, record: Callable[[Result], bool]) -> None:
    """The jobs in mcaptools.workers' supervised pool; an episode whose worker died is one failed
    line, and the temp files of killed workers are removed at the end."""

    def lost(i: int, how: str) -> None:
        job = jobs[i]
        record(
            Result(
                job,
                "failed",
                error=f"{job.source}: {how} while converting episode {job.episode}; nothing written for it",
            )
        )

    def cleanup() -> None:
        for folder in {j.out.parent for j in jobs}:  # whatever a killed worker left (its process is gone now)
            remove_stale_temps(folder)

    run_pool(
        convert_episode,
        [(j, opts) for j in jobs],
        workers,
        preload=["mcaptools.convert"],
        on_done=lambda _, result: record(result),
        on_lost=lost,
        cleanup=cleanup,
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
