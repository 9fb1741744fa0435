"""The rules shipped with mcapprog (one per Mobile ALOHA task), found by name.

An installed wheel carries them as package data (`mcaptools/rules/builtin/*.toml`, built from the
checkout's `rules/` folder, see pyproject.toml); a source checkout reads `rules/` itself.
"""

from __future__ import annotations

import os
import sys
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
    """A rules file given by path, or by the name of a shipped one.

    A bare name of shipped rules (`cabinet`: no `/`, no `.toml`) is always the shipped file, even
    where a file (or convert's folder) of that name lies in the working directory (for a file, a
    note on stderr says so: write `./cabinet` for it). A value with a `/` or a `.toml` suffix is a path: `cabinet.toml`
    is that file where it exists, else the shipped rules of that name. Anything else comes back as
    given (loading it reports what is wrong with it). Pass the text as typed: `Path("./cabinet")`
    is `cabinet` again.
    """
    text = str(value)
    shipped = shipped_rules()
    if "/" not in text and not text.endswith(".toml") and text in shipped:
        if os.path.isfile(text):  # a folder named like the task (convert's OUT/cabinet) is no rules file
            print(
                f"note: --rules {text} is the shipped {text} rules ({shipped[text]}); for the file {text} here, write ./{text}",
                file=sys.stderr,
            )
        return shipped[text]
    path = Path(text)
    if path.exists() or "/" in text:
        return path
    return shipped.get(path.name.removesuffix(".toml"), path)
