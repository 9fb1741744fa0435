"""`mcapprog --version`, `-h` on the app and every verb, and no empty or broken help texts."""

from __future__ import annotations

import pytest
import typer.main
from rich.text import Text
from typer.testing import CliRunner

from mcaptools import __version__
from mcaptools.cli import app

runner = CliRunner()


def _commands() -> list[tuple[list[str], object]]:
    """(argv path, click command) of the app, every group and every verb."""
    out: list[tuple[list[str], object]] = []

    def walk(cmd: object, path: list[str]) -> None:
        out.append((path, cmd))
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return out


COMMANDS = _commands()


def test_version() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == f"mcapprog {__version__}"


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=lambda p: " ".join(p) or "mcapprog")
def test_short_help(path: list[str]) -> None:
    short = runner.invoke(app, [*path, "-h"], prog_name="mcapprog")
    long = runner.invoke(app, [*path, "--help"], prog_name="mcapprog")
    assert short.exit_code == 0, short.output
    assert "Usage: mcapprog" in short.stdout and short.stdout == long.stdout


def test_every_option_has_a_help_text() -> None:
    assert len(COMMANDS) > 15  # the app, 3 groups, every verb
    bad = []
    for path, cmd in COMMANDS:
        for p in cmd.params:  # type: ignore[attr-defined]
            if p.name == "help":
                continue
            # as the help screen shows it: Typer renders help as rich markup ("[default: x]" vanishes)
            shown = Text.from_markup(getattr(p, "help", None) or "").plain.strip()
            if not shown or shown.endswith(" .") or shown.endswith(" ,"):
                bad.append(f"mcapprog {' '.join(path)} {p.name}: {shown!r}")
    assert not bad, bad
