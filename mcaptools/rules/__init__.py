"""Declarative progress-annotation rules: TOML language, detection engine, overrides, plots.

    rules = load_rules("rules/cabinet.toml")
    overrides = load_overrides(overrides_path_for(rules.path), task=rules.task,
                               frame_counts=batch_index(...))
    ov = overrides.for_episode(info.source_episode, mcap_path)
    det = detect(rules, signals, episode=str(mcap_path), override=ov)
    segment = resolve(det, ov, signals.frame_count, episode=str(mcap_path))

See docs/rules.md for the language.
"""

from typing import TYPE_CHECKING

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
from .overrides import Override, Overrides, batch_index, load_overrides, overrides_path_for

if TYPE_CHECKING:  # loaded lazily below; named here for type checkers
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
        resolve,
    )
    from .plot import plot_detection

# The engine needs numpy and the plots matplotlib: they load when first asked for, so that
# reading and checking rules is quick (and annotate starts its copy before numpy loads).
_LAZY = {
    **dict.fromkeys(
        (
            "STATUS_END_NOT_AFTER_START",
            "STATUS_NO_END",
            "STATUS_NO_START",
            "STATUS_OK",
            "STATUSES",
            "Detection",
            "LeafTrace",
            "SideTrace",
            "centred_moving_average",
            "detect",
            "resolve",
        ),
        "engine",
    ),
    "plot_detection": "plot",
}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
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
