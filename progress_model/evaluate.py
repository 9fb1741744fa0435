"""Evaluation: MAE on whole videos and on progress quartiles, per action, VOC, baselines, shortcut audit.

Protocol (as in the paper, with de Boer et al.'s controls):
- a *video* is the annotated action [t_S, t_E] of a test episode, fed from a fresh LSTM state;
- *whole*: the video at its full frame rate; *quartile q*: the frames whose true progress lies in
  [q/4, (q+1)/4) (the last includes 1.0), fed as a separate video (state reset at its first frame);
- MAE (%) is frame-weighted (Σ|error| / frames, over all videos) or video-weighted (mean of the
  per-video MAEs); "quartiles" pools the four quartile runs;
- VOC: Spearman correlation of the whole-video prediction with time, mean over videos (0 for a
  constant prediction);
- baselines from the training split: Random (uniform), Static 0.5, Average-Index;
- shortcut audit: the same evaluation with frames replaced by noise, frozen to the first frame of
  the fed video, at half frame rate (every other frame) and double (each frame twice);
- `--ensemble`: the mean of several runs' predictions, scored and audited as one more run.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from progress_model.dataset import EpisodeRef

if TYPE_CHECKING:  # torch-free at import: evaluate's tables are used without a model
    from progress_model.features import FeatureSource
    from progress_model.model import ProgressModel
    from progress_model.runs import LoadedRun

QUARTILES = ("[0-25]%", "[25-50]%", "[50-75]%", "[75-100]%")
CONDITIONS = ("noise", "frozen", "half_fps", "double_fps")
Predict = Callable[[int, np.ndarray], np.ndarray]  # (episode index, absolute frames) → progress


# --- metrics ----------------------------------------------------------------------------------


def quartile_index(labels: np.ndarray) -> np.ndarray:
    """0..3: which progress quartile each label is in (1.0 belongs to the last)."""
    return np.minimum((np.asarray(labels) * 4).astype(np.int64), 3)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 with ties given their average rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x), np.float64)
    ranks[order] = np.arange(len(x))
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    return (sums / counts)[inv]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation; 0.0 when either side is constant (no order to agree with)."""
    rx, ry = _ranks(np.asarray(x, np.float64)), _ranks(np.asarray(y, np.float64))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = float(np.sqrt((rx * rx).sum() * (ry * ry).sum()))
    return float((rx * ry).sum() / denom) if denom > 0 else 0.0


def voc(pred: np.ndarray) -> float:
    """Video-level ordering correlation: Spearman of predicted progress against time."""
    return spearman(pred, np.arange(len(pred)))


@dataclass
class VideoScore:
    """Absolute-error sums of one video (whole and per quartile) and its VOC."""

    path: str
    task: str
    frames: int
    whole_err: float
    quart_err: list[float] = field(default_factory=lambda: [0.0] * 4)
    quart_frames: list[int] = field(default_factory=lambda: [0] * 4)
    voc: float = 0.0


def score_video(predict: Predict, ep: int, ref: EpisodeRef, frames: np.ndarray) -> VideoScore:
    """Feed `frames` whole, then each progress quartile as its own video, and score them."""
    labels = ref.labels(frames)
    whole = np.asarray(predict(ep, frames), np.float64)
    s = VideoScore(ref.path, ref.task, len(frames), float(np.abs(whole - labels).sum()), voc=voc(whole))
    q_of = quartile_index(labels)
    for q in range(4):
        sel = q_of == q
        if sel.any():
            pred = np.asarray(predict(ep, frames[sel]), np.float64)
            s.quart_err[q] = float(np.abs(pred - labels[sel]).sum())
            s.quart_frames[q] = int(sel.sum())
    return s


def _mae_block(scores: Sequence[VideoScore]) -> dict[str, dict[str, float]]:
    def pct(x: float) -> float:
        return round(100.0 * x, 4)

    n = sum(s.frames for s in scores)
    qn = [sum(s.quart_frames[q] for s in scores) for q in range(4)]
    fw = {QUARTILES[q]: pct(sum(s.quart_err[q] for s in scores) / max(qn[q], 1)) for q in range(4)}
    fw["quartiles"] = pct(sum(sum(s.quart_err) for s in scores) / max(sum(qn), 1))
    fw["whole"] = pct(sum(s.whole_err for s in scores) / max(n, 1))
    vw: dict[str, float] = {}
    for q in range(4):
        per = [s.quart_err[q] / s.quart_frames[q] for s in scores if s.quart_frames[q]]
        vw[QUARTILES[q]] = pct(float(np.mean(per))) if per else float("nan")
    vw["quartiles"] = pct(float(np.mean([sum(s.quart_err) / max(sum(s.quart_frames), 1) for s in scores])))
    vw["whole"] = pct(float(np.mean([s.whole_err / s.frames for s in scores])))
    return {"frame_weighted": fw, "video_weighted": vw}


def summarize(scores: Sequence[VideoScore]) -> dict[str, Any]:
    """MAE (%) frame- and video-weighted, whole and per quartile, VOC; overall and per task."""
    if not scores:
        raise ValueError("no videos to summarize")
    out: dict[str, Any] = {
        "videos": len(scores),
        "frames": sum(s.frames for s in scores),
        **_mae_block(scores),
        "voc": round(float(np.mean([s.voc for s in scores])), 4),
        "per_task": {},
    }
    for task in sorted({s.task for s in scores}):
        sub = [s for s in scores if s.task == task]
        out["per_task"][task] = {
            "videos": len(sub),
            **_mae_block(sub),
            "voc": round(float(np.mean([s.voc for s in sub])), 4),
        }
    return out


def validation_score(predict: Predict, refs: Sequence[EpisodeRef]) -> dict[str, float]:
    """Whole-video and pooled-quartile MAE (%) of `predict` on `refs`, and their mean: the score `train`
    chooses its best epoch by (and the learning benchmark its recipe)."""
    s = summarize(evaluate(predict, refs))["frame_weighted"]
    return {"whole": s["whole"], "quartiles": s["quartiles"], "score": (s["whole"] + s["quartiles"]) / 2}


def condition_frames(frames: np.ndarray, condition: str) -> np.ndarray:
    """The fed frames under a frame-rate condition (half: every other frame; double: each twice)."""
    if condition == "half_fps":
        return frames[::2]
    if condition == "double_fps":
        return np.repeat(frames, 2)
    return frames


def evaluate(predict: Predict, refs: Sequence[EpisodeRef], condition: str = "plain") -> list[VideoScore]:
    """Score every ref's action under `predict` (whole + quartiles); `condition` changes frame rate."""
    return [score_video(predict, i, r, condition_frames(r.frames, condition)) for i, r in enumerate(refs)]


# --- baselines --------------------------------------------------------------------------------


class RandomBaseline:
    """Uniform random progress per frame (seeded by episode and fed frames, so reproducible)."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def __call__(self, ep: int, frames: np.ndarray) -> np.ndarray:
        rng = np.random.default_rng([self.seed, ep, len(frames), int(frames[0]) if len(frames) else 0])
        return rng.random(len(frames))


def static_baseline(ep: int, frames: np.ndarray) -> np.ndarray:
    """Always 0.5: the best constant under L1 for uniformly spread progress."""
    return np.full(len(frames), 0.5)


class AverageIndex:
    """Mean training progress at position i of the fed video, over training videos at least i+1 long.

    Past the longest training video it predicts 1.0. It sees only the index: it is what a
    model that counts frames would learn.
    """

    def __init__(self, train_refs: Sequence[EpisodeRef]) -> None:
        if not train_refs:
            raise ValueError("Average-Index needs training videos")
        longest = max(r.length for r in train_refs)
        sums = np.zeros(longest)
        counts = np.zeros(longest)
        for r in train_refs:
            sums[: r.length] += r.labels(r.frames)
            counts[: r.length] += 1
        self.curve = sums / counts

    def __call__(self, ep: int, frames: np.ndarray) -> np.ndarray:
        n = len(frames)
        out = np.ones(n)
        m = min(n, len(self.curve))
        out[:m] = self.curve[:m]
        return out


def baselines(train_refs: Sequence[EpisodeRef], seed: int = 0) -> dict[str, Predict]:
    return {
        "Random": RandomBaseline(seed),
        "Static 0.5": static_baseline,
        "Average-Index": AverageIndex(train_refs),
    }


# --- tables -----------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "n/a" if v != v else f"{v:.2f}"
    return str(v)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def csv_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def quartile_table(
    summaries: dict[str, dict[str, Any]], weighting: str = "frame_weighted"
) -> tuple[list[str], list[list[Any]]]:
    """Rows: models and baselines; columns: MAE per quartile, pooled quartiles, whole, VOC."""
    header = ["model", *(f"MAE {q}" for q in QUARTILES), "MAE quartiles", "MAE whole", "VOC"]
    rows = [
        [name, *(s[weighting][q] for q in QUARTILES), s[weighting]["quartiles"], s[weighting]["whole"], s["voc"]]
        for name, s in summaries.items()
    ]
    return header, rows


def action_table(
    summaries: dict[str, dict[str, Any]], weighting: str = "frame_weighted"
) -> tuple[list[str], list[list[Any]]]:
    """Rows: models and baselines; columns: whole-video MAE per action (task), then all."""
    tasks = sorted({t for s in summaries.values() for t in s["per_task"]})
    header = ["model", *tasks, "all"]
    rows = [
        [
            name,
            *(s["per_task"].get(t, {}).get(weighting, {}).get("whole", float("nan")) for t in tasks),
            s[weighting]["whole"],
        ]
        for name, s in summaries.items()
    ]
    return header, rows


def audit_table(
    plain: dict[str, dict[str, Any]], audits: dict[str, dict[str, dict[str, Any]]]
) -> tuple[list[str], list[list[Any]]]:
    """Rows: runs; columns: plain MAE and each control's MAE and delta (frame-weighted)."""
    header = ["model", "plain whole", "plain quartiles"]
    for c in CONDITIONS:
        header += [f"{c} whole", f"Δ {c} whole", f"{c} quartiles", f"Δ {c} quartiles"]
    rows = []
    for name, conds in audits.items():
        p = plain[name]["frame_weighted"]
        row: list[Any] = [name, p["whole"], p["quartiles"]]
        for c in CONDITIONS:
            a = conds[c]["frame_weighted"]
            row += [
                a["whole"],
                round(a["whole"] - p["whole"], 4),
                a["quartiles"],
                round(a["quartiles"] - p["quartiles"], 4),
            ]
        rows.append(row)
    return header, rows


def write_reports(
    out_dir: Path,
    summaries: dict[str, dict[str, Any]],
    audits: dict[str, dict[str, dict[str, Any]]],
    extra: dict[str, Any] | None = None,
    notes: Sequence[str] = (),
) -> dict[str, Any]:
    """Markdown, CSV and JSON tables under out_dir; returns the JSON written to results.json.

    `notes` (e.g. a leak warning) follow every Markdown table.
    """
    from mcaptools.atomic import atomic_write

    out_dir.mkdir(parents=True, exist_ok=True)
    tables = {
        "quartiles": quartile_table(summaries),
        "quartiles_video_weighted": quartile_table(summaries, "video_weighted"),
        "actions": action_table(summaries),
    }
    if audits:
        tables["audit"] = audit_table(summaries, audits)
    titles = {
        "quartiles": "MAE (%) per progress quartile (each fed as its own video) and whole videos, frame-weighted",
        "quartiles_video_weighted": "The same, video-weighted",
        "actions": "Whole-video MAE (%) per action, frame-weighted",
        "audit": "Shortcut audit: MAE (%) with frames replaced by noise, frozen to the first frame, "
        "at half and double frame rate; Δ = control − plain (a model that reads the images should "
        "get worse under noise and frozen frames, and stay put at other frame rates)",
    }
    report = []
    tail = "".join(f"\n**{n}**\n" for n in notes)
    for name, (header, rows) in tables.items():
        for suffix, text in ((".md", markdown_table(header, rows) + tail), (".csv", csv_table(header, rows))):
            with atomic_write(out_dir / f"{name}{suffix}") as f:
                f.write(text.encode())
        report.append(f"## {titles[name]}\n\n{markdown_table(header, rows)}{tail}")
    with atomic_write(out_dir / "report.md") as f:
        f.write("\n".join(report).encode())
    results = {"summaries": summaries, "audit": audits, **(extra or {})}
    with atomic_write(out_dir / "results.json") as f:
        f.write((json.dumps(results, indent=1, allow_nan=True) + "\n").encode())
    return results


# --- plots ------------------------------------------------------------------------------------


def plot_progress(ref: EpisodeRef, series: dict[str, np.ndarray], out: Path) -> None:
    """True progress and one line per run over the action's frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = ref.frames
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(frames, ref.labels(frames), color="black", lw=2, label="true")
    for name, pred in series.items():
        ax.plot(frames, pred, lw=1.2, label=name)
    ax.set(xlabel="frame", ylabel="progress", ylim=(-0.02, 1.02), title=f"{Path(ref.path).stem} ({ref.task})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def plot_quartile_bars(summaries: dict[str, dict[str, Any]], out: Path) -> None:
    """Grouped bars: MAE per quartile and whole, one bar per run/baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [*QUARTILES, "whole"]
    names = list(summaries)
    width = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(8, 3.8), dpi=110)
    for j, name in enumerate(names):
        vals = [summaries[name]["frame_weighted"][g] for g in groups]
        ax.bar(np.arange(len(groups)) + (j - (len(names) - 1) / 2) * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(groups)), groups)
    ax.set(ylabel="MAE (%)", title="MAE per progress quartile (fed separately) and whole video")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


# --- evaluating trained runs ------------------------------------------------------------------


@dataclass
class RunUnderTest:
    """A loaded run and the feature source for its test episodes."""

    name: str
    run_dir: Path
    model: ProgressModel
    source: FeatureSource  # over `refs`: cached or computed features
    precision: str

    def predict(self, ep: int, frames: np.ndarray) -> np.ndarray:
        from progress_model.features import predict_video

        return predict_video(self.model, self.source, ep, frames)


def run_under_test(
    loaded: LoadedRun,
    name: str,
    refs: Sequence[EpisodeRef],
    cache_dir: str | Path | None,
    num_workers: int,
    on_batch: Callable[[int, int], None] | None = None,
) -> RunUnderTest:
    """A loaded run over `refs`: cached features for a frozen backbone, computed otherwise."""
    from progress_model.features import ComputedFeatures, filled_cache_source

    prec = loaded.precision()
    model, cfg = loaded.model, loaded.config
    if not cfg.model.finetune and cfg.cache:
        source: Any = filled_cache_source(
            model,
            refs,
            model.cfg.cameras,
            cache_dir or cfg.cache_dir,
            prec,
            batch_size=cfg.extract_batch,
            num_workers=num_workers,
            on_batch=on_batch,
        )
    else:
        source = ComputedFeatures(model, refs, model.cfg.cameras, prec, cfg.extract_batch, num_workers)
    return RunUnderTest(name, loaded.run_dir, model, source, prec)


def _counted(predict: Predict, tick: Callable[[], None] | None) -> Predict:
    """`predict`, calling `tick` after each video (a progress bar)."""
    if tick is None:
        return predict

    def counted(ep: int, frames: np.ndarray) -> np.ndarray:
        out = predict(ep, frames)
        tick()
        return out

    return counted


@dataclass
class Ensemble:
    """The mean of several runs' predictions, frame by frame (`evaluate --ensemble`): each member
    reads its own features, and its LSTM starts fresh on every fed video, as it does alone."""

    name: str
    members: Sequence[RunUnderTest]

    def predict(self, ep: int, frames: np.ndarray) -> np.ndarray:
        return np.mean([m.predict(ep, frames) for m in self.members], axis=0)


ENSEMBLE = "ensemble"


def control_predictors(run: RunUnderTest, seed: int = 0) -> dict[str, Predict]:
    """`run`'s predictor under each shortcut control: noise and frozen replace its features; the
    frame-rate controls change the fed frames (`evaluate`'s condition), so they keep the plain one."""
    from progress_model.features import FrozenFirstFeatures, NoiseFeatures, predict_video

    noise = NoiseFeatures(run.model, len(run.model.cfg.cameras), run.precision, seed=seed)
    frozen = FrozenFirstFeatures(run.source)
    return {
        "noise": lambda ep, fr: predict_video(run.model, noise, ep, fr),
        "frozen": lambda ep, fr: predict_video(run.model, frozen, ep, fr),
        "half_fps": run.predict,
        "double_fps": run.predict,
    }


def audit_predictors(
    per_member: Sequence[dict[str, Predict]], refs: Sequence[EpisodeRef], tick: Callable[[], None] | None = None
) -> dict[str, dict[str, Any]]:
    """The four shortcut controls (see the module docstring) of one run's `control_predictors`, or of
    an ensemble's: its members' mean under each control."""
    out: dict[str, dict[str, Any]] = {}
    for cond in CONDITIONS:
        fns = [p[cond] for p in per_member]

        def mean(ep: int, fr: np.ndarray, fns: list[Predict] = fns) -> np.ndarray:
            return np.mean([f(ep, fr) for f in fns], axis=0)

        frame_rate = cond in ("half_fps", "double_fps")
        out[cond] = summarize(evaluate(_counted(mean, tick), refs, cond if frame_rate else "plain"))
    return out


def evaluate_loaded(
    runs: Sequence[RunUnderTest],
    refs: Sequence[EpisodeRef],
    train_refs: Sequence[EpisodeRef],
    out_dir: Path,
    audit: bool = True,
    plot_episodes: int = 3,
    seed: int = 0,
    extra: dict[str, Any] | None = None,
    notes: Sequence[str] = (),
    on_video: Callable[[int, int], None] | None = None,
    ensemble: bool = False,
) -> dict[str, Any]:
    """Runs + baselines on `refs` → tables, plots and results.json under `out_dir`, each listed in
    its manifest (runs.EVAL_MANIFEST) before it is written: `train --overwrite` removes those only.
    `on_video(done, total)` after each video a run predicts (plain and audit: a progress bar).
    `ensemble`: one more row, the mean of the runs' predictions (`Ensemble`), audited like a run."""
    from progress_model.runs import record_eval_outputs

    rows: list[RunUnderTest | Ensemble] = [*runs, *([Ensemble(ENSEMBLE, runs)] if ensemble else [])]

    plots = [f"plots/progress_{Path(ref.path).stem}.png" for ref in refs[:plot_episodes]]
    tables = ["quartiles", "quartiles_video_weighted", "actions"] + (["audit"] if audit and rows else [])
    outputs = [f"{t}{suffix}" for t in tables for suffix in (".md", ".csv")] + ["report.md", "results.json"]
    record_eval_outputs(out_dir, [*outputs, *plots, "plots/quartiles.png"])
    summaries: dict[str, dict[str, Any]] = {}
    per_video: dict[str, list[dict[str, Any]]] = {}
    total = len(rows) * len(refs) * (1 + (len(CONDITIONS) if audit else 0))
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if on_video is not None:
            on_video(done, total)

    for run in rows:
        scores = evaluate(_counted(run.predict, tick), refs)
        summaries[run.name] = summarize(scores)
        per_video[run.name] = [asdict(s) for s in scores]
    for name, fn in baselines(train_refs, seed).items():
        summaries[name] = summarize(evaluate(fn, refs))
    audits: dict[str, dict[str, dict[str, Any]]] = {}
    if audit:  # each run's controls (a noise bank through its backbone) made once, shared with the ensemble
        controls = {run.name: control_predictors(run, seed) for run in runs}
        audits = {name: audit_predictors([c], refs, tick) for name, c in controls.items()}
        if ensemble:
            audits[ENSEMBLE] = audit_predictors(list(controls.values()), refs, tick)
    for ref_i, (name, ref) in enumerate(zip(plots, refs)):
        series = {run.name: run.predict(ref_i, ref.frames) for run in rows}
        series["Average-Index"] = AverageIndex(train_refs)(ref_i, ref.frames)
        plot_progress(ref, series, out_dir / name)
    plot_quartile_bars(summaries, out_dir / "plots" / "quartiles.png")
    info = {
        "test_episodes": [r.path for r in refs],
        "train_episodes_for_baselines": len(train_refs),
        "per_video": per_video,
        **(extra or {}),
    }
    return write_reports(out_dir, summaries, audits, info, notes)


def evaluate_runs(
    run_dirs: Sequence[str | Path],
    out_dir: str | Path,
    data: Sequence[str | Path] | None = None,
    cache_dir: str | Path | None = None,
    device: str = "auto",
    audit: bool = True,
    plot_episodes: int = 3,
    num_workers: int = 0,
    checkpoint: str = "best.pt",
    on_step: Callable[[str, int, int], None] | None = None,
    ensemble: bool = False,
) -> dict[str, Any]:
    """Evaluate trained runs side by side on one test set → one table.
    `on_step(phase, done, total)`: progress of the feature caching and of the evaluation.
    `ensemble`: also the mean of the runs' predictions, as a row named "ensemble" (two runs or more).

    The test set is the first run's test split, or every annotated episode in `data`;
    the baselines come from the first run's training split.
    """
    from progress_model import runs as ck
    from progress_model.dataset import find_episodes
    from progress_model.errors import ModelError
    from progress_model.runs import open_run_for_eval

    if not run_dirs:
        raise ModelError(None, "no run directories given")
    if ensemble and len(run_dirs) < 2:
        raise ModelError(Path(run_dirs[0]), "--ensemble averages two runs or more; give another run directory")
    loaded = [open_run_for_eval(Path(d), checkpoint, device) for d in run_dirs]
    names = [Path(d).name for d in run_dirs]
    if len(set(names)) < len(names) or (ensemble and ENSEMBLE in names):
        names = [str(d) for d in run_dirs]
    first_split = loaded[0].split
    cameras = sorted({c for lr in loaded for c in lr.model.cfg.cameras})
    if data:
        refs = find_episodes(list(data), cameras)
    else:
        refs = find_episodes(first_split["test"], cameras) if first_split["test"] else []
        if not refs:
            raise ModelError(Path(run_dirs[0]) / ck.SPLIT_FILE, "run has no test episodes; pass --data")
    train_refs = find_episodes(first_split["train"], ())
    leaks: set[str] = set()
    notes: list[str] = []
    for lr, name in zip(loaded, names):
        seen = seen_in_training(lr.split)
        mine = sorted(r.path for r in refs if r.path in seen["paths"] or r.image_digest in seen["digests"])
        if mine:
            leaks.update(mine)
            note = (
                f"warning: {name} saw {len(mine)} of these {len(refs)} test episodes in training or validation "
                f"(e.g. {mine[0]}): its scores are not held-out"
            )
            print(note, file=sys.stderr)
            notes.append(note)
    step = on_step or (lambda phase, done, total: None)
    runs = [
        run_under_test(lr, name, refs, cache_dir, num_workers, lambda d, t: step("caching features", d, t))
        for lr, name in zip(loaded, names)
    ]
    out = Path(out_dir)
    return evaluate_loaded(
        runs,
        refs,
        train_refs,
        out,
        audit=audit,
        plot_episodes=plot_episodes,
        extra={"runs": [str(d) for d in run_dirs], "episodes_seen_in_training": sorted(leaks)},
        notes=notes,
        on_video=lambda d, t: step("evaluate", d, t),
        ensemble=ensemble,
    )


def seen_in_training(split: dict[str, Any]) -> dict[str, set[str]]:
    """Paths and image digests of a run's train and val episodes (digests of those still readable)."""
    from mcaptools.errors import McapprogError
    from progress_model.dataset import find_episodes

    paths = {str(p) for part in ("train", "val") for p in split.get(part, [])}
    digests: set[str] = set()
    for p in paths:
        try:
            digests.update(r.image_digest for r in find_episodes([p], (), on_duplicate=None))
        except McapprogError:
            continue  # moved or deleted since training: the path check still applies
    return {"paths": paths | {os.path.realpath(p) for p in paths}, "digests": digests}
