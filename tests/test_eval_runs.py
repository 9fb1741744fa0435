"""`evaluate` over several runs → one table (camera ablation side by side), per action, audit, plots."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mcaptools.cli import app as mcapprog
from progress_model.sample_data import annotated_sample
from progress_model.train import TrainConfig, train

runner = CliRunner()


@pytest.fixture(scope="module")
def runs(sample: list[Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    tmp = tmp_path_factory.mktemp("evalruns")
    out = []
    for name, cams in (("all_views", ["cam_high", "cam_left_wrist", "cam_right_wrist"]), ("high_only", ["cam_high"])):
        cfg = TrainConfig.from_flat(
            data=[str(sample[0].parent)],
            run_dir=str(tmp / name),
            backbone="tiny",
            weights="none",
            epochs=2,
            samples_per_episode=2,
            cameras=cams,
            num_workers=0,
            cache_dir=str(tmp / "cache"),
            eval_at_end=False,
        )
        out.append(train(cfg))
    return out[0], out[1], tmp


def test_two_runs_one_table(runs: tuple[Path, Path, Path]) -> None:
    a, b, tmp = runs
    out = tmp / "compare"
    res = runner.invoke(
        mcapprog,
        ["evaluate", str(a), str(b), "--out", str(out), "--cache-dir", str(tmp / "cache"), "--plot-episodes", "2"],
    )
    assert res.exit_code == 0, res.stderr
    with open(out / "quartiles.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == [
        "model",
        "MAE [0-25]%",
        "MAE [25-50]%",
        "MAE [50-75]%",
        "MAE [75-100]%",
        "MAE quartiles",
        "MAE whole",
        "VOC",
    ]
    assert [r[0] for r in rows[1:]] == ["all_views", "high_only", "Random", "Static 0.5", "Average-Index"]
    md = (out / "quartiles.md").read_text()
    assert md.startswith("| model | MAE [0-25]%") and "| high_only |" in md
    results = json.loads((out / "results.json").read_text())
    split = json.loads((a / "split.json").read_text())
    assert results["test_episodes"] == split["test"]
    assert results["episodes_seen_in_training"] == []
    assert set(results["audit"]) == {"all_views", "high_only"}
    assert set(results["audit"]["high_only"]) == {"noise", "frozen", "half_fps", "double_fps"}
    static = results["summaries"]["Static 0.5"]["frame_weighted"]["whole"]
    assert 20 < static < 30  # 0.5 against uniform progress: 25 %
    plots = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert "quartiles.png" in plots and len(plots) == 3
    with open(out / "audit.csv") as f:
        audit = list(csv.DictReader(f))
    assert [r["model"] for r in audit] == ["all_views", "high_only"]
    assert float(audit[0]["Δ noise whole"]) == pytest.approx(
        float(audit[0]["noise whole"]) - float(audit[0]["plain whole"]), abs=1e-3
    )


def test_per_action_columns_and_leak_warning(
    runs: tuple[Path, Path, Path], sample: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> None:
    a, _, tmp = runs
    other = annotated_sample(tmp_path_factory.getbasetemp() / "sample-wash_pan-3", count=3, task="wash_pan")
    out = tmp / "actions"
    res = runner.invoke(
        mcapprog,
        [
            "evaluate",
            str(a),
            "--data",
            str(other[0].parent),
            "--data",
            str(sample[0]),
            "--out",
            str(out),
            "--cache-dir",
            str(tmp / "cache"),
            "--no-audit",
            "--plot-episodes",
            "0",
        ],
    )
    assert res.exit_code == 0, res.stderr
    with open(out / "actions.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["model", "cabinet", "wash_pan", "all"]
    assert len(rows) == 5
    results = json.loads((out / "results.json").read_text())
    assert results["summaries"]["all_views"]["per_task"]["wash_pan"]["videos"] == 3
    split = json.loads((a / "split.json").read_text())
    seen = results["episodes_seen_in_training"]
    assert seen == ([str(sample[0])] if str(sample[0]) in split["train"] + split["val"] else [])


def test_ensemble_row_is_the_members_mean(runs: tuple[Path, Path, Path]) -> None:
    """--ensemble: one more row whose every frame is the mean of the runs' predictions, audited too."""

    from progress_model.dataset import find_episodes
    from progress_model.evaluate import evaluate, run_under_test, summarize
    from progress_model.runs import open_run_for_eval

    a, b, tmp = runs
    out = tmp / "ensemble"
    args = ["evaluate", str(a), str(b), "--ensemble", "--out", str(out), "--cache-dir", str(tmp / "cache")]
    res = runner.invoke(mcapprog, [*args, "--plot-episodes", "1"])
    assert res.exit_code == 0, res.stderr
    results = json.loads((out / "results.json").read_text())
    with open(out / "quartiles.csv") as f:
        assert [r[0] for r in list(csv.reader(f))[1:]][:3] == ["all_views", "high_only", "ensemble"]
    assert set(results["audit"]["ensemble"]) == {"noise", "frozen", "half_fps", "double_fps"}

    # the same figure from the members' own predictions, averaged here
    members = [open_run_for_eval(d, "best.pt", "cpu") for d in (a, b)]
    refs = find_episodes(
        json.loads((a / "split.json").read_text())["test"], ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    )
    loaded = [run_under_test(m, d.name, refs, tmp / "cache", 0) for m, d in zip(members, (a, b))]
    alone = [summarize(evaluate(r.predict, refs))["frame_weighted"]["whole"] for r in loaded]
    mean = summarize(evaluate(lambda ep, fr: (loaded[0].predict(ep, fr) + loaded[1].predict(ep, fr)) / 2, refs))
    got = results["summaries"]["ensemble"]["frame_weighted"]["whole"]
    assert got == pytest.approx(mean["frame_weighted"]["whole"], abs=1e-3)
    assert all(abs(got - w) > 1e-3 for w in alone)  # not one member's row
    ens_audit = results["audit"]["ensemble"]
    assert ens_audit["noise"]["frame_weighted"]["whole"] != pytest.approx(got, abs=1e-3)

    one = runner.invoke(mcapprog, ["evaluate", str(a), "--ensemble", "--out", str(tmp / "ens1")])
    assert one.exit_code == 1 and "--ensemble averages two runs or more" in one.stderr
    assert len(one.stderr.strip().splitlines()) == 1 and not (tmp / "ens1").exists()


def test_cache_verbs(runs: tuple[Path, Path, Path]) -> None:
    _, _, tmp = runs
    res = runner.invoke(mcapprog, ["cache", "info", "--cache-dir", str(tmp / "cache")])
    assert res.exit_code == 0 and "entries" in res.stdout and "tiny:" in res.stdout
    res = runner.invoke(mcapprog, ["cache", "clear", "--cache-dir", str(tmp / "cache")])
    assert res.exit_code == 0 and "freed" in res.stdout
    res = runner.invoke(mcapprog, ["cache", "info", "--cache-dir", str(tmp / "cache")])
    assert ": 0 entries" in res.stdout
