"""A torchrun environment that cannot form a job fails in one line within seconds (issue 25),
instead of waiting for torch's 30-minute store timeout or a traceback from its C++ layer; nothing
is written. A real process whose environment is the point: one driver process runs
`mcaptools.cli.main(["train", …])` under each environment in turn (one torch import for all)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from conftest import REPO, assert_one_line_error, tiny_train_args

BAD = [
    ({"WORLD_SIZE": "2", "RANK": "2"}, "RANK='2'"),
    ({"WORLD_SIZE": "2", "RANK": "-1"}, "RANK='-1'"),
    ({"WORLD_SIZE": "1", "RANK": "1"}, "below WORLD_SIZE=1"),
    ({"WORLD_SIZE": "99999999999999999999", "RANK": "0"}, "WORLD_SIZE="),
    ({"WORLD_SIZE": "two", "RANK": "0"}, "WORLD_SIZE='two'"),
    ({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "5"}, "LOCAL_RANK='5'"),
    ({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "-0"}, "LOCAL_RANK='-0'"),
]

DRIVER = r"""
import contextlib, io, json, os, socket, sys, time
from mcaptools.cli import main
cases, args = json.loads(sys.argv[1]), json.loads(sys.argv[2])
for i, env in enumerate(cases):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), **env)
    err, t0 = io.StringIO(), time.monotonic()
    with contextlib.redirect_stderr(err):
        try:
            main([a.replace("RUN", f"run{i}") for a in args])
            code = 0
        except SystemExit as e:
            code = e.code
    for k in env:
        del os.environ[k]
    print(json.dumps({"code": code, "stderr": err.getvalue(), "s": time.monotonic() - t0}), flush=True)
"""


def test_a_torchrun_env_that_cannot_form_fails_in_one_line(tmp_path: Path) -> None:
    args = tiny_train_args(tmp_path, tmp_path / "RUN", tmp_path / "cache", "--epochs", "1")
    cases = json.dumps([env for env, _ in BAD])
    # before the check the first case waited 30 minutes: the timeout is the test (start-up and
    # seven refusals take ~5 s on an idle machine)
    res = subprocess.run(
        [sys.executable, "-c", DRIVER, cases, json.dumps(args)], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert res.returncode == 0, res.stderr
    results = [json.loads(line) for line in res.stdout.splitlines()]
    assert len(results) == len(BAD)
    for (env, needle), r in zip(BAD, results):
        assert r["code"] == 1, (env, r)
        assert_one_line_error(r["stderr"], "torchrun environment", needle)
    assert not list(tmp_path.iterdir())  # no run directory, no cache
