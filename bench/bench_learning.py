"""Learning benchmark: does `mcapprog train`'s recipe read the scene, or count frames? A protocol that cannot be tuned to.

Data: the sample generator's hard profile (`generate(hard=True)`), all six tasks, converted and
annotated by the project's own pipeline with rules/<task>.toml: action lengths spread 3.4× (so
counting frames is a poor guess), one place per task as in real recordings, object cues that move
at a per-episode random pace and only in some phases, a task whose first frames look like its last
(wash_pan: the pan stands on the rack before and after), per-camera auto-exposure and sensor noise.

Protocol (every knob is chosen on validation; the test set is looked at once, at the end):
1. A development pool: `--episodes` per task (generator seed DEV_SEED). `--splits` folds of it:
   per task a fixed random order, split k validates on its k-th block of `--val` episodes (with the
   defaults, 5 × 2 of 10: every development episode is validated once) and trains on the rest;
   every candidate recipe is trained
   on every split with `--seeds` training seeds (`mcapprog train`'s TrainConfig, only the candidate's
   fields changed).
2. The recipe is chosen by the mean validation score over those runs (the score `train` selects
   epochs by: mean of whole and pooled-quartile MAE), each against the defaults paired per split ×
   seed. An ensemble candidate (`--ensemble A+B`, ENSEMBLES) is the mean of candidates A's and B's
   runs on the same split × seed (`evaluate --ensemble`), and is chosen by the same rule. A candidate whose paired gain over the defaults is inside the noise (less than 2 standard
   errors) does not replace them: a result inside the noise is not a result.
3. A **sealed** test set: `--sealed` episodes per task from generator seed SEALED_SEED, used for
   nothing else, made at run time (6 per task: two 12-episode sets differed by 1.8 points on the
   same runs, session 11). The chosen recipe's runs (and the defaults', when another recipe
   was chosen) are scored on it once: mean ± sd over splits × seeds of whole, quartiles, each task
   against its own Average-Index (fitted on each run's training split), and the shortcut audit.
   A recipe tried after the sealed set was seen is scored on a fresh one (`--sealed-seed`).
4. The few-episode condition: the chosen recipe trained on `--few` episodes per task (same
   validation episodes), scored on the sealed set the same way.

Bars (on the means over runs): whole ≤ 0.4 × Average-Index; every task ≤ 0.75 × its own
Average-Index; every quartile ≤ 8; noise and frozen-first-frame ≥ 2× plain; half / double frame
rate within 2 points; few-episode whole ≤ Average-Index. Exit 1 when one is missed.

    .venv/bin/python bench/bench_learning.py [--candidate NAME:FIELD=VALUE,...] [--splits 5 --seeds 2]

Data, features and runs are kept under --root (a run is reused when complete), so a rerun with
another candidate trains only what is new.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcaptools.contract import TASKS  # noqa: E402
from progress_model.config import TrainConfig  # noqa: E402
from progress_model.evaluate import QUARTILES  # noqa: E402
from progress_model.sample_data import annotated_tasks  # noqa: E402

SENSOR_NOISE = 8.0
DEV_SEED = 0  # the development pool (training and validation)
# the sealed test set: this generator seed is used for nothing else. Seen so far: 1000 and 2000
# (2 episodes per task, sessions 10-11), 3000, 4000 and 5000 (6 per task, session 12), 6000 (session 13),
# 7000 (session 14), 8000 and 9000 (session 15), 10000 (session 16), 11000 (session 17), 12000 (session 18).
SEALED_SEED = 13000

# Candidate recipes: TrainConfig fields changed from the defaults (MobileNetV2 with start-aligned
# training, --segment-prob 0.5, noise on the head's inputs: --feature-noise 0.5, --feature-shift 0.3,
# --view-dropout 0.2, and 30 epochs). Session 15's: docs/model.md; earlier ones: docs/lab-log.md.
CANDIDATES: dict[str, dict[str, Any]] = {
    "defaults": {},
    # session 15: validation -0.08 (SE 0.04), 7 of 10; sealed set 9000: see docs/model.md
    "vfr-stride-2": {"vfr_max_stride": 2},
    # session 14, validation -0.18 (SE 0.06); session 15, sealed set 8000: whole -0.07 (SE 0.08), inside the noise
    "lr-2e-3": {"lr": 2e-3},
    "frame-augment-1": {"frame_augment": 1},  # session 15, validation: +0.03 (SE 0.08)
    "skip-readout": {"skip_readout": True},  # session 15, validation: +0.07 (SE 0.06)
    "efficientnet_lite2": {"backbone": "efficientnet_lite2"},  # session 14: -0.07 (SE 0.12), inside the noise
}
# Ensemble candidates (`--ensemble`): the mean of member candidates' runs, frame by frame. Session 16:
# the defaults with efficientnet_lite2, validation -0.32 (SE 0.06), 10 of 10; sealed set 10000 -0.32 (SE 0.05).
ENSEMBLES: dict[str, list[str]] = {"defaults+efficientnet_lite2": ["defaults", "efficientnet_lite2"]}


@dataclasses.dataclass(frozen=True)
class Bars:
    whole_vs_ai: float = 0.4
    task_vs_ai: float = 0.75
    quartile_max: float = 8.0
    control_ratio: float = 2.0  # noise and frozen first frame ≥ this × plain
    fps_points: float = 2.0
    few_whole_vs_ai: float = 1.0


def parse_fields(text: str) -> dict[str, Any]:
    """FIELD=VALUE,... → TrainConfig overrides, typed like the field's default."""
    types = {f.name: str(f.type) for f in TrainConfig.options()}  # the flat names, as `train` takes them
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")):
        key, _, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if key not in types:
            raise SystemExit(f"--candidate {item}: no TrainConfig field {key!r}")
        t = types[key]
        out[key] = (
            raw.lower() in ("1", "true", "yes")
            if t == "bool"
            else int(raw)
            if t == "int"
            else float(raw)
            if t == "float"
            else raw
        )
    return out


def dev_split(paths: list[Path], k: int, n_val: int, n_train: int | None, tasks: list[str]) -> dict[str, Any]:
    """Fold k of the development pool: per task, in one fixed random order, the k-th block of n_val
    episodes validates (folds wrap round when k · n_val passes the end), the rest (or n_train of
    them) train. Disjoint validation sets while the pool has room, so the choice averages over as
    many episodes as it has: validation sets of 2 per task on overlapping splits chose a recipe
    that lost on a 36-episode sealed set (session 12, docs/lab-log.md)."""
    split: dict[str, Any] = {"seed": k, "train": [], "val": [], "test": []}
    for task in tasks:
        mine = sorted(str(p) for p in paths if p.parent.name == task)
        order = np.random.default_rng([0x5E7, len(mine)]).permutation(len(mine))
        mine = [mine[i] for i in np.roll(order, -k * n_val)]
        split["val"] += mine[:n_val]
        split["train"] += mine[n_val:][:n_train] if n_train else mine[n_val:]
    return split


def train_one(
    root: Path, dev: list[Path], name: str, k: int, seed: int, split: dict[str, Any], fields: dict[str, Any]
) -> Path:
    """One run (reused when it finished before with the same split and fields)."""
    from progress_model.train import train

    run_dir = root / "runs" / name / f"split{k}-seed{seed}"
    done = run_dir / ".bench-done"
    split_file = run_dir.parent / f"split{k}.json"
    cfg = TrainConfig.from_flat(
        data=[str(d) for d in dev],
        run_dir=str(run_dir),
        cache_dir=str(root / "features"),
        split_file=str(split_file),
        seed=seed,
        eval_at_end=False,
        **fields,
    )
    # keyed by the whole resolved config, not the candidate's fields: a run made under other defaults
    # (session 11 moved the default backbone) is trained again, never reused under a name it no longer fits
    want = json.dumps({"split": split, "config": cfg.to_dict(), "seed": seed}, sort_keys=True)
    if done.is_file() and done.read_text() == want:
        return run_dir
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    split_file.write_text(json.dumps(split))
    t0 = time.perf_counter()
    train(cfg, overwrite=True)
    print(f"  {name} split {k} seed {seed}: trained in {time.perf_counter() - t0:.0f} s", flush=True)
    done.write_text(want)
    return run_dir


def val_of(run_dir: Path) -> dict[str, float]:
    metrics = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    best = [m for m in metrics if m["best"]][-1]
    return {"score": best["score"], "whole": best["val"]["whole"], "epoch": best["epoch"], "epochs": len(metrics)}


def paired(vals: dict[str, list[dict[str, float]]], name: str) -> tuple[float, float, int] | None:
    """(mean, standard error, runs better) of name's validation score minus the defaults', paired per
    split × seed (the runs are listed in the same grid order); None without defaults to pair with."""
    if name == "defaults" or "defaults" not in vals or len(vals[name]) < 2:
        return None
    d = np.array([a["score"] - b["score"] for a, b in zip(vals[name], vals["defaults"])])
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d))), int((d < 0).sum())


def ensemble_val(members: list[Path]) -> dict[str, float]:
    """`val_of` for an ensemble: the score of the mean of the member runs' predictions (`evaluate
    --ensemble`) on their validation split, as `train` scores an epoch; epochs: the members' mean."""
    from progress_model.dataset import find_episodes
    from progress_model.evaluate import Ensemble, run_under_test, validation_score
    from progress_model.runs import open_run_for_eval

    loaded = [open_run_for_eval(d, "best.pt", "cpu") for d in members]
    refs = find_episodes(loaded[0].split["val"], sorted({c for lr in loaded for c in lr.model.cfg.cameras}))
    ens = Ensemble("ensemble", [run_under_test(lr, d.name, refs, None, 0) for lr, d in zip(loaded, members)])
    s = validation_score(ens.predict, refs)
    alone = [val_of(d) for d in members]
    return {
        "score": s["score"],
        "whole": s["whole"],
        "epoch": float(np.mean([a["epoch"] for a in alone])),
        "epochs": float(np.mean([a["epochs"] for a in alone])),
    }


def sealed_scores(members: list[Path], sealed: list[Path], root: Path, audit: bool, out_name: str) -> dict[str, Any]:
    """A run ([run_dir]) or an ensemble (its member runs) on the sealed set (baselines from the first
    run's training split), written under the first run's folder: the figures the bars read."""
    from progress_model.evaluate import ENSEMBLE, evaluate_runs

    ensemble = len(members) > 1
    out = members[0] / (f"{out_name}-ensemble-{'+'.join(m.parent.name for m in members)}" if ensemble else out_name)
    res = evaluate_runs(
        members, out, data=list(sealed), cache_dir=root / "features", audit=audit, plot_episodes=0, ensemble=ensemble
    )
    s = res["summaries"]
    name = ENSEMBLE if ensemble else members[0].name
    me, ai = s[name], s["Average-Index"]
    row: dict[str, Any] = {
        "whole": me["frame_weighted"]["whole"],
        "quartiles": me["frame_weighted"]["quartiles"],
        "ai": ai["frame_weighted"]["whole"],
        "ai_quartiles": ai["frame_weighted"]["quartiles"],
        **{q: me["frame_weighted"][q] for q in QUARTILES},
        "task": {t: me["per_task"][t]["frame_weighted"]["whole"] for t in me["per_task"]},
        "task_ai": {t: ai["per_task"][t]["frame_weighted"]["whole"] for t in ai["per_task"]},
    }
    if audit:
        for cond, v in res["audit"][name].items():
            row[cond] = v["frame_weighted"]["whole"]
    return row


def ms(values: list[float]) -> str:
    a = np.asarray(values, float)
    return f"{a.mean():.2f} ± {a.std(ddof=1) if len(a) > 1 else 0.0:.2f}"


def mean(rows: list[dict[str, Any]], key: str, sub: str | None = None) -> float:
    return float(np.mean([r[key][sub] if sub else r[key] for r in rows]))


def report(title: str, rows: list[dict[str, Any]]) -> None:
    """Mean ± sd over runs, the paper's columns, then the per-task table with each task's own Average-Index."""
    print(f"\n### {title} (sealed set; mean ± sd over {len(rows)} runs)\n")
    cols = [*QUARTILES, "quartiles", "whole"]
    print("| | " + " | ".join(cols) + " | Average-Index whole | ratio |")
    print("|---" * (len(cols) + 3) + "|")
    ratio = [r["whole"] / r["ai"] for r in rows]
    print(
        "| model | "
        + " | ".join(ms([r[c] for r in rows]) for c in cols)
        + f" | {ms([r['ai'] for r in rows])} | {ms(ratio)} |"
    )
    if "noise" in rows[0]:
        conds = ["noise", "frozen", "half_fps", "double_fps"]
        print("\n| audit (whole) | " + " | ".join(conds) + " |")
        print("|---" * (len(conds) + 1) + "|")
        print("| model | " + " | ".join(ms([r[c] for r in rows]) for c in conds) + " |")
    tasks = sorted(rows[0]["task"])
    print("\n| whole by task | " + " | ".join(tasks) + " |")
    print("|---" * (len(tasks) + 1) + "|")
    print("| model | " + " | ".join(ms([r["task"][t] for r in rows]) for t in tasks) + " |")
    print("| Average-Index | " + " | ".join(ms([r["task_ai"][t] for r in rows]) for t in tasks) + " |")
    print("| ratio | " + " | ".join(f"{mean(rows, 'task', t) / mean(rows, 'task_ai', t):.2f}" for t in tasks) + " |")


def failures(rows: list[dict[str, Any]], few: list[dict[str, Any]] | None, bars: Bars) -> list[str]:
    out: list[str] = []
    whole, ai = mean(rows, "whole"), mean(rows, "ai")
    if whole > bars.whole_vs_ai * ai:
        out.append(f"whole {whole:.2f} > {bars.whole_vs_ai} × Average-Index {ai:.2f}")
    for t in sorted(rows[0]["task"]):
        m, a = mean(rows, "task", t), mean(rows, "task_ai", t)
        if m > bars.task_vs_ai * a:
            out.append(f"{t}: whole {m:.2f} > {bars.task_vs_ai} × its Average-Index {a:.2f}")
    for q in QUARTILES:
        if mean(rows, q) > bars.quartile_max:
            out.append(f"quartile {q} {mean(rows, q):.2f} > {bars.quartile_max}")
    if "noise" in rows[0]:
        for cond in ("noise", "frozen"):
            if mean(rows, cond) < bars.control_ratio * whole:
                out.append(f"{cond} whole {mean(rows, cond):.2f} < {bars.control_ratio} × plain {whole:.2f}")
        for cond in ("half_fps", "double_fps"):
            if abs(mean(rows, cond) - whole) > bars.fps_points:
                out.append(f"{cond} whole {mean(rows, cond):.2f} is more than {bars.fps_points} from plain {whole:.2f}")
    if few:
        fw, fa = mean(few, "whole"), mean(few, "ai")
        if fw > bars.few_whole_vs_ai * fa:
            out.append(f"few episodes: whole {fw:.2f} > {bars.few_whole_vs_ai} × Average-Index {fa:.2f}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=10, help="development episodes per task")
    ap.add_argument("--val", type=int, default=2, help="validation episodes per task in each split")
    ap.add_argument("--sealed", type=int, default=6, help="sealed test episodes per task")
    ap.add_argument(
        "--few", type=int, default=2, help="training episodes per task in the few-episode condition (0: skip)"
    )
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks (a probe on fewer tasks)")
    ap.add_argument(
        "--sealed-seed",
        type=int,
        default=SEALED_SEED,
        help="generator seed of the sealed set (a fresh one when a recipe was tried after the sealed set was seen)",
    )
    ap.add_argument(
        "--splits", type=int, default=5, help="development folds (each validates on its own --val per task)"
    )
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--frame-scale", type=float, default=0.6, help="episode length relative to the sample default")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / ".cache" / "bench-learning")
    ap.add_argument(
        "--candidate",
        action="append",
        default=[],
        metavar="NAME:FIELD=VALUE,...",
        help="a candidate recipe (repeatable; replaces the built-in list; NAME 'defaults' with no fields is the defaults)",
    )
    ap.add_argument(
        "--val-only",
        action="store_true",
        help="stop after the validation table and the choice: candidates explored, the sealed set not looked at",
    )
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="change every candidate")
    ap.add_argument(
        "--ensemble",
        action="append",
        default=[],
        metavar="NAME+NAME",
        help="an ensemble candidate: the mean of these candidates' runs on each split × seed (evaluate --ensemble); "
        "repeatable; replaces the built-in list; its members must be candidates too",
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    kw = {"frame_scale": args.frame_scale, "hard": True, "sensor_noise": SENSOR_NOISE}
    dev = args.root / f"dev-{args.episodes}-{args.frame_scale:g}"
    dev_paths = annotated_tasks(dev, TASKS, args.episodes, seed=DEV_SEED, **kw)
    sealed_root = args.root / f"sealed-{args.sealed_seed}-{args.sealed}-{args.frame_scale:g}"
    annotated_tasks(sealed_root, TASKS, args.sealed, seed=args.sealed_seed, **kw)
    # each run's folder for its scores on this sealed set (another --sealed-seed keeps its own)
    sealed_out = f"sealed-{args.sealed_seed}-{args.sealed}"
    tasks = [t for t in args.tasks.split(",") if t]
    dev_data = [dev / t for t in tasks]  # each task's own folder (a probe may take fewer tasks)
    sealed = [sealed_root / t for t in tasks]
    dev_paths = [p for p in dev_paths if p.parent.name in tasks]
    print(
        f"data: {len(dev_paths)} development episodes, {args.sealed * len(tasks)} sealed ({time.perf_counter() - t0:.0f} s)"
    )

    common = parse_fields(",".join(args.set))
    cands = (
        {c.partition(":")[0]: parse_fields(c.partition(":")[2]) for c in args.candidate}
        if args.candidate
        else dict(CANDIDATES)
    )
    cands = {n: {**f, **common} for n, f in cands.items()}
    ensembles = {e: e.split("+") for e in args.ensemble} if args.ensemble or args.candidate else dict(ENSEMBLES)
    for e, members in ensembles.items():
        unknown = [m for m in members if m not in cands]
        if unknown or len(members) < 2:
            raise SystemExit(f"--ensemble {e}: needs two candidates or more, and {', '.join(unknown)} is none")
    grid = [(k, s) for k in range(args.splits) for s in range(args.seeds)]
    splits = [dev_split(dev_paths, k, args.val, None, tasks) for k in range(args.splits)]

    # 1-2: every candidate on every split × seed; the choice by the mean validation score
    vals: dict[str, list[dict[str, float]]] = {}
    runs: dict[str, list[Path]] = {}
    for name, fields in cands.items():
        print(f"candidate {name}: {fields or 'the defaults'}", flush=True)
        runs[name] = [train_one(args.root, dev_data, name, k, s, splits[k], fields) for k, s in grid]
        vals[name] = [val_of(r) for r in runs[name]]
    members = {name: [[r] for r in rs] for name, rs in runs.items()}  # per split × seed, the runs scored
    for name, parts in ensembles.items():
        members[name] = [list(rs) for rs in zip(*(runs[m] for m in parts))]
        vals[name] = [ensemble_val(ms_) for ms_ in members[name]]
        cands[name] = {"ensemble of": "+".join(parts)}
    print("\n### Validation (choice of recipe; mean ± sd over splits × seeds)\n")
    print("| candidate | fields | val score | against the defaults (paired, SE) | val whole | best epoch |")
    print("|---|---|---|---|---|---|")
    for name, v in vals.items():
        d = paired(vals, name)
        against = "–" if d is None else f"{d[0]:+.2f} ({d[1]:.2f}), {d[2]} / {len(vals[name])} better"
        print(
            f"| {name} | {cands[name] or '–'} | {ms([x['score'] for x in v])} | {against} | "
            f"{ms([x['whole'] for x in v])} | {ms([x['epoch'] for x in v])} |"
        )
    chosen = min(vals, key=lambda n: float(np.mean([x["score"] for x in vals[n]])))
    gain = paired(vals, chosen)
    if gain is not None and gain[0] > -2 * gain[1]:
        print(f"\n{chosen} leads by {-gain[0]:.2f}, inside the noise (SE {gain[1]:.2f}): the defaults stay")
        chosen = "defaults"
    print(f"\nchosen on validation: {chosen}")
    if args.val_only:
        return 0

    # 3: the sealed set, once
    rows = [sealed_scores(m, sealed, args.root, True, sealed_out) for m in members[chosen]]
    report(f"{chosen}", rows)
    if chosen != "defaults" and "defaults" in runs:
        report(
            "defaults (for comparison)",
            [sealed_scores(m, sealed, args.root, False, sealed_out) for m in members["defaults"]],
        )

    # 4: few episodes
    few_rows: list[dict[str, Any]] | None = None
    if args.few:
        few_splits = [dev_split(dev_paths, k, args.val, args.few, tasks) for k in range(args.splits)]
        few_runs = [
            [
                train_one(args.root, dev_data, f"{m}-few{args.few}", k, s, few_splits[k], cands[m])
                for m in ensembles.get(chosen, [chosen])
            ]
            for k, s in grid
        ]
        few_rows = [sealed_scores(m, sealed, args.root, False, sealed_out) for m in few_runs]
        report(f"{chosen}, {args.few} training episodes per task", few_rows)

    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    missed = failures(rows, few_rows, Bars())
    for f in missed:
        print("FAIL:", f)
    print("PASS" if not missed else f"{len(missed)} bar(s) missed")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
