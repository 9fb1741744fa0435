"""The rules shipped with mcapprog (one per Mobile ALOHA task), found by name.

An installed wheel carries them as package data (`mcaptools/rules/builtin/*.toml`, built from the
checkout's `rules/` folder, see pyproject.toml); a source checkout reads `rules/` itself.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGED = Path(__file__).resolve().parent / "builtin"
_CHECKOUT = Path(__file__).resolve().parents[2] / "rules"


def rules_dir() -> Path:
    """The folder of the shipped rules files."""
    return _PACKAGED if _PACKAGED.is_dir() else _CHECKOUT


def shipped_rules() -> dict[str, Path]:
    """Name (the task, e.g. `cabinet`) → shipped rules file, sorted by name."""
    folder = rules_dir()
    files = sorted(folder.glob("*.toml")) if folder.is_dir() else []
    return {p.stem: p for p in files if not p.name.endswith(".overrides.toml")}


def find_rules(value: str | Path) -> Path:
    """A rules file given by path, or by the name of a shipped one (`cabinet` or `cabinet.toml`).

    An existing file wins over a shipped name; anything else comes back as given (loading it
    reports what is wrong with it).
    """
    path = Path(value)
    if path.exists() or path.parent != Path("."):
        return path
    return shipped_rules().get(path.name.removesuffix(".toml"), path)
