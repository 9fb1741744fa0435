"""Fuzz the overrides parser (`--overrides`, mcaptools/rules/overrides.py) and the split-file
parser (`--split-file`, progress_model/dataset.py) with generated documents, under RLIMIT_AS and
a time bound, as tests/test_rules_fuzz.py does for rules files (issue 25): every document either
parses or is the project's one-line error (McapprogError), never another exception, and memory
stays bounded.

Overrides go through the real CLI (`annotate --dry-run`, one episode): exit 0, or exit 1 with
one `error:` line. Split files go to `load_split` and then to `select` (what `train` does with
them next) with the sample episodes: a train run per document would take minutes, and `train`
reads the file through these two functions only."""

from __future__ import annotations

import hashlib
import json
import random
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

from conftest import REPO, RULES, files_under

AS_LIMIT = 2 << 30  # 2 GiB of address space for the whole CLI process (overrides)
# importing torch (progress_model.dataset) alone maps 3.4 GiB of address space (VmPeak; 0.7 GiB
# resident): 2.5 GiB above that for parsing
SPLIT_AS_LIMIT = 6 << 30
TIME_LIMIT_S = 240

OVERRIDES_DRIVER = r"""
import contextlib, io, json, sys, traceback
from mcaptools.cli import main
ep, rules, docs = sys.argv[1], sys.argv[2], sys.argv[3:]
for doc in docs:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                main(["annotate", ep, "--rules", rules, "--overrides", doc, "--dry-run"])
                code = 0
            except SystemExit as e:
                code = e.code
    except BaseException:
        code, err = -1, io.StringIO(traceback.format_exc())
    print(json.dumps({"doc": doc, "code": code, "stderr": err.getvalue()}), flush=True)
"""

SPLIT_DRIVER = r"""
import json, sys, traceback
from mcaptools.errors import McapprogError
from progress_model.dataset import find_episodes, load_split, select
data, docs = sys.argv[1], sys.argv[2:]
refs = find_episodes([data], ["cam_high"])
for doc in docs:
    try:
        split = load_split(doc, refs)
        for part in ("train", "val", "test"):
            select(refs, split[part])
        out = {"doc": doc, "ok": True}
    except McapprogError as e:
        text = f"error: {e}"
        try:
            text.encode("utf-8")  # any stream must take the line
            out = {"doc": doc, "ok": False, "line": text}
        except UnicodeEncodeError:
            out = {"doc": doc, "ok": None, "line": ascii(text)[-1500:]}
    except BaseException:
        out = {"doc": doc, "ok": None, "line": traceback.format_exc()[-1500:]}
    print(json.dumps(out), flush=True)
"""


def run_driver(driver: str, *args: str | Path, as_limit: int = AS_LIMIT) -> list[dict[str, Any]]:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (as_limit, as_limit))

    proc = subprocess.run(
        [sys.executable, "-c", driver, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=TIME_LIMIT_S,
        cwd=REPO,
        preexec_fn=limit,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]


def write_docs(folder: Path, texts: dict[str, str | bytes], suffix: str) -> list[Path]:
    folder.mkdir()
    paths = []
    for name, text in texts.items():
        p = folder / f"{name}{suffix}"
        p.write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
        paths.append(p)
    return paths


# --- overrides ---------------------------------------------------------------------------------

VALUES = [
    "0",
    "-1",
    "3",
    "120",
    "10000000",
    "9" * 40,
    "-" + "9" * 40,
    "1.5",
    "-0.0",
    "1e308",
    "inf",
    "-inf",
    "nan",
    "true",
    '""',
    '"x"',
    '"episode_0.mcap"',
    '"../episode_0.mcap"',
    '"/abs/episode_0.mcap"',
    '"a\\u0000b"',
    '"' + "e" * 5000 + '"',
    "[]",
    "[1, 2]",
    "{}",
    "{ a = 1 }",
    "1979-05-27T07:32:00Z",
    "07:32:00",
]
ENTRY_KEYS = ["episode", "file", "start_frame", "start_s", "end_frame", "end_s", "reason", "task", "frame", "x"]


def overrides_documents(rnd: random.Random) -> dict[str, str | bytes]:
    valid = 'task = "cabinet"\n[[episode]]\nepisode = 0\nstart_frame = 10\nend_frame = 100\nreason = "checked"\n'
    texts: dict[str, str | bytes] = {
        "valid": valid,
        "valid_file": 'task = "cabinet"\n[[episode]]\nfile = "episode_0.mcap"\nend_s = 2.5\nreason = "r"\n',
        "other_task": valid.replace("cabinet", "chair"),
        "many_entries": 'task = "cabinet"\n'
        + "".join(f'[[episode]]\nepisode = {i}\nend_frame = 5\nreason = "r"\n' for i in range(20_000)),
        "same_episode_twice": valid + valid.split("\n", 1)[1],
        "index_and_file": valid + '[[episode]]\nfile = "episode_0.mcap"\nend_frame = 50\nreason = "r"\n',
        "episode_table_not_array": 'task = "cabinet"\n[episode]\nepisode = 0\nend_frame = 5\nreason = "r"\n',
        "inline_array": 'task = "cabinet"\nepisode = [{ episode = 0, end_frame = 5, reason = "r" }, 1, "x"]\n',
        "deep_reason": 'task = "cabinet"\n[[episode]]\nepisode = 0\nend_frame = 5\nreason = '
        + "[" * 3000
        + "]" * 3000
        + "\n",
        "huge_reason": 'task = "cabinet"\n[[episode]]\nepisode = 0\nend_frame = 5\nreason = "' + "r" * 500_000 + '"\n',
        "nested_tables": 'task = "cabinet"\n' + "".join(f"[[episode{'.x' * i}]]\n" for i in range(1, 200)),
        "bad_utf8": b'task = "cabinet"\n[[episode]]\nepisode = 0\nend_frame = 5\nreason = "\xff"\n',
        "empty": "",
    }
    for i in range(60):  # entries with random keys and values
        lines = ['task = "cabinet"' if rnd.random() < 0.9 else f"task = {rnd.choice(VALUES)}"]
        for _ in range(rnd.randrange(1, 4)):
            lines.append("[[episode]]")
            for key in rnd.sample(ENTRY_KEYS, rnd.randrange(1, 6)):
                lines.append(f"{key} = {rnd.choice(VALUES)}")
            if rnd.random() < 0.7:
                lines.append('reason = "r"')
        texts[f"random_entry_{i}"] = "\n".join(lines) + "\n"
    for i in range(10):  # one valid document with a random run of bytes changed
        b = bytearray(valid.encode())
        for _ in range(rnd.randrange(1, 6)):
            b[rnd.randrange(len(b))] = rnd.randrange(256)
        texts[f"mutated_{i}"] = bytes(b)
    return texts


def test_fuzzed_overrides(converted_copy: Path, tmp_path: Path) -> None:
    episode = converted_copy / "episode_0.mcap"
    before = hashlib.sha256(episode.read_bytes()).hexdigest()
    paths = write_docs(tmp_path / "docs", overrides_documents(random.Random(25)), ".overrides.toml")
    docs_before = files_under(tmp_path / "docs")
    runs = run_driver(OVERRIDES_DRIVER, episode, RULES / "cabinet.toml", *paths)
    assert len(runs) == len(paths)
    bad = []
    for r in runs:
        lines = [ln for ln in r["stderr"].splitlines() if ln.strip()]
        one_error = r["code"] == 1 and len(lines) == 1 and lines[0].startswith("error: ") and len(lines[0]) < 1000
        if not (r["code"] == 0 and not lines) and not one_error:
            bad.append((Path(r["doc"]).name, r["code"], r["stderr"][-400:]))
    assert not bad, bad
    codes = {Path(r["doc"]).name.removesuffix(".overrides.toml"): r["code"] for r in runs}
    assert codes["valid"] == 0 and codes["valid_file"] == 0 and codes["other_task"] == 1  # the fuzz reaches both ends
    assert hashlib.sha256(episode.read_bytes()).hexdigest() == before  # --dry-run wrote nothing
    assert files_under(tmp_path / "docs") == docs_before


# --- split files -------------------------------------------------------------------------------


def split_documents(rnd: random.Random, episodes: list[str]) -> dict[str, str | bytes]:
    def value(depth: int = 0) -> Any:
        kind = rnd.randrange(10)
        if kind < 4:
            return rnd.choice(episodes)
        if kind == 4:
            return rnd.choice(["", "x", "/nope/episode_0.mcap", "episode_0.mcap", "\ud800", "a\x00b", "y" * 3000])
        if kind == 5:
            return rnd.choice([0, -1, 2**70, 1.5, float("inf"), None, True])
        if kind == 6 and depth < 4:
            return [value(depth + 1) for _ in range(rnd.randrange(4))]
        if kind == 7 and depth < 4:
            return {rnd.choice(["train", "val", "test", "x"]): value(depth + 1) for _ in range(rnd.randrange(3))}
        return rnd.choice(episodes)

    texts: dict[str, str | bytes] = {
        "valid": json.dumps({"train": episodes[:3], "val": episodes[3:4], "test": episodes[4:]}),
        "train_only": json.dumps({"train": episodes}),
        "twice": json.dumps({"train": episodes[:2], "val": episodes[1:2]}),
        "nested_5000": "[" * 5000 + "]" * 5000,
        "nested_dict_5000": '{"train": ' + '{"a": ' * 5000 + "1" + "}" * 5000 + "}",
        "big_int": '{"train": [' + "9" * 5000 + "]}",
        "many_paths": json.dumps({"train": [f"/x/episode_{i}.mcap" for i in range(100_000)]}),
        "long_path": json.dumps({"train": ["/x" + "y" * (4 << 20)]}),
        "lone_surrogate": '{"train": ["\\ud800"]}',
        "nan": '{"train": NaN}',
        "bad_utf8": b'{"train": ["\xff"]}',
        "empty": "",
        "null": "null",
        "list": json.dumps(episodes),
    }
    for i in range(60):
        doc = {part: value() for part in rnd.sample(["train", "val", "test", "seed"], rnd.randrange(1, 5))}
        if rnd.random() < 0.6:
            doc["train"] = [value() for _ in range(rnd.randrange(1, 6))]
        texts[f"random_{i}"] = json.dumps(doc)
    for i in range(10):
        b = bytearray(texts["valid"].encode())
        for _ in range(rnd.randrange(1, 6)):
            b[rnd.randrange(len(b))] = rnd.randrange(256)
        texts[f"mutated_{i}"] = bytes(b)
    return texts


def test_fuzzed_split_files(small: Path, tmp_path: Path) -> None:
    episodes = sorted(str(p) for p in small.iterdir())
    paths = write_docs(tmp_path / "docs", split_documents(random.Random(25), episodes), ".json")
    runs = run_driver(SPLIT_DRIVER, small, *paths, as_limit=SPLIT_AS_LIMIT)
    assert len(runs) == len(paths)
    bad = [
        (Path(r["doc"]).name, r["line"][-600:])
        for r in runs
        if r["ok"] is None or (r["ok"] is False and ("\n" in r["line"] or len(r["line"]) >= 1000))
    ]
    assert not bad, bad
    ok = {Path(r["doc"]).stem: r["ok"] for r in runs}
    assert ok["valid"] and ok["train_only"] and ok["twice"] is False  # the fuzz reaches both ends
