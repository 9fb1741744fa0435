"""Any rules file the 1 MiB cap admits checks in about a second, most of it the TOML parse (issue 25): a long glob
(fnmatch is quadratic in its length), thousands of globs or of conditions are refused in one
line, by the limits docs/rules.md lists."""

from __future__ import annotations

import contextlib
import io
import time
import tomllib
from pathlib import Path

import pytest
from conftest import RULES, assert_one_line_error

from mcaptools.cli import main

BASE = (RULES / "cabinet.toml").read_text()
START = 'when = { signal = "base.linear", abs = true, op = ">", value = 0.2 }'
LEAF = '{ signal = "left_elbow.velocity", abs = true, op = "<", value = 0.4 }'
BIG = 1 << 20


def start_when(signal: str) -> str:
    return BASE.replace('signal = "base.linear"', f"signal = {signal}")


DOCS = {
    "long glob": (start_when('"' + "[" * 50_000 + '"'), "the limit is 64"),
    "long glob under the cap": (start_when('"' + "[" * (BIG - len(BASE) - 100) + '"'), "the limit is 64"),
    "many globs": (
        start_when("[" + ", ".join(f'"*_{"*" * (i % 9)}elbow.velocity"' for i in range(30_000)) + '], reduce = "all"'),
        "signal patterns",
    ),
    "many conditions": (BASE.replace(START, "when = { any = [" + ", ".join([LEAF] * 12_000) + "] }"), "conditions"),
}


@pytest.mark.parametrize("name", DOCS)
def test_any_admitted_rules_file_checks_fast(tmp_path: Path, name: str) -> None:
    text, needle = DOCS[name]
    assert len(text.encode()) <= BIG
    path = tmp_path / "rules.toml"
    path.write_text(text)
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), pytest.raises(SystemExit) as e:
        main(["rules", "check", str(path)])
    seconds = time.perf_counter() - t0
    assert e.value.code == 1
    assert_one_line_error(err.getvalue(), needle)
    # against a floor taken in the same run: the stdlib's parse of the same text, which a check cannot
    # skip (0.3 s for 12 000 inline tables on a quiet 2-core VM, over 0.5 s on a busy one); 60-70 s for
    # 50 000 '[' before the limits
    t0 = time.perf_counter()
    tomllib.loads(text)
    parse = time.perf_counter() - t0
    assert seconds < 1.0 + 2 * parse, (seconds, parse)
