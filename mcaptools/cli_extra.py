"""`mcapprog layout` and `mcapprog export …`: handing episodes to the user's tools (Foxglove, LeRobot)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from mcaptools.errors import OptionError, user_errors

export_app = typer.Typer(no_args_is_help=True, help="Export labels to other tools' formats.")


@user_errors
def layout(
    file: Annotated[Path | None, typer.Argument(help="An episode MCAP: use its cameras (and base, if any).")] = None,
    cameras: Annotated[str | None, typer.Option(help="Comma-separated cameras, e.g. cam_high,cam_left_wrist.")] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Write the layout to this file, atomically (a full disk leaves the old file)."),
    ] = None,
) -> None:
    """Print a Foxglove layout (Import layout… in Foxglove) for mcapprog episodes: `mcapprog layout --out layout.json`."""
    from mcaptools import contract
    from mcaptools.atomic import atomic_write, check_output_file
    from mcaptools.errors import ExportError
    from mcaptools.foxglove_layout import build_layout

    if out is not None:
        check_output_file(out, "--out", ExportError)

    cams: tuple[str, ...] = contract.CAMERAS
    base = True
    if file is not None:
        from mcaptools.episode.reader import EpisodeReader

        with EpisodeReader(file) as r:
            cams, base = tuple(r.info.cameras), r.info.has_base
    if cameras is not None:
        cams = tuple(c.strip() for c in cameras.split(",") if c.strip())
        if not cams or not all(c.replace("_", "").isalnum() for c in cams):
            raise OptionError(
                None, f"bad --cameras {cameras!r}: comma-separated camera names, e.g. cam_high,cam_left_wrist"
            )
    text = json.dumps(build_layout(cams, base=base), indent=1) + "\n"
    if out is None:
        print(text, end="")
        return
    try:
        with atomic_write(out) as f:
            f.write(text.encode())
    except OSError as e:
        raise ExportError(out, f"cannot write the layout: {e.strerror or e}") from None
    print(f"wrote {out}")


@export_app.command("lerobot")
@user_errors
def export_lerobot(
    dataset_root: Annotated[
        Path,
        typer.Argument(
            help="The LeRobot v3.0 dataset root the MCAPs were converted from; with --create, a new folder."
        ),
    ],
    src: Annotated[
        list[Path],
        typer.Option("--from", help="Annotated episode MCAPs: a folder of them or files (repeatable)."),
    ],
    predicted: Annotated[
        bool, typer.Option(help="Export /progress/predicted (predict) instead of the rules' /progress.")
    ] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing sarm_progress.parquet.")] = False,
    create: Annotated[
        bool,
        typer.Option(
            help="Create a new LeRobot dataset at DATASET_ROOT from the MCAPs (e.g. of HDF5 recordings), progress file included."
        ),
    ] = False,
    repo_id: Annotated[
        str | None, typer.Option(help="With --create: the dataset's repo id (default local/<folder name>).")
    ] = None,
) -> None:
    """Write DATASET_ROOT/sarm_progress.parquet: per-frame progress for lerobot's RA-BC sample weighting;
    with --create, a new LeRobot dataset with it from the MCAPs (e.g. of HDF5 recordings)."""
    from mcaptools.export_lerobot import create_dataset, export_progress

    if create and overwrite:
        raise OptionError(dataset_root, "--create writes a new dataset and never overwrites; drop --overwrite")
    if repo_id is not None and not create:
        raise OptionError(dataset_root, "--repo-id applies with --create only (an existing dataset keeps its own)")
    if create:
        from mcaptools.bars import stderr_bar

        with stderr_bar("export lerobot: episodes") as bar:
            made = create_dataset(dataset_root, src, repo_id=repo_id, predicted=predicted, on_episode=bar.update)
        per = made.seconds / max(made.episodes, 1)
        print(
            f"created {made.root}: {made.episodes} episodes, {made.frames} frames ({', '.join(made.features)}) "
            f"with sarm_progress.parquet from {made.topic}; {made.seconds:.1f} s ({per:.1f} s/episode)"
        )
        print(f"load it with LeRobotDataset({made.repo_id!r}, root={str(made.root.resolve())!r})")
        return
    done = export_progress(dataset_root, src, predicted=predicted, overwrite=overwrite)
    print(f"wrote {done.path}: {done.frames} frames of {done.episodes} episodes from {done.topic}")


def register(app: typer.Typer) -> None:
    app.command("layout")(layout)
    app.add_typer(export_app, name="export")
