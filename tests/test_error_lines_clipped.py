"""An error line stays readable whatever the value it names (issue 25: a 100 MB path was echoed
whole): paths and causes are clipped in one place (mcaptools.errors.clip), and so are usage
errors quoting an option's value (a command-line argument can be 128 KiB)."""

from __future__ import annotations

import contextlib
import io

from conftest import assert_one_line_error

from mcaptools.cli import main
from mcaptools.errors import ExportError


def test_long_option_value_is_clipped() -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            main(["convert", "src", "--out", "out", "--workers", "9" * 20 + "x" * 120_000])
        except SystemExit as e:
            assert e.code == 2
    line = err.getvalue().strip()
    assert_one_line_error(line, "--workers", "chars cut")
    assert len(line) < 1000, len(line)


def test_error_clips_path_and_cause() -> None:
    e = ExportError("/d/" + "p" * 10**8 + "/root", "cause " + "c" * 10**6 + " end")
    assert str(e).startswith("/d/ppp") and "/root: cause ccc" in str(e) and str(e).endswith(" end")
    assert len(str(e)) < 1000
