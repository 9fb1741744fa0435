"""`mcapprog layout` and `mcapprog export …`: handing episodes to the user's tools (Foxglove, LeRobot)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from mcaptools.errors import OptionError, user_errors

export_app = typer.Typer(no_args_is_help=True, help="Export labels to other tools' formats.")


@user_errors
def layout(
    file: Annotated[Optional[Path], typer.Argument(help="An episode MCAP: use its cameras (and base, if any).")] = None,
    cameras: Annotated[Optional[str], typer.Option(help="Comma-separated cameras, e.g. cam_high,cam_left_wrist.")] = None,
) -> None:
    """Print a Foxglove layout (Import layout… in Foxglove) for mcapprog episodes: `mcapprog layout > layout.json`."""
    from mcaptools import contract
    from mcaptools.foxglove_layout import build_layout

    cams: tuple[str, ...] = contract.CAMERAS
    base = True
    if file is not None:
        from mcaptools.episode.reader import EpisodeReader

        with EpisodeReader(file) as r:
            cams, base = tuple(r.info.cameras), r.info.has_base
    if cameras is not None:
        cams = tuple(c.strip() for c in cameras.split(",") if c.strip())
        if not cams or not all(c.replace("_", "").isalnum() for c in cams):
            raise OptionError(None, f"bad --cameras {cameras!r}: comma-separated camera names, e.g. cam_high,cam_left_wrist")
    print(json.dumps(build_layout(cams, base=base), indent=1))


@export_app.command("lerobot")
@user_errors
def export_lerobot(
    dataset_root: Annotated[Path, typer.Argument(help="The LeRobot v3.0 dataset root the MCAPs were converted from.")],
    src: Annotated[Path, typer.Option("--from", help="Folder of the annotated episode MCAPs.")],
    predicted: Annotated[bool, typer.Option(help="Export /progress/predicted (predict) instead of the rules' /progress.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing sarm_progress.parquet.")] = False,
) -> None:
    """Write DATASET_ROOT/sarm_progress.parquet: per-frame progress for lerobot's RA-BC sample weighting."""
    from mcaptools.export_lerobot import export_progress

    done = export_progress(dataset_root, src, predicted=predicted, overwrite=overwrite)
    print(f"wrote {done.path}: {done.frames} frames of {done.episodes} episodes from {done.topic}")


def register(app: typer.Typer) -> None:
    app.command("layout")(layout)
    app.add_typer(export_app, name="export")
