"""`mcapprog`: a thin Typer CLI over the library functions. Imports stay lazy for fast start-up."""

from __future__ import annotations

import contextlib
import os
import sys
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, TextIO

# numpy's OpenBLAS starts a thread per core that spins for ~0.1 s after import, taking the
# core a convert or annotate runs its I/O on; the CLI's numpy work is elementwise (torch keeps
# its own thread pool). Set before anything imports numpy; an explicit setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer  # noqa: E402

from mcaptools.errors import (  # noqa: E402
    MAX_CAUSE_CHARS,
    AnnotateError,
    Interrupted,
    OptionError,
    StdoutClosed,
    StdoutError,
    clip,
    user_errors,
)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    # inherited by every verb's context (click passes help_option_names down to sub-commands)
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Mobile ALOHA → MCAP, declarative progress annotation, and a multiview progress model.",
)
rules_app = typer.Typer(no_args_is_help=True, help="Work with rules files.")
app.add_typer(rules_app, name="rules")


def _print_version(value: bool) -> None:
    if value:
        from mcaptools import __version__

        print(f"mcapprog {__version__}")
        raise typer.Exit()


@app.callback()
def _app_options(
    version: Annotated[
        bool,
        typer.Option("--version", is_eager=True, callback=_print_version, help="Print the version and exit."),
    ] = False,
) -> None:
    pass


# --start-time bounds: the contract keeps start times far from 0 (Foxglove misbehaves there),
# and nanosecond log times must fit MCAP's uint64 for any episode length.
_START_MIN_S = 978_307_200  # 2001-01-01T00:00:00Z
_START_MAX_S = 4_102_444_800  # 2100-01-01T00:00:00Z


def _parse_start_time(value: str | None) -> int | None:
    if value is None:
        return None
    seconds: float | None = None
    try:
        seconds = float(value)
    except ValueError:
        try:
            seconds = datetime.fromisoformat(value).timestamp()
        except (ValueError, OverflowError, OSError):
            raise OptionError(
                None, f"bad --start-time {value!r}: give Unix seconds or an ISO time (2024-05-01T12:00:00+00:00)"
            ) from None
    if not (_START_MIN_S <= seconds <= _START_MAX_S):  # also false for NaN
        raise OptionError(
            None,
            f"bad --start-time {value!r}: must lie between 2001-01-01 and 2100-01-01 (Unix seconds {_START_MIN_S}..{_START_MAX_S})",
        )
    return int(round(seconds * 1e9))


@app.command()
@user_errors
def sample(
    out: Annotated[Path, typer.Option("--out", help="Folder to write the sample episodes into.")],
    count: Annotated[int, typer.Option(help="Number of episodes.")] = 6,
    task: Annotated[str, typer.Option(help="Task whose scene and signals to script.")] = "cabinet",
    fmt: Annotated[str, typer.Option("--format", help="hdf5 | lerobot")] = "hdf5",
    frames: Annotated[int | None, typer.Option(help="Frames per episode (default: a demo size per task).")] = None,
    raw: Annotated[bool, typer.Option("--raw", help="HDF5 with uncompressed (T,480,640,3) images.")] = False,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    no_end: Annotated[str, typer.Option("--no-end", help="Episodes whose end never occurs, e.g. 2,4.")] = "",
    variant: Annotated[
        str,
        typer.Option(help="HDF5 layout of another producer (docs/sources.md), e.g. truncated, static4, compress_data."),
    ] = "mobile",
    hard: Annotated[
        bool,
        typer.Option(
            "--hard",
            help="The learning benchmark's profile: action lengths spread 3.4×, per-episode cue pace, auto-exposure.",
        ),
    ] = False,
) -> None:
    """Write synthetic Mobile ALOHA episodes in the exact real layouts (the embedded default data)."""
    from mcaptools.sample.generate import generate

    if fmt not in ("hdf5", "lerobot"):
        raise OptionError(None, f"bad --format {fmt!r}: hdf5 or lerobot")
    try:
        no_end_eps = [int(x) for x in no_end.split(",") if x.strip()]
    except ValueError:
        raise OptionError(None, f"bad --no-end {no_end!r}: comma-separated episode numbers") from None
    s = generate(
        out,
        count=count,
        task=task,
        fmt=fmt,
        frames=frames,
        raw_images=raw,
        seed=seed,
        no_end_episodes=no_end_eps,
        variant=variant,
        hard=hard,
    )
    print(f"wrote {len(s.episodes)} {fmt} {task} episodes to {out}")


@app.command()
@user_errors
def convert(
    src: Annotated[Path, typer.Argument(help="episode_*.hdf5 folder, one HDF5 file, or a LeRobot v3.0 dataset root.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder: OUT/<task>/episode_<N>.mcap.")],
    task: Annotated[str | None, typer.Option(help="Task id (inferred from e.g. aloha_mobile_cabinet).")] = None,
    episodes: Annotated[str | None, typer.Option(help="Episodes to convert, e.g. 0-9,12.")] = None,
    workers: Annotated[int, typer.Option(help="Processes, one episode at a time each.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Convert again even if up to date.")] = False,
    keep_going: Annotated[bool, typer.Option(help="Go on after a failed episode (exit code stays non-zero).")] = False,
    jpeg_quality: Annotated[int, typer.Option(help="cv2 JPEG quality for raw and video frames.")] = 90,
    start_time: Annotated[
        str | None, typer.Option(help="Episode start time (Unix s or ISO); default from the file.")
    ] = None,
    shard: Annotated[
        str | None, typer.Option(help="K/N: only the episodes whose index is K mod N (job array task K of N).")
    ] = None,
    plan_only: Annotated[
        bool, typer.Option("--plan", help="List what this (shard's) run would do; write nothing.")
    ] = False,
) -> None:
    """Convert Mobile ALOHA episodes to one Foxglove-ready MCAP per episode."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from mcaptools.convert import ConvertOptions, convert_jobs, job_status, parse_episodes, parse_shard, plan

    if not 1 <= jpeg_quality <= 100:
        raise OptionError(None, f"bad --jpeg-quality {jpeg_quality}: 1..100")
    if workers < 1:
        raise OptionError(None, f"bad --workers {workers}: at least 1")
    start_ns = _parse_start_time(start_time)
    eps = parse_episodes(episodes) if episodes is not None else None
    part = parse_shard(shard) if shard is not None else None
    jobs = plan(src, out, task=task, episodes=eps, shard=part)
    opts = ConvertOptions(jpeg_quality=jpeg_quality, start_time_ns=start_ns, overwrite=overwrite)
    if plan_only:
        plan_table = Table(title=f"mcapprog convert --plan{f' --shard {part}' if part else ''}")
        for col in ("episode", "source", "output", "would"):
            plan_table.add_column(col)
        verdicts = [job_status(j, opts) for j in jobs]
        for j, v in zip(jobs, verdicts):
            plan_table.add_row(str(j.episode), str(j.source), str(j.out), v)
        Console(width=200).print(plan_table)
        n_conv, n_skip = verdicts.count("convert"), verdicts.count("skip")
        print(f"{n_conv} to convert, {n_skip} up to date, {len(jobs) - n_conv - n_skip} unreadable")
        unreadable = [v for v in verdicts if v not in ("convert", "skip")]
        for v in unreadable:  # as a run's failures: one line each, exit 1 (the run would fail them)
            print(f"error: {v.removeprefix('failed: ')}", file=sys.stderr)
        if unreadable:
            raise typer.Exit(1)
        return
    err = Console(stderr=True)
    # auto_refresh off: no refresh thread, so the worker pool may use fork (see workers.worker_context)
    with Progress(
        TextColumn("convert"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        auto_refresh=False,
        transient=True,
    ) as bar:
        tid = bar.add_task("convert", total=len(jobs))

        def on_result(r: object) -> None:
            bar.advance(tid)
            bar.refresh()

        bar.refresh()
        try:
            batch = convert_jobs(jobs, opts, workers=workers, keep_going=keep_going, on_result=on_result)
        except KeyboardInterrupt:
            bar.stop()
            raise Interrupted(
                None, "interrupted: the batch stopped; finished episodes are kept, nothing half-written"
            ) from None
    table = Table(title="mcapprog convert")
    for col in ("episode", "status", "frames", "seconds", "MB", "output / reason"):
        table.add_column(col)
    for r in batch.results:
        table.add_row(
            str(r.job.episode),
            r.status,
            str(r.frames),
            f"{r.seconds:.2f}",
            f"{r.bytes / 1e6:.1f}",
            r.error or str(r.job.out),
        )
    Console().print(table)
    n_conv = sum(r.status == "converted" for r in batch.results)
    n_skip = sum(r.status == "skipped" for r in batch.results)
    print(f"{n_conv} converted, {n_skip} skipped, {len(batch.failed)} failed, {len(jobs) - len(batch.results)} not run")
    for r in batch.failed:
        print(f"error: {r.error}", file=sys.stderr)
    if batch.failed:
        raise typer.Exit(1)


@app.command()
@user_errors
def inspect(
    path: Annotated[Path, typer.Argument(help="An episode MCAP or a folder of them.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
) -> None:
    """Topics, schemas, message counts, duration, metadata, derived signals, annotation status."""
    import json

    from rich.console import Console
    from rich.table import Table

    from mcaptools.inspect import describe, episode_files

    infos = [describe(p) for p in episode_files(path)]
    if as_json:
        print(json.dumps(infos if path.is_dir() else infos[0], indent=2))
        return
    console = Console()
    for d in infos:
        t = Table(title=f"{d['file']}  ({d['bytes'] / 1e6:.1f} MB, {d['duration_s']} s)")
        for col in ("topic", "schema", "encoding", "messages"):
            t.add_column(col)
        for tp in d["topics"]:
            t.add_row(tp["topic"], tp["schema"], tp["encoding"], str(tp["messages"]))
        console.print(t)
        m = d["metadata"]
        console.print(
            f"task={m['task']} episode={m['source_episode']} frames={m['frame_count']} format={m['source_format']} "
            f"cameras={m['cameras']} digest={m['image_digest']}"
        )
        if d["derived"]:
            console.print(f"derived: {d['derived']}")
        if d["absent"]:
            console.print(f"absent: {', '.join(d['absent'])}")
        a = d["annotation"]
        if a["annotated"]:
            console.print(
                f"annotated: frames {a['start_frame']}–{a['end_frame']} "
                f"({a['start_time_s']:.2f}–{a['end_time_s']:.2f} s); start from {a['start_source']}; end from {a['end_source']}"
            )
        else:
            console.print("annotated: no")


@app.command()
@user_errors
def annotate(
    src: Annotated[list[Path], typer.Argument(help="Episode MCAPs or folders of them.")],
    rules_arg: Annotated[
        str,
        typer.Option(
            "--rules",
            help="The name of shipped rules (mcapprog rules list), e.g. cabinet, or a rules file (a path with / or .toml).",
        ),
    ],
    overrides: Annotated[
        Path | None,
        typer.Option(help="Overrides file (default: <rules>.overrides.toml beside the rules, if present)."),
    ] = None,
    dry_run: Annotated[bool, typer.Option(help="Detect and report; write nothing into the MCAPs.")] = False,
    keep_going: Annotated[bool, typer.Option(help="Go on after a failed episode (exit code stays non-zero).")] = False,
    report: Annotated[Path | None, typer.Option(help="Write the table as CSV.")] = None,
    plot: Annotated[
        Path | None, typer.Option(help="Folder for one PNG per episode: signals, thresholds, boundaries.")
    ] = None,
) -> None:
    """Find each episode's start and end with declarative rules (+ overrides); write progress channels."""
    from rich.console import Console
    from rich.table import Table

    from mcaptools.annotate import annotate as run
    from mcaptools.annotate import write_report
    from mcaptools.atomic import check_output_file
    from mcaptools.rules.shipped import find_rules

    if report is not None:
        check_output_file(report, "--report", AnnotateError)
    rules = find_rules(rules_arg)
    results = run(
        src if len(src) > 1 else src[0],
        rules,
        overrides_path=overrides,
        dry_run=dry_run,
        keep_going=keep_going,
        plot_dir=plot,
    )
    table = Table(title=f"mcapprog annotate --rules {rules}" + ("  (dry run)" if dry_run else ""))
    for col in ("episode", "t_S", "t_E", "duration", "start from", "end from", "status"):
        table.add_column(col)
    for r in results:
        row = r.row()
        seg = r.segment
        table.add_row(
            str(row["episode"]) or r.path.name,
            f"{seg.start_frame} ({seg.start_time_s:.2f} s)" if seg else "",
            f"{seg.end_frame} ({seg.end_time_s:.2f} s)" if seg else "",
            f"{row['duration_s']} s" if seg else "",
            seg.start_source if seg else "",
            seg.end_source if seg else "",
            r.status,
        )
    Console(width=160).print(table)
    if report is not None:
        try:
            write_report(results, report)
        except OSError as e:
            raise AnnotateError(report, f"cannot write the report: {e.strerror or e}") from None
        print(f"report: {report}")
    failed = [r for r in results if r.failed]
    for r in failed:
        print(f"error: {r.error or f'{r.path}: {r.status}'}", file=sys.stderr)
    if failed:
        raise typer.Exit(1)


@rules_app.command("check")
@user_errors
def rules_check(
    path: Annotated[str, typer.Argument(help="A shipped rules name, or a rules file (a path with / or .toml).")],
) -> None:
    """Validate a rules file without touching any data."""
    from mcaptools.rules import load_rules
    from mcaptools.rules.shipped import find_rules

    r = load_rules(find_rules(path))  # every check of the language; nothing reads an episode
    print(r.describe())
    print(f"{path}: ok")


@rules_app.command("list")
@user_errors
def rules_list() -> None:
    """The shipped rules: name (for --rules NAME), file, description."""
    from mcaptools.rules import load_rules
    from mcaptools.rules.shipped import shipped_rules

    for name, path in shipped_rules().items():
        print(f"{name}\t{path}\t{load_rules(path).description}")


@rules_app.command("show")
@user_errors
def rules_show(
    name: Annotated[str, typer.Argument(help="A shipped rules name, e.g. cabinet (see mcapprog rules list).")],
) -> None:
    """Print a shipped rules file (copy it to start your own)."""
    from mcaptools.errors import RulesError
    from mcaptools.rules.shipped import shipped_rules

    shipped = shipped_rules()
    path = shipped.get(name.removesuffix(".toml"))
    if path is None:
        raise RulesError(None, f"no shipped rules {name!r} (shipped: {', '.join(shipped)})")
    print(path.read_text(), end="")


def _register_model_commands() -> None:
    """The progress model's verbs live in progress_model.cli (torch is imported lazily there)."""
    from progress_model import cli as model_cli

    model_cli.register(app)


_register_model_commands()


def _register_export_commands() -> None:
    """`layout` and `export` live in mcaptools.cli_extra."""
    from mcaptools import cli_extra

    cli_extra.register(app)


_register_export_commands()


class _GuardedStdout:
    """sys.stdout while a verb runs: a write or flush that fails (a full disk, /dev/full, a closed
    pipe) is a StdoutError, one line; what stdout still buffers then goes to /dev/null, so that
    the interpreter's flush at exit fails no second time ("Exception ignored …")."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def _failed(self, e: OSError) -> StdoutError:
        with contextlib.suppress(OSError, ValueError, AttributeError):  # a test's StringIO has no fd
            os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())
        closed = isinstance(e, BrokenPipeError)
        return (StdoutClosed if closed else StdoutError)("<stdout>", f"cannot write: {e.strerror or e}")

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except OSError as e:
            raise self._failed(e) from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError as e:
            raise self._failed(e) from None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def main(argv: list[str] | None = None, prog_name: str = "mcapprog") -> None:
    """Run the CLI. Usage errors (a missing option, a bad value) are one line like every other
    error, `error: mcapprog convert: Missing option '--out'.`, exit code 2; no help box."""
    try:  # typer ≥ 0.26 vendors click
        from typer._click import exceptions as click
    except ImportError:  # pragma: no cover - older typer on the real click
        from click import exceptions as click  # type: ignore[no-redef]

    stdout = sys.stdout
    sys.stdout = _GuardedStdout(stdout)
    try:
        rv = app(args=argv, prog_name=prog_name, standalone_mode=False)
        sys.stdout.flush()  # a full stdout fails here, not in the interpreter's exit
    except StdoutError as e:  # a write outside a verb's user_errors (the flush above, help, usage)
        if not e.quiet:
            print(f"error: {e}", file=sys.stderr)
        raise SystemExit(e.exit_code) from None
    except click.NoArgsIsHelpError as e:  # bare `mcapprog` / `mcapprog rules`: the help
        e.show()
        raise SystemExit(e.exit_code) from None
    except click.ClickException as e:
        ctx = getattr(e, "ctx", None)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        hint = f" (see {ctx.command_path} --help)" if isinstance(e, click.UsageError) and ctx is not None else ""
        message = clip(" ".join(e.format_message().split()), MAX_CAUSE_CHARS)  # a value may be 128 KiB
        print(f"error: {where}{message}{hint}", file=sys.stderr)
        raise SystemExit(e.exit_code) from None
    except typer.Abort:
        print("error: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        sys.stdout = stdout
    raise SystemExit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()
