"""An installed wheel works outside the checkout: `mcapprog` from a fresh venv, run in a folder
that is not the repository, finds its shipped rules by name and writes only where it is told.

The wheel is built from a copy of the tree (`pip wheel --no-deps --no-build-isolation`, offline)
and installed with `--no-deps` into a new venv. So that torch & co. are not installed again, the
new venv gets a `.pth` file naming the running interpreter's site-packages: dependencies come from
there, while mcapprog itself can only come from the wheel (a .pth line adds a folder but runs
none of that folder's own .pth files, so the checkout's editable install stays out).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

from conftest import REPO, files_under

SOURCES = ("pyproject.toml", "README.md", "mcaptools", "progress_model", "rules")


def test_every_package_is_listed_for_the_wheel() -> None:
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for top in ("mcaptools", "progress_model")
        for p in (REPO / top).rglob("__init__.py")
    }
    assert found <= listed, sorted(found - listed)


def _run(cmd: list[str | Path], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, (cmd, res.stdout[-2000:], res.stderr[-2000:])
    return res


def test_installed_wheel_runs_outside_the_checkout(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy(REPO / name, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-q", "-w", dist], src, env)
    (wheel,) = dist.glob("mcapprog-*.whl")

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path, env)
    py = venv / "bin" / "python"
    site = Path(
        _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path, env).stdout.strip()
    )
    deps = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    (site / "_mcapprog_test_deps.pth").write_text("".join(f"{d}\n" for d in deps))
    _run(
        [sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", wheel], tmp_path, env
    )

    work = tmp_path / "work"
    work.mkdir()
    where = _run(
        [py, "-c", "import mcaptools, progress_model; print(mcaptools.__file__, progress_model.__file__)"], work, env
    )
    assert all(Path(f).is_relative_to(site) for f in where.stdout.split()), where.stdout

    mcapprog = venv / "bin" / "mcapprog"
    listed = _run([mcapprog, "rules", "list"], work, env).stdout
    names = [line.split("\t")[0] for line in listed.splitlines()]
    assert names == ["cabinet", "chair", "elevator", "shrimp", "wash_pan", "wipe_wine"]
    assert all(Path(line.split("\t")[1]).is_relative_to(site) for line in listed.splitlines())
    assert (
        _run([mcapprog, "rules", "show", "cabinet"], work, env).stdout == (REPO / "rules" / "cabinet.toml").read_text()
    )

    _run([mcapprog, "sample", "--out", "hdf5", "--count", "1", "--frames", "100", "--seed", "4"], work, env)
    _run([mcapprog, "convert", "hdf5", "--out", "mcap", "--task", "cabinet"], work, env)
    ann = _run([mcapprog, "annotate", "mcap", "--rules", "cabinet"], work, env)
    assert "annotated" in ann.stdout
    assert (
        _run([mcapprog, "inspect", "mcap/cabinet/episode_0.mcap", "--json"], work, env).stdout.count(
            '"annotated": true'
        )
        == 1
    )
    assert {p.split("/")[0] for p in files_under(work)} == {"hdf5", "mcap"}  # nothing outside the named folders
