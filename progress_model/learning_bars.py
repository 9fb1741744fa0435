"""The learning bars: what a trained model must show to count as reading the scene, not the clock.

The learns test (tests/test_train_learns.py) holds a run's evaluation (`progress_model.evaluate`,
its results.json) to these bars: beat the Average-Index baseline, small quartile errors, and the
shortcut audit's controls (noise and a frozen first frame must hurt, a changed frame rate must not).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from progress_model.evaluate import QUARTILES


@dataclass(frozen=True)
class LearningBars:
    """What a model that reads the scene (not the clock) must show; None skips a check.

    MAE figures are frame-weighted percentages; `plain` is the test split, `audit` the shortcut
    controls, `baselines` the baselines' summaries (see `learning_failures`).
    """

    whole_vs_average_index: float | None = 0.5  # whole ≤ this × Average-Index whole
    quartile_max: float | None = 12.0  # every quartile (fed as its own video) ≤ this
    quartiles_below_static: float | None = None  # pooled quartiles ≤ Static's − this
    last_quartile_max: float | None = None  # [75-100]% ≤ this (Static scores 37.5 there)
    noise_ratio: float | None = 2.0  # noise whole ≥ this × plain whole
    frozen_ratio: float | None = 2.0  # frozen-first-frame whole ≥ this × plain whole
    fps_points: float | None = 2.0  # |half − plain| and |double − plain| whole ≤ this


def learning_failures(
    plain: dict[str, float],
    audit: dict[str, dict[str, float]],
    baselines: dict[str, dict[str, float]],
    bars: LearningBars,
) -> list[str]:
    """The bars a model misses, as readable lines (empty: it passes).

    plain: frame-weighted MAE block of the model ({"whole", "quartiles", QUARTILES...});
    audit: the same block per control in CONDITIONS; baselines: the same for "Average-Index"
    and "Static 0.5".
    """
    out: list[str] = []
    whole = plain["whole"]

    def need(ok: bool, text: str) -> None:
        if not ok:
            out.append(text)

    if bars.whole_vs_average_index is not None:
        ai = baselines["Average-Index"]["whole"]
        need(
            whole <= bars.whole_vs_average_index * ai,
            f"whole {whole:.2f} > {bars.whole_vs_average_index} × Average-Index {ai:.2f}",
        )
    if bars.quartile_max is not None:
        for q in QUARTILES:
            need(plain[q] <= bars.quartile_max, f"quartile {q} {plain[q]:.2f} > {bars.quartile_max}")
    if bars.quartiles_below_static is not None:
        st = baselines["Static 0.5"]["quartiles"]
        need(
            plain["quartiles"] <= st - bars.quartiles_below_static,
            f"quartiles {plain['quartiles']:.2f} not {bars.quartiles_below_static} below Static {st:.2f}",
        )
    if bars.last_quartile_max is not None:
        need(
            plain[QUARTILES[3]] <= bars.last_quartile_max,
            f"quartile {QUARTILES[3]} {plain[QUARTILES[3]]:.2f} > {bars.last_quartile_max}",
        )
    if bars.noise_ratio is not None:
        need(
            audit["noise"]["whole"] >= bars.noise_ratio * whole,
            f"noise whole {audit['noise']['whole']:.2f} < {bars.noise_ratio} × plain {whole:.2f}",
        )
    if bars.frozen_ratio is not None:
        need(
            audit["frozen"]["whole"] >= bars.frozen_ratio * whole,
            f"frozen-first-frame whole {audit['frozen']['whole']:.2f} < {bars.frozen_ratio} × plain {whole:.2f}",
        )
    if bars.fps_points is not None:
        for cond in ("half_fps", "double_fps"):
            d = audit[cond]["whole"] - whole
            need(abs(d) <= bars.fps_points, f"{cond} whole moves {d:+.2f} points (> {bars.fps_points})")
    return out


def run_failures(results: dict[str, Any], run: str, bars: LearningBars) -> list[str]:
    """`learning_failures` of one run in a results.json (evaluate / train's eval) dict."""
    s = results["summaries"]
    audit = {c: v["frame_weighted"] for c, v in results["audit"][run].items()}
    base = {name: s[name]["frame_weighted"] for name in ("Average-Index", "Static 0.5")}
    return learning_failures(s[run]["frame_weighted"], audit, base, bars)
