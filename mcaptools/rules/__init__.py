"""Declarative progress-annotation rules: TOML language, detection engine, overrides, plots.

    rules = load_rules("rules/cabinet.toml")
    overrides = load_overrides(overrides_path_for(rules.path), task=rules.task,
                               frame_counts=batch_index(...))
    ov = overrides.for_episode(info.source_episode, mcap_path)
    det = detect(rules, signals, episode=str(mcap_path), override=ov)
    segment = resolve(det, ov, signals.frame_count, episode=str(mcap_path))

See docs/rules.md for the language.
"""

from .engine import (
    STATUS_END_NOT_AFTER_START,
    STATUS_NO_END,
    STATUS_NO_START,
    STATUS_OK,
    STATUSES,
    Detection,
    LeafTrace,
    SideTrace,
    centred_moving_average,
    detect,
)
from .language import (
    ALL_SIGNALS,
    AT_MODES,
    OPS,
    AllOf,
    AnyOf,
    Condition,
    Leaf,
    Not,
    Rules,
    Side,
    SignalRef,
    check_rules,
    load_rules,
)
from .overrides import Override, Overrides, batch_index, load_overrides, overrides_path_for, resolve


def __getattr__(name: str) -> object:
    # plot_detection imports matplotlib (slow); load it only when asked for.
    if name == "plot_detection":
        from .plot import plot_detection

        return plot_detection
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ALL_SIGNALS",
    "AT_MODES",
    "OPS",
    "STATUSES",
    "STATUS_END_NOT_AFTER_START",
    "STATUS_NO_END",
    "STATUS_NO_START",
    "STATUS_OK",
    "AllOf",
    "AnyOf",
    "Condition",
    "Detection",
    "Leaf",
    "LeafTrace",
    "Not",
    "Override",
    "Overrides",
    "Rules",
    "Side",
    "SideTrace",
    "SignalRef",
    "batch_index",
    "centred_moving_average",
    "check_rules",
    "detect",
    "load_overrides",
    "load_rules",
    "overrides_path_for",
    "plot_detection",
    "resolve",
]
