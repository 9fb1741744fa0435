"""CLI verbs of the progress model, as plain Typer-annotated functions.

The main app registers them (`app.command("train")(progress_model.cli.train)`, …);
`python -m progress_model` runs them standalone. torch is imported inside the
function bodies so that `--help` stays fast. Every user error is one line on
stderr and exit code 1.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

DEFAULT_CAMERAS = "cam_high,cam_left_wrist,cam_right_wrist"
DEFAULT_EPOCHS = 30
DEFAULT_LR = 1e-4


def _guard[T](fn: Callable[[], T]) -> T:
    """Run `fn`; an mcapprog error becomes one line on stderr and exit code 1."""
    from mcaptools.errors import McapprogError

    try:
        return fn()
    except McapprogError as e:
        print(f"error: {e}", file=sys.stderr)
        raise typer.Exit(1) from None


def _cameras(text: str) -> list[str]:
    from mcaptools.errors import ModelError

    cams = [c.strip() for c in text.split(",") if c.strip()]
    if not cams:
        raise ModelError(None, "--cameras is empty")
    twice = sorted({c for c in cams if cams.count(c) > 1})
    if twice:
        raise ModelError(None, f"bad --cameras {text!r}: {', '.join(twice)} given twice")
    return cams


def train(
    data: Annotated[list[Path] | None, typer.Option("--data", help="Folder(s) or .mcap file(s) of annotated episodes (repeatable).")] = None,
    run_dir: Annotated[Path, typer.Option("--run-dir", help="Where the run is written.")] = Path("runs/progress"),
    resume: Annotated[Path | None, typer.Option("--resume", help="Continue this run directory exactly (its config; --epochs/--lr may change).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run directory.")] = False,
    backbone: Annotated[str, typer.Option(help="tiny | resnet18 | resnet152 | mobilenet_v2 | vit_b_16")] = "mobilenet_v2",
    cameras: Annotated[str, typer.Option(help="Comma-separated views, e.g. cam_high,cam_left_wrist.")] = DEFAULT_CAMERAS,
    weights: Annotated[str, typer.Option(help="imagenet | none | PATH to a state dict (.pth/.pt/.safetensors).")] = "imagenet",
    input_size: Annotated[int, typer.Option(help="Square input side; 0 = the backbone's default.")] = 0,
    finetune: Annotated[bool, typer.Option("--finetune", help="Train the backbone too (default frozen).")] = False,
    dropout: float = 0.5,
    output: Annotated[str, typer.Option(help="sigmoid | clamp")] = "sigmoid",
    epochs: Annotated[int | None, typer.Option(help=f"Epochs [default: {DEFAULT_EPOCHS}].")] = None,
    batch_size: int = 8,
    samples_per_episode: Annotated[int, typer.Option(help="Training sequences per episode per epoch.")] = 1,
    lr: Annotated[float | None, typer.Option(help=f"Adam learning rate [default: {DEFAULT_LR:g}].")] = None,
    beta1: float = 0.9,
    beta2: float = 0.999,
    weight_decay: float = 0.0,
    segments: Annotated[bool, typer.Option("--segments/--no-segments", help="Random sub-sequences (labels of the whole video).")] = True,
    segment_prob: float = 0.5,
    min_segment: int = 16,
    vfr: Annotated[bool, typer.Option("--vfr/--no-vfr", help="Variable frame rate: parts subsampled at random strides.")] = True,
    vfr_max_parts: int = 4,
    vfr_max_stride: int = 10,
    base_stride: int = 1,
    max_len: Annotated[int, typer.Option(help="Cap on training sequence length (0 = none).")] = 0,
    split_file: Annotated[Path | None, typer.Option(help="JSON split {train,val,test} to use instead of a seeded one.")] = None,
    val_fraction: float = 0.15,
    test_fraction: float = 0.2,
    seed: int = 0,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "auto",
    num_workers: int = 2,
    cache: Annotated[bool, typer.Option("--cache/--no-cache", help="Frozen backbone: train the head from the feature cache.")] = True,
    cache_dir: Annotated[Path | None, typer.Option(help="Feature cache folder [default: $REPO/.cache/features].")] = None,
    precision: Annotated[str, typer.Option(help="Feature extraction: auto | bf16 | fp32.")] = "auto",
    extract_batch: int = 32,
    eval_at_end: Annotated[bool, typer.Option("--eval/--no-eval", help="Evaluate the test split at the end.")] = True,
    audit: Annotated[bool, typer.Option("--audit/--no-audit", help="Shortcut audit in the evaluation.")] = True,
    plot_episodes: int = 3,
) -> None:
    """Train the multiview progress model on annotated MCAP episodes."""

    def go() -> None:
        from progress_model.train import TrainConfig
        from progress_model.train import train as run_training

        if resume is not None:
            overrides: dict[str, Any] = {}
            if epochs is not None:
                overrides["epochs"] = epochs
            if lr is not None:
                overrides["lr"] = lr
            run_training(TrainConfig(run_dir=str(resume)), resume=True, overrides=overrides)
            return
        cfg = TrainConfig(
            data=[str(p) for p in data or []], run_dir=str(run_dir), backbone=backbone, cameras=_cameras(cameras),
            weights=weights, input_size=input_size, finetune=finetune, dropout=dropout, output=output,
            epochs=epochs if epochs is not None else DEFAULT_EPOCHS, batch_size=batch_size,
            samples_per_episode=samples_per_episode, lr=lr if lr is not None else DEFAULT_LR, beta1=beta1, beta2=beta2,
            weight_decay=weight_decay, segments=segments, segment_prob=segment_prob, min_segment=min_segment, vfr=vfr,
            vfr_max_parts=vfr_max_parts, vfr_max_stride=vfr_max_stride, base_stride=base_stride, max_len=max_len,
            split_file=str(split_file) if split_file else None, val_fraction=val_fraction, test_fraction=test_fraction,
            seed=seed, device=device, num_workers=num_workers, cache=cache, cache_dir=str(cache_dir) if cache_dir else None,
            precision=precision, extract_batch=extract_batch, eval_at_end=eval_at_end, audit=audit,
            plot_episodes=plot_episodes,
        )
        run_training(cfg, overwrite=overwrite)

    _guard(go)


def evaluate(
    run_dirs: Annotated[list[Path], typer.Argument(help="One or more run directories (compared side by side).")],
    out: Annotated[Path | None, typer.Option(help="Output folder [default: RUN/eval for one run, ./progress-eval for several].")] = None,
    data: Annotated[list[Path] | None, typer.Option("--data", help="Evaluate on these episodes instead of the first run's test split.")] = None,
    cache_dir: Annotated[Path | None, typer.Option(help="Feature cache folder.")] = None,
    device: str = "auto",
    audit: Annotated[bool, typer.Option("--audit/--no-audit")] = True,
    plot_episodes: int = 3,
    checkpoint: Annotated[str, typer.Option(help="best.pt | last.pt")] = "best.pt",
    num_workers: int = 0,
) -> None:
    """Evaluate runs and the baselines: MAE per quartile, whole, per action, VOC, shortcut audit."""

    def go() -> None:
        from progress_model.evaluate import evaluate_runs, markdown_table, quartile_table

        from mcaptools.atomic import check_output_dir
        from mcaptools.errors import ModelError

        target = out or (run_dirs[0] / "eval" if len(run_dirs) == 1 else Path("progress-eval"))
        check_output_dir(target, "--out", ModelError)
        res = evaluate_runs(
            run_dirs, target, data=data, cache_dir=cache_dir, device=device, audit=audit,
            plot_episodes=plot_episodes, num_workers=num_workers, checkpoint=checkpoint,
        )
        print(markdown_table(*quartile_table(res["summaries"])), end="")
        print(f"tables, plots and results.json in {target}")

    _guard(go)


def predict(
    run_dir: Annotated[Path, typer.Argument(help="A trained run directory.")],
    episodes: Annotated[list[Path], typer.Argument(help="Episode files or folders of .mcap files.")],
    checkpoint: Annotated[str, typer.Option(help="best.pt | last.pt")] = "best.pt",
    device: str = "auto",
    write: Annotated[bool, typer.Option("--write/--dry-run", help="Write /progress/predicted into each episode.")] = True,
) -> None:
    """Predict progress for every frame of recorded episodes and write the predicted channel."""

    def go() -> None:
        from progress_model.predict import predict_episodes

        files: list[Path] = []
        for p in episodes:
            files += sorted(f for f in p.rglob("*.mcap") if not f.name.startswith(".")) if p.is_dir() else [p]
        for r in predict_episodes(run_dir, files, checkpoint=checkpoint, device=device, write=write):
            mae = f"  MAE in action {r['mae_action']:.2f}%" if "mae_action" in r else ""
            print(f"{r['path']}: {r['frames']} frames, {r['ms_per_frame']:.2f} ms/frame{mae}")

    _guard(go)


def cache_info(
    cache_dir: Annotated[Path | None, typer.Option(help="Feature cache folder [default: $REPO/.cache/features].")] = None,
) -> None:
    """Size of the frozen-backbone feature cache."""
    from progress_model.cache import cache_report, human_bytes

    rep = cache_report(cache_dir)
    print(f"{rep['path']}: {rep['entries']} entries, {rep['frames']} frames, {human_bytes(rep['bytes'])}")
    for name, b in sorted(rep["by_backbone"].items()):
        print(f"  {name}: {b['entries']} entries, {b['frames']} frames, {human_bytes(b['bytes'])}")


def cache_clear(
    cache_dir: Annotated[Path | None, typer.Option(help="Feature cache folder [default: $REPO/.cache/features].")] = None,
) -> None:
    """Delete every entry of the feature cache."""
    from progress_model.cache import clear_cache, default_cache_dir, human_bytes

    freed = clear_cache(cache_dir)
    print(f"cleared {cache_dir or default_cache_dir()}: {human_bytes(freed)} freed")


def make_app() -> typer.Typer:
    """A standalone app with the five verbs (the main mcapprog app registers them itself)."""
    app = typer.Typer(add_completion=False, no_args_is_help=True, help="Multiview progress model.")
    app.command("train")(train)
    app.command("evaluate")(evaluate)
    app.command("predict")(predict)
    app.command("cache-info")(cache_info)
    app.command("cache-clear")(cache_clear)
    return app
