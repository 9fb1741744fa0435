"""Fuzz the rules and overrides parsers through the real CLI with generated documents (deep
nesting, huge numbers, wrong types, random bytes, oversized files): each one is exit 1, one
line on stderr, no traceback, bounded memory (run under RLIMIT_AS), nothing written."""

from __future__ import annotations

import hashlib
import json
import random
import resource
import subprocess
import sys
from pathlib import Path

from conftest import REPO, RULES, files_under

AS_LIMIT = 2 << 30  # 2 GiB of address space for the whole CLI process (tomllib once took 14.7 GB)

# Runs every document through mcaptools.cli.main in one process (the real CLI's entry point,
# without paying its start-up per document) and prints one JSON line per run.
DRIVER = r"""
import contextlib, io, json, sys, traceback
from mcaptools.cli import main
eps, rules, docs = sys.argv[1], sys.argv[2], sys.argv[3:]
for doc in docs:
    for verb in (["rules", "check", doc], ["annotate", eps, "--rules", rules, "--overrides", doc]):
        err, out = io.StringIO(), io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                try:
                    main(verb)
                    code = 0
                except SystemExit as e:
                    code = e.code
        except BaseException:
            code, err = -1, io.StringIO(traceback.format_exc())
        print(json.dumps({"doc": doc, "verb": verb[0], "code": code, "stderr": err.getvalue()}), flush=True)
"""


def documents(folder: Path) -> list[Path]:
    rnd = random.Random(9)
    leaf = '{ signal = "base.linear", op = ">", value = 0.2 }'
    texts: dict[str, str | bytes] = {
        "dotted_50k": "a" + ".a" * 50_000 + " = 1\n",
        "dotted_lines": "".join(f"{'k.' * (i % 40)}x{i} = 1\n" for i in range(20_000)),
        "table_header_deep": "[" + ".".join(["t"] * 5000) + "]\nx = 1\n",
        "array_deep": "a = " + "[" * 5000 + "]" * 5000 + "\n",
        "inline_deep": "a = " + "{ b = " * 3000 + "1" + " }" * 3000 + "\n",
        "not_inline_990": f'task = "cabinet"\n[start]\nat = "first"\nwhen = {"{ not = " * 990}{leaf}{" }" * 990}\n',
        "not_dotted_5000": 'task = "cabinet"\n[start]\nat = "first"\nwhen' + ".not" * 5000 + '.signal = "x"\n',
        "any_deep": f'task = "cabinet"\n[start]\nat = "first"\nwhen = {"{ any = [ " * 20}{leaf}{" ] }" * 20}\n',
        "huge_int": f"task = {'9' * 5000}\n",
        "huge_float": "task = 1e400\n",
        "big_episode": 'task = "cabinet"\n[[episode]]\nepisode = ' + "9" * 4000 + '\nend_frame = 1\nreason = "r"\n',
        "big_end_s": 'task = "cabinet"\n[[episode]]\nepisode = 0\nend_s = 1e308\nreason = "r"\n',
        "neg_end_frame": 'task = "cabinet"\n[[episode]]\nepisode = 0\nend_frame = -' + "9" * 30 + '\nreason = "r"\n',
        "smooth_huge": f'task = "cabinet"\n[start]\nat = "first"\nwhen = {{ signal = "base.linear", op = ">", value = 1, smooth_frames = {2**63 - 1} }}\n',
        "value_inf": 'task = "cabinet"\n[start]\nat = "first"\nwhen = { signal = "base.linear", op = ">", value = inf }\n',
        "task_table": "[task]\nx = 1\n",
        "start_string": 'task = "cabinet"\nstart = "soon"\n',
        "episode_string": 'task = "cabinet"\nepisode = "all"\n',
        "episode_list_of_ints": 'task = "cabinet"\nepisode = [1, 2, 3]\n',
        "when_array": 'task = "cabinet"\n[start]\nat = "first"\nwhen = [1, 2]\n',
        "many_keys": "".join(f"k{i} = {i}\n" for i in range(50_000)),
        "oversize": "# " + "x" * (2 << 20) + "\n",
        "nul_bytes": b'task = "cab\x00inet"\n',
        "bad_utf8": b'task = "\xff\xfe"\n',
        "empty": "",
        "dates": "task = 1979-05-27T07:32:00Z\n",
    }
    for i in range(12):
        texts[f"random_{i}"] = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 400)))
    for i in range(8):  # random TOML-ish token soup
        toks = [
            "[",
            "]",
            "{",
            "}",
            "=",
            ",",
            ".",
            "task",
            "start",
            "end",
            "when",
            "not",
            "any",
            '"x"',
            "1e999",
            "-0",
            "nan",
            "\n",
            " ",
            "[[episode]]",
            "episode",
            "true",
            "'''",
            '"""',
            "#",
        ]
        texts[f"soup_{i}"] = "".join(rnd.choice(toks) for _ in range(rnd.randrange(10, 3000)))
    paths = []
    for name, text in texts.items():
        p = folder / f"{name}.toml"
        p.write_bytes(text.encode() if isinstance(text, str) else text)
        paths.append(p)
    return paths


def test_fuzzed_rules_and_overrides(converted_copy: Path, tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    paths = documents(docs)
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in converted_copy.iterdir()}
    docs_before = files_under(docs)

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))

    proc = subprocess.run(
        [sys.executable, "-c", DRIVER, str(converted_copy), str(RULES / "cabinet.toml"), *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        preexec_fn=limit,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert len(runs) == 2 * len(paths), proc.stdout[-2000:]
    bad = []
    for r in runs:
        lines = [ln for ln in r["stderr"].splitlines() if ln.strip()]
        ok = (
            r["code"] == 1
            and len(lines) == 1
            and lines[0].startswith("error: ")
            and "Traceback" not in r["stderr"]
            and len(lines[0]) < 1000
        )
        if not ok:
            bad.append((Path(r["doc"]).name, r["verb"], r["code"], r["stderr"][-300:]))
    assert not bad, bad
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in converted_copy.iterdir()} == before
    assert files_under(docs) == docs_before
