"""Declarative progress-annotation rules: TOML language, detection engine, overrides, plots.

    from mcaptools.rules import load_overrides, load_rules, overrides_path_for
    from mcaptools.rules.engine import detect, resolve

    rules = load_rules("rules/cabinet.toml")
    overrides = load_overrides(overrides_path_for(rules.path), task=rules.task,
                               frame_counts=batch_index(...))
    ov = overrides.for_episode(info.source_episode, mcap_path)
    det = detect(rules, signals, episode=str(mcap_path), override=ov)
    segment = resolve(det, ov, signals.frame_count, episode=str(mcap_path))

This package holds the part that needs only the standard library: the language (reading and
checking rules) and the overrides. The engine (`mcaptools.rules.engine`: detect, resolve,
statuses; needs numpy) and the plots (`mcaptools.rules.plot`: plot_detection; matplotlib) are
imported from their modules, so that `rules check` stays quick and annotate starts copying an
episode before numpy loads. See docs/rules.md for the language.
"""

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
    load_rules,
)
from .overrides import Override, Overrides, batch_index, load_overrides, overrides_path_for

__all__ = [
    "ALL_SIGNALS",
    "AT_MODES",
    "OPS",
    "AllOf",
    "AnyOf",
    "Condition",
    "Leaf",
    "Not",
    "Override",
    "Overrides",
    "Rules",
    "Side",
    "SignalRef",
    "batch_index",
    "load_overrides",
    "load_rules",
    "overrides_path_for",
]
