"""The tests' in-process driver (`conftest.run_app`) gives what the `mcapprog` process gives: the same
exit code, stdout and stderr for a user error (`user_errors`), a usage error and a success, so the
error-shape and option tests that use it check what a user sees."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import run_app, run_cli


@pytest.mark.parametrize(
    "args",
    [
        ("inspect", "NOTMCAP"),  # McapprogError through user_errors: one line, exit 1
        ("convert", "NOTMCAP"),  # a usage error in main(): one line, exit 2
        ("rules", "list"),  # a success on stdout
    ],
)
def test_in_process_equals_the_process(tmp_path: Path, args: tuple[str, ...]) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nope")
    argv = [str(bad) if a == "NOTMCAP" else a for a in args]
    here, there = run_app(*argv), run_cli(*argv)
    assert (here.returncode, here.stdout, here.stderr) == (there.returncode, there.stdout, there.stderr)
    assert there.returncode == {"inspect": 1, "convert": 2, "rules": 0}[args[0]]
