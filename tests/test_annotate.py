"""`mcapprog annotate` on converted sample episodes: exact boundaries, idempotent, data-preserving, atomic."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, RULES, assert_one_line_error, files_under, run_app, run_cli
from mcap.reader import NonSeekingReader, make_reader

from mcaptools import contract
from mcaptools.convert import convert_path
from mcaptools.episode.reader import EpisodeReader


def _raw_messages(path: Path, skip_prefix: str = "/progress") -> dict[tuple[str, int], bytes]:
    with open(path, "rb") as f:
        return {
            (ch.topic, m.log_time): m.data
            for _, ch, m in make_reader(f).iter_messages()
            if not ch.topic.startswith(skip_prefix)
        }


def _topic_count(path: Path, topic: str) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=[topic]))


def test_report_and_files_hold_the_scripted_boundaries(sample_hdf5, converted_copy: Path, tmp_path: Path) -> None:
    """The report's and the files' boundaries are the generator's, through convert, the MCAP and
    the reader. (Every shipped rules file on its task's scripted set, traps included, is checked
    in memory: test_rules_engine.py::test_shipped_rules_agree_with_the_synthetic_sample.)"""
    res = run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", "--report", tmp_path / "r.csv")
    assert res.returncode == 1, res.stderr  # episode 2 never ends
    rows = {int(r["episode"]): r for r in csv.DictReader(open(tmp_path / "r.csv"))}
    assert sorted(rows) == [0, 1, 2]
    for ep in sample_hdf5.episodes:
        seg = EpisodeReader(converted_copy / f"episode_{ep.index}.mcap").segment
        if ep.no_end:
            assert rows[ep.index]["status"] == "no end found" and seg is None
            continue
        assert (int(rows[ep.index]["start_frame"]), int(rows[ep.index]["end_frame"])) == (
            ep.start_frame,
            ep.end_frame,
        ), ep
        assert seg is not None and (seg.start_frame, seg.end_frame) == (ep.start_frame, ep.end_frame)
        assert seg.start_source.startswith("rule cabinet.toml#")


def test_progress_channel_labels_and_foxglove_schema(sample_hdf5, converted_copy: Path) -> None:
    run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", "--keep-going")
    ep = sample_hdf5.episodes[0]
    path = converted_copy / "episode_0.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        msgs = [(ch, m) for _, ch, m in reader.iter_messages(topics=[contract.PROGRESS_TOPIC])]
    schema = summary.schemas[msgs[0][0].schema_id]
    assert schema.encoding == "jsonschema" and json.loads(schema.data)["properties"]["progress"]["type"] == "number"
    values = [json.loads(m.data) for _, m in msgs]
    assert len(values) == ep.frames
    start = EpisodeReader(path).info.start_time_ns
    assert [m.log_time for _, m in msgs] == [start + k * contract.FRAME_NS for k in range(ep.frames)]
    t_s, t_e = ep.start_frame, ep.end_frame
    for k, v in enumerate(values):
        assert v["frame"] == k
        if k < t_s:
            assert v["phase"] == "before" and v["progress"] == 0.0
        elif k > t_e:
            assert v["phase"] == "after" and v["progress"] == 1.0
        else:
            assert v["phase"] == "during" and v["progress"] == pytest.approx((k - t_s) / (t_e - t_s))


def test_idempotent_preserving_and_crc_valid(converted_hdf5: Path, converted_copy: Path, tmp_path: Path) -> None:
    path = converted_copy / "episode_0.mcap"
    original = _raw_messages(converted_hdf5 / "episode_0.mcap", skip_prefix="\0")
    other = tmp_path / "cabinet.toml"
    other.write_text((RULES / "cabinet.toml").read_text().replace("value = 0.2", "value = 0.25"))
    for rules in (RULES / "cabinet.toml", RULES / "cabinet.toml", other, RULES / "cabinet.toml"):
        res = run_app("annotate", path, "--rules", rules)
        assert res.returncode == 0, res.stderr
        assert _topic_count(path, contract.PROGRESS_TOPIC) == 150
        assert _topic_count(path, contract.SEGMENT_TOPIC) == 1
        assert _raw_messages(path) == original  # every converted message, bit for bit
        with open(path, "rb") as f:
            assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 7 * 150 + 151
        with open(path, "rb") as f:
            names = [m.name for m in make_reader(f).iter_metadata()]
        assert sorted(names) == [contract.ANNOTATION_METADATA, contract.EPISODE_METADATA]
    ann = EpisodeReader(path).metadata(contract.ANNOTATION_METADATA)
    assert ann["rules"].startswith("cabinet.toml#")


def test_no_end_reported_then_fixed_by_override(sample_hdf5, converted_copy: Path, tmp_path: Path) -> None:
    no_end = next(ep for ep in sample_hdf5.episodes if ep.no_end)
    path = converted_copy / f"episode_{no_end.index}.mcap"
    before = path.read_bytes()
    res = run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", "--keep-going")
    assert res.returncode != 0
    assert "no end found" in res.stdout and "Traceback" not in res.stderr
    assert path.read_bytes() == before  # left unannotated, its rewrite's temp file removed
    assert not list(converted_copy.glob(".mcapprog-tmp*"))
    assert EpisodeReader(converted_copy / "episode_0.mcap").segment is not None  # the rest went on
    rules = tmp_path / "cabinet.toml"
    shutil.copy(RULES / "cabinet.toml", rules)
    (tmp_path / "cabinet.overrides.toml").write_text(
        f'task = "cabinet"\n[[episode]]\nepisode = {no_end.index}\nend_frame = {no_end.end_frame}\n'
        'reason = "arm keeps twitching; end read off the video"\n'
    )
    res = run_app("annotate", converted_copy, "--rules", rules)
    assert res.returncode == 0, res.stderr
    seg = EpisodeReader(path).segment
    assert (seg.start_frame, seg.end_frame) == (no_end.start_frame, no_end.end_frame)
    assert seg.end_source == "override: arm keeps twitching; end read off the video"
    assert seg.start_source.startswith("rule cabinet.toml#")
    assert EpisodeReader(path).metadata(contract.ANNOTATION_METADATA)["overrides"].startswith("cabinet.overrides.toml#")


def test_dry_run_report_and_plots(converted_copy: Path, tmp_path: Path) -> None:
    before = {p.name: p.read_bytes() for p in converted_copy.iterdir()}
    res = run_app(
        "annotate",
        converted_copy,
        "--rules",
        RULES / "cabinet.toml",
        "--dry-run",
        "--keep-going",
        "--report",
        tmp_path / "report.csv",
        "--plot",
        tmp_path / "plots",
    )
    assert {p.name: p.read_bytes() for p in converted_copy.iterdir()} == before
    rows = list(csv.DictReader(open(tmp_path / "report.csv")))
    assert [r["status"] for r in rows] == ["ok (dry run)", "ok (dry run)", "no end found"]
    assert res.returncode != 0  # the never-ending episode is a failure, as in convert
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == ["cabinet_episode_0.png", "cabinet_episode_1.png", "cabinet_episode_2.png"]
    assert all((tmp_path / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_crash_leaves_old_or_new_file(converted_copy: Path) -> None:
    """SIGKILL annotate at many points: the path always holds a complete, CRC-valid episode."""
    path = converted_copy / "episode_0.mcap"
    for delay in (0.0, 0.3, 0.45, 0.6, 0.8, 1.0, 1.3):
        p = subprocess.Popen(
            [sys.executable, "-m", "mcaptools.cli", "annotate", str(path), "--rules", str(RULES / "cabinet.toml")],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        p.wait()
        r = EpisodeReader(path)
        assert r.frame_count == 150
        with open(path, "rb") as f:
            n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
        assert n in (7 * 150, 7 * 150 + 151)
    # a later run removes the killed runs' temp files and completes
    assert run_app("annotate", path, "--rules", RULES / "cabinet.toml").returncode == 0
    assert files_under(converted_copy) == {f"episode_{k}.mcap" for k in range(3)}
    assert not list(converted_copy.glob(".mcapprog-tmp*"))


# --- bad input: one line naming file, place and cause; nothing written --------------------------


def _unchanged(folder: Path):
    snap = {p.name: p.read_bytes() for p in folder.iterdir()}
    return lambda: {p.name: p.read_bytes() for p in folder.iterdir()} == snap


def _one_line(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert res.returncode != 0
    assert_one_line_error(res.stderr, *needles)


def test_rules_for_another_task(converted_copy: Path) -> None:
    same = _unchanged(converted_copy)
    res = run_app("annotate", converted_copy, "--rules", RULES / "chair.toml")
    _one_line(res, "episode_0.mcap", "episode is task 'cabinet' but chair.toml is for 'chair'")
    assert same()


def test_bad_rules_file_writes_nothing(converted_copy: Path, tmp_path: Path) -> None:
    same = _unchanged(converted_copy)
    bad = tmp_path / "cabinet.toml"
    bad.write_text((RULES / "cabinet.toml").read_text().replace('"*_elbow.velocity"', '"*_elbw.velocity"'))
    res = run_app("annotate", converted_copy, "--rules", bad)
    _one_line(res, str(bad), "[end].when", "elbw")
    bad.write_text("task = 'cabinet'\n[start\n")
    _one_line(run_app("annotate", converted_copy, "--rules", bad), str(bad), "line 2")
    _one_line(run_app("rules", "check", bad), str(bad), "line 2")
    assert same()


def test_override_errors(converted_copy: Path, tmp_path: Path) -> None:
    same = _unchanged(converted_copy)
    rules = tmp_path / "cabinet.toml"
    shutil.copy(RULES / "cabinet.toml", rules)
    ov = tmp_path / "cabinet.overrides.toml"
    cases = {
        'episode = 9\nend_frame = 100\nreason = "x"': "not in this batch",
        'episode = 0\nstart_frame = 100\nend_frame = 90\nreason = "x"': "end",
        'episode = 0\nend_frame = 400\nreason = "x"': "outside",
    }
    for body, needle in cases.items():
        ov.write_text(f'task = "cabinet"\n[[episode]]\n{body}\n')
        res = run_app("annotate", converted_copy, "--rules", rules)
        _one_line(res, str(ov), needle)
    assert same()


def test_episode_without_base_velocity(sample_lerobot, tmp_path: Path) -> None:
    convert_path(sample_lerobot.root, tmp_path / "mcap")
    folder = tmp_path / "mcap" / "cabinet"
    same = _unchanged(folder)
    res = run_app("annotate", folder, "--rules", RULES / "cabinet.toml")
    _one_line(res, "episode_0.mcap", "base velocity")
    assert "HDF5" in res.stderr or "hdf5" in res.stderr
    assert "override" in res.stderr
    assert same()


def test_file_that_is_not_an_episode(converted_copy: Path, tmp_path: Path) -> None:
    stray = converted_copy / "notes.mcap"
    stray.write_bytes(b"not an mcap at all")
    res = run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml")
    _one_line(res, "notes.mcap", "not an MCAP file")
    assert EpisodeReader(converted_copy / "episode_0.mcap").segment is None
    os.unlink(stray)


def test_disk_full_like_write_error(converted_copy: Path) -> None:
    """RLIMIT_FSIZE below the episode's size: the copy fails with EFBIG, as on a full disk."""
    import resource

    path = converted_copy / "episode_0.mcap"
    same = _unchanged(converted_copy)
    limit = path.stat().st_size // 2

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = run_cli("annotate", path, "--rules", RULES / "cabinet.toml", preexec_fn=small_files)
    _one_line(res, "episode_0.mcap", "write failed")
    assert same()  # the old file as it was, no temp file left
