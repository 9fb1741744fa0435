"""One PNG per episode showing what the rules saw: the signals, thresholds, held spans and boundaries."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mcaptools.atomic import atomic_write
from mcaptools.contract import FPS, Segment, Signals

from .engine import Detection, LeafTrace, SideTrace
from .language import Rules

SIDE_COLOURS: dict[str, str] = {"start": "#2ca02c", "end": "#d62728"}
OVERRIDE_COLOUR = "#9467bd"


def _series_label(trace: LeafTrace, index: int) -> str:
    name = trace.leaf.series[index].name
    if trace.leaf.smooth_frames > 1:
        name = f"MA{trace.leaf.smooth_frames}({name})"
    return f"|{name}|" if trace.leaf.abs else name


def _boundary_lines(ax: Axes, detection: Detection, segment: Segment | None) -> None:
    for side in ("start", "end"):
        frame = detection.side(side).frame
        if frame is not None:
            ax.axvline(frame / FPS, color=SIDE_COLOURS[side], lw=1.4, label=f"rule {side}")
        if segment is None:
            continue
        chosen = getattr(segment, f"{side}_frame")
        source = getattr(segment, f"{side}_source")
        if source.startswith("override") or chosen != frame:
            kind = "override" if source.startswith("override") else "segment"
            ax.axvline(chosen / FPS, color=OVERRIDE_COLOUR, lw=1.4, ls="--", label=f"{kind} {side}")


def _leaf_panel(ax: Axes, side: SideTrace, trace: LeafTrace, t: np.ndarray) -> None:
    for i in range(trace.values.shape[1]):
        ax.plot(t, trace.values[:, i], lw=0.9, label=_series_label(trace, i))
    ax.axhline(trace.leaf.value, color="k", ls="--", lw=0.8, label=f"threshold {trace.leaf.op} {trace.leaf.value:g}")
    span = ax.get_xaxis_transform()
    colour = SIDE_COLOURS[side.side.name]
    ax.fill_between(
        t,
        0,
        1,
        where=side.held,
        step="post",
        transform=span,
        color=colour,
        alpha=0.15,
        lw=0,
        label=f"{side.side.name} condition held",
    )
    # Thin strip at the bottom: where this leaf alone holds (differs from the band in composites).
    ax.fill_between(t, 0, 0.03, where=trace.holds, step="post", transform=span, color="0.4", alpha=0.6, lw=0)
    ax.set_title(f"[{side.side.name}] {trace.leaf.describe()}", fontsize=9, loc="left")


def plot_detection(
    rules: Rules,
    signals: Signals,
    detection: Detection,
    segment: Segment | None,
    out_png: str | Path,
    title: str,
) -> Path:
    """Write a PNG: one subplot per side and leaf condition, threshold lines, shaded
    held spans, and vertical lines at the rule's boundaries and any override."""
    out_png = Path(out_png)
    length = detection.frame_count
    if signals.frame_count != length:
        raise ValueError(f"signals have {signals.frame_count} frames but the detection {length}")
    t = np.arange(length) / FPS
    panels: list[tuple[SideTrace, LeafTrace | None]] = []
    for side in (detection.start, detection.end):
        if side.skipped or not side.leaves:
            panels.append((side, None))
        else:
            panels.extend((side, trace) for trace in side.leaves)

    fig = Figure(figsize=(12, 1.2 + 2.1 * len(panels)), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (side, trace) in zip(axes, panels, strict=True):
        if trace is None:
            ax.text(
                0.5,
                0.5,
                f"[{side.side.name}] set by override (rule not evaluated)",
                transform=ax.transAxes,
                ha="center",
                va="center",
                fontsize=10,
            )
            ax.set_yticks([])
        else:
            _leaf_panel(ax, side, trace, t)
        _boundary_lines(ax, detection, segment)
        ax.grid(alpha=0.3, lw=0.5)
        ax.legend(fontsize=7, loc="upper right", ncol=3, framealpha=0.8)
    axes[-1].set_xlabel("time (s)")
    if length:
        axes[-1].set_xlim(0, max(t[-1], 1 / FPS))
    status = detection.status
    if segment is not None:
        status += f" · segment {segment.start_time_s:.2f}–{segment.end_time_s:.2f} s"
    fig.suptitle(f"{title}\n{rules.name}#{rules.content_hash} · {status}", fontsize=10)
    fig.tight_layout()

    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out_png) as f:
        fig.savefig(f, format="png")
    return out_png
