"""CLI verbs of the progress model, as plain Typer-annotated functions.

`register(app)` adds them to the one `mcapprog` app (mcaptools/cli.py), which
`python -m progress_model` runs too. torch is imported inside the function
bodies so that `--help` stays fast. Every user error is one line on stderr and
exit code 1 (`mcaptools.errors.user_errors`).
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from mcaptools.errors import user_errors
from progress_model.config import INPUT_NOISE, RESUMABLE

CacheDirOption = Annotated[
    Path | None,
    typer.Option(
        help="Feature cache folder (default: $MCAPPROG_CACHE_DIR, else the user cache dir's mcapprog/features)."
    ),
]

DeviceOption = Annotated[str, typer.Option(help="auto (cuda if there is one, else cpu) | cpu | cuda")]


def _cameras(text: str) -> list[str]:
    from progress_model.errors import ModelError

    cams = [c.strip() for c in text.split(",") if c.strip()]
    if not cams:
        raise ModelError(None, "--cameras is empty")
    twice = sorted({c for c in cams if cams.count(c) > 1})
    if twice:
        raise ModelError(None, f"bad --cameras {text!r}: {', '.join(twice)} given twice")
    return cams


def _option(f: dataclasses.Field[Any]) -> tuple[Any, Any]:
    """(annotation, default) of the CLI option for a knob (`TrainConfig.options()`)."""
    help_text = f.metadata.get("help", "")
    default: Any = f.default
    factory = f.default_factory
    if default is dataclasses.MISSING and callable(factory):
        default = factory()
    name = "--" + f.name.replace("_", "-")
    if f.name == "data":  # repeatable
        return Annotated[list[Path] | None, typer.Option("--data", help=help_text)], None
    if f.name == "cameras":  # one comma-separated option
        return Annotated[str, typer.Option(help=help_text)], ",".join(default)
    if f.name in ("split_file", "cache_dir"):
        return Annotated[Path | None, typer.Option(help=help_text)], None
    kind = {"bool": bool, "int": int, "float": float, "str": str}[str(f.type)]
    if kind is bool:
        neg = {"eval_at_end": "--eval/--no-eval", "finetune": "--finetune"}.get(f.name, f"{name}/--no-{name[2:]}")
        return Annotated[bool, typer.Option(neg, help=help_text)], default
    return Annotated[kind, typer.Option(name, help=help_text)], default


_SAMPLING = "it changes the sampling stream: the same epochs would draw other sequences"
_MODEL = "the model is the checkpoint's"
_RECIPE = "the optimisation recipe is the run's"
_FIXED_WHY = {
    **dict.fromkeys(
        ("batch_size", "samples_per_episode", "segments", "segment_prob", "min_segment", "vfr")
        + ("vfr_max_parts", "vfr_max_stride", "base_stride", "max_len"),
        _SAMPLING,
    ),
    **dict.fromkeys(
        ("backbone", "cameras", "weights", "input_size", "finetune", "dropout", "output", "normalize")
        + ("skip_readout", "pca"),
        _MODEL,
    ),
    **dict.fromkeys(
        ("lr_schedule", "warmup_steps", "beta1", "beta2", "weight_decay", "frame_loss") + INPUT_NOISE,
        _RECIPE,
    ),
    "val_fraction": "the split is the run's split.json",
    "test_fraction": "the split is the run's split.json",
    "seed": "the random streams are the checkpoint's",
    "data": "the split is the run's split.json",
    "split_file": "the split is the run's split.json",
    "run_dir": "--resume names the run",
    "precision": "the head trained on features of the run's precision",
    "cache": "the head trained on the cached features",
    "extract_batch": "the head trained on features extracted in these batches",
    "frame_augment": "the head trained on the run's augmented copies",
}


def _typed_flag(ctx: typer.Context, name: str, value: Any) -> str:
    """The option of a parameter as it reads on the command line (`--no-eval` for eval_at_end=False)."""
    for p in ctx.command.params:
        if p.name == name:
            if value is False and p.secondary_opts:
                return p.secondary_opts[0]
            if value is None and p.secondary_opts:
                return f"{p.opts[0]}/{p.secondary_opts[0]}"
            return p.opts[0]
    return "--" + name.replace("_", "-")


def _train(ctx: typer.Context, resume: Path | None, overwrite: bool, **options: Any) -> None:
    """Train the multiview progress model on annotated MCAP episodes."""
    from progress_model.config import TrainConfig
    from progress_model.errors import ModelError
    from progress_model.train import train as run_training

    if resume is not None:  # the run's own config; what was typed changes, if it may (RESUMABLE)
        typed = [k for k in options if getattr(ctx.get_parameter_source(k), "name", "") == "COMMANDLINE"]
        if overwrite:
            raise ModelError(resume, "--overwrite with --resume: resume continues the run, never replaces it")
        fixed = [k for k in typed if k not in RESUMABLE]
        if fixed:
            flag = _typed_flag(ctx, fixed[0], options[fixed[0]])
            raise ModelError(
                resume,
                f"{flag} cannot change on resume ({_FIXED_WHY.get(fixed[0], 'the run continues as it began')}); "
                f"on resume only {', '.join(_typed_flag(ctx, k, None) for k in RESUMABLE)} may change: "
                "start a new --run-dir for the rest",
            )
        given = {k: options[k] for k in typed}
        if given.get("cache_dir") is not None:
            given["cache_dir"] = os.path.abspath(given["cache_dir"])
        run_training(TrainConfig(run_dir=str(resume)), resume=True, overrides=given)
        return
    values = dict(options)
    if values["recipe"] == "paper":  # the paper's values, except where an option was typed beside it
        from progress_model.config import PAPER_RECIPE

        typed_here = {k for k in values if getattr(ctx.get_parameter_source(k), "name", "") == "COMMANDLINE"}
        values.update({k: v for k, v in PAPER_RECIPE.items() if k not in typed_here})
    values["data"] = [str(p) for p in values["data"] or []]
    values["cameras"] = _cameras(values["cameras"])
    for k in ("split_file", "cache_dir"):
        values[k] = str(values[k]) if values[k] else None
    run_training(TrainConfig.from_flat(**values), overwrite=overwrite)


def _train_command() -> Callable[..., None]:
    """`train` with one option per knob of TrainConfig, its model's and its sampling's (flat name,
    default and help from the field: `TrainConfig.options()`)."""
    from progress_model.config import TrainConfig

    params = [
        inspect.Parameter("ctx", inspect.Parameter.KEYWORD_ONLY, annotation=typer.Context),
        inspect.Parameter(
            "resume",
            inspect.Parameter.KEYWORD_ONLY,
            default=None,
            annotation=Annotated[
                Path | None,
                typer.Option(
                    "--resume",
                    help="Continue this run directory exactly, with its config; --epochs, --lr, --patience, --device, "
                    "--cache-dir, --num-workers, --eval/--no-eval, --audit/--no-audit, --plot-episodes may change.",
                ),
            ],
        ),
        inspect.Parameter(
            "overwrite",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=Annotated[bool, typer.Option("--overwrite", help="Replace an existing run directory.")],
        ),
    ]
    for f in TrainConfig.options():
        annotation, default = _option(f)
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation))

    def train(**kw: Any) -> None:
        from progress_model.distributed import finish

        _train(**kw)
        finish()  # under torchrun: all ranks leave together, past interpreter finalization

    train.__doc__ = _train.__doc__
    train.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    return user_errors(train)


train = _train_command()


@user_errors
def evaluate(
    run_dirs: Annotated[list[Path], typer.Argument(help="One or more run directories (compared side by side).")],
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default: RUN/eval for one run, ./progress-eval for several).")
    ] = None,
    data: Annotated[
        list[Path] | None,
        typer.Option("--data", help="Evaluate on these episodes instead of the first run's test split."),
    ] = None,
    cache_dir: CacheDirOption = None,
    device: DeviceOption = "auto",
    audit: Annotated[
        bool,
        typer.Option(
            "--audit/--no-audit",
            help="Shortcut audit: the evaluation again with noise frames, a frozen first frame, half and double frame rate.",
        ),
    ] = True,
    plot_episodes: Annotated[int, typer.Option(help="Episodes plotted (prediction against the label).")] = 3,
    checkpoint: Annotated[str, typer.Option(help="best.pt | last.pt")] = "best.pt",
    num_workers: Annotated[int, typer.Option(help="Decoding worker processes (0: decode in this process).")] = 0,
    ensemble: Annotated[
        bool,
        typer.Option(
            "--ensemble",
            help="Also score the mean of the runs' predictions, frame by frame, as a row 'ensemble' "
            "(e.g. a run with --backbone mobilenet_v2 and one with --backbone efficientnet_lite2; docs/model.md).",
        ),
    ] = False,
) -> None:
    """Evaluate runs and the baselines: MAE per quartile, whole, per action, VOC, shortcut audit."""
    from mcaptools.atomic import check_output_dir
    from mcaptools.bars import stderr_bar
    from progress_model.errors import ModelError
    from progress_model.evaluate import evaluate_runs, markdown_table, quartile_table

    target = out or (run_dirs[0] / "eval" if len(run_dirs) == 1 else Path("progress-eval"))
    check_output_dir(target, "--out", ModelError)

    def on_step(phase: str, done: int, total: int) -> None:
        bar.describe(phase)
        bar.update(done, total)

    with stderr_bar("evaluate") as bar:
        res = evaluate_runs(
            run_dirs,
            target,
            data=data,
            cache_dir=cache_dir,
            device=device,
            audit=audit,
            plot_episodes=plot_episodes,
            num_workers=num_workers,
            checkpoint=checkpoint,
            on_step=on_step,
            ensemble=ensemble,
        )
    print(markdown_table(*quartile_table(res["summaries"])), end="")
    print(f"tables, plots and results.json in {target}")


@user_errors
def predict(
    run_dir: Annotated[Path, typer.Argument(help="A trained run directory.")],
    episodes: Annotated[list[Path], typer.Argument(help="Episode files or folders of .mcap files.")],
    checkpoint: Annotated[str, typer.Option(help="best.pt | last.pt")] = "best.pt",
    device: DeviceOption = "auto",
    write: Annotated[
        bool, typer.Option("--write/--dry-run", help="Write /progress/predicted into each episode.")
    ] = True,
    rules: Annotated[
        str | None,
        typer.Option(
            help="Shipped rules name or rules file (a path with / or .toml) whose start rule starts the model; its task must be the episodes' (default: the task's shipped rules)."
        ),
    ] = None,
    from_start: Annotated[
        bool, typer.Option("--from-start", help="No start rule: run the model from frame 0.")
    ] = False,
    ensemble_with: Annotated[
        list[Path] | None,
        typer.Option(
            "--ensemble-with",
            help="Another run directory (repeatable): progress is the mean of its model's and RUN_DIR's, "
            "as `evaluate --ensemble` scores it.",
        ),
    ] = None,
) -> None:
    """Predict progress for every frame of recorded episodes, online, and write the predicted channel.

    The task's start rule runs causally on the signals: 0 until it finds the action's start, then
    the model from there (as evaluation feeds it the action).
    """
    from mcaptools import contract
    from mcaptools.bars import stderr_bar
    from mcaptools.contract import mcap_files_under
    from mcaptools.rules.shipped import find_rules
    from progress_model.predict import predict_episodes

    rules_path = find_rules(rules) if rules is not None else None
    files: list[Path] = []
    for p in episodes:
        files += mcap_files_under(p) if p.is_dir() else [p]
    with stderr_bar("predict", total=len(files)) as bar:
        reports = predict_episodes(
            run_dir,
            files,
            checkpoint=checkpoint,
            device=device,
            write=write,
            rules=rules_path,
            from_start=from_start,
            on_episode=bar.advance,
            ensemble_with=ensemble_with or (),
        )
    done = (
        f"; wrote {contract.PREDICTED_TOPIC}"
        if write
        else f"; dry run: would write {contract.PREDICTED_TOPIC}, nothing written"
    )
    for r in reports:
        mae = f"  MAE in action {r['mae_action']:.2f}%" if "mae_action" in r else ""
        start = (
            ""
            if from_start
            else (
                f"  start {r['start_frame']} (known at {r['start_known_at']})"
                if r["start_frame"] is not None
                else "  no start found"
            )
        )
        print(f"{r['path']}: {r['frames']} frames, {r['ms_per_frame']:.2f} ms/frame{start}{mae}{done}")


@user_errors
def cache_info(
    cache_dir: CacheDirOption = None,
) -> None:
    """Size of the frozen-backbone feature cache."""
    from progress_model.cache import cache_report, human_bytes

    rep = cache_report(cache_dir)
    print(f"{rep['path']}: {rep['entries']} entries, {rep['frames']} frames, {human_bytes(rep['bytes'])}")
    for name, b in sorted(rep["by_backbone"].items()):
        print(f"  {name}: {b['entries']} entries, {b['frames']} frames, {human_bytes(b['bytes'])}")


@user_errors
def cache_clear(
    cache_dir: CacheDirOption = None,
) -> None:
    """Delete every entry of the feature cache."""
    from progress_model.cache import clear_cache, default_cache_dir, human_bytes

    freed = clear_cache(cache_dir)
    print(f"cleared {cache_dir or default_cache_dir()}: {human_bytes(freed)} freed")


def register(app: typer.Typer) -> None:
    """Add `train`, `evaluate`, `predict` and `cache info|clear` to the mcapprog app."""
    app.command("train")(train)
    app.command("evaluate")(evaluate)
    app.command("predict")(predict)
    cache_app = typer.Typer(no_args_is_help=True, help="The frozen-backbone feature cache.")
    cache_app.command("info")(cache_info)
    cache_app.command("clear")(cache_clear)
    app.add_typer(cache_app, name="cache")
