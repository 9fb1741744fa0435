"""Override files: loading, matching, merging with the rules, and every error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcaptools.contract import JOINT_NAMES, Segment, Signals
from mcaptools.errors import RulesError
from mcaptools.rules import batch_index, load_overrides, load_rules, overrides_path_for
from mcaptools.rules.engine import detect, resolve

RULES_DIR = Path(__file__).resolve().parents[1] / "rules"
J = JOINT_NAMES.index

GOOD = """
task = "wash_pan"
description = "hand fixes"

[[episode]]
episode = 3
end_s = 15.0
reason = "gripper keeps   twitching; end set by hand from the video"

[[episode]]
file = "out/wash_pan/episode_9.mcap"
start_frame = 40
end_frame = 400
reason = "operator restarted"

[[episode]]
episode = 5
start_s = 1.5
reason = "start hidden by a regrip"
"""


def write(tmp_path: Path, text: str, name: str = "wash_pan.overrides.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def wash_pan_signals() -> Signals:
    """Left gripper grasps 100..799 of 1000 frames: the rule finds start 100, end 800."""
    z = np.zeros((1000, 14), np.float32)
    effort = z.copy()
    effort[100:800, J("left_gripper")] = 300
    return Signals(position=z, velocity=z, effort=effort, action=z, base=None)


@pytest.fixture
def rules_and_detection() -> tuple[object, object]:
    rules = load_rules(RULES_DIR / "wash_pan.toml")
    return rules, detect(rules, wash_pan_signals())


def test_overrides_path_convention() -> None:
    assert overrides_path_for("rules/cabinet.toml") == Path("rules/cabinet.overrides.toml")
    assert overrides_path_for(Path("/x/y/my_rules.toml")) == Path("/x/y/my_rules.overrides.toml")


def test_load_and_match(tmp_path: Path) -> None:
    ov = load_overrides(write(tmp_path, GOOD), task="wash_pan")
    assert (ov.task, ov.description, len(ov.entries)) == ("wash_pan", "hand fixes", 3)
    first = ov.for_episode(3)
    assert first is not None
    assert (first.start_frame, first.end_frame, first.place) == (None, 750, "episode[0]")
    assert first.reason == "gripper keeps twitching; end set by hand from the video"
    assert first.source == "override: gripper keeps twitching; end set by hand from the video"
    by_file = ov.for_episode(None, "/elsewhere/episode_9.mcap")
    assert by_file is not None and (by_file.start_frame, by_file.end_frame) == (40, 400)
    assert ov.for_episode(9) is None  # file entries match by file name only
    fifth = ov.for_episode(5, "episode_5.mcap")
    assert fifth is not None and fifth.start_frame == 75
    assert ov.for_episode(4) is None


def test_validate_against_batch(tmp_path: Path) -> None:
    batch = batch_index([(3, "a/episode_3.mcap", 1000), (5, "episode_5.mcap", 1000), (9, "x/episode_9.mcap", 500)])
    assert batch[3] == 1000 and batch["episode_9.mcap"] == 500
    load_overrides(write(tmp_path, GOOD), frame_counts=batch)  # no error


def test_resolve_without_override(rules_and_detection: tuple) -> None:
    rules, det = rules_and_detection
    seg = resolve(det, None, 1000, episode="e.mcap")
    assert seg == Segment(100, 800, rules.source("start"), rules.source("end"))
    assert seg.start_source == f"rule wash_pan.toml#{rules.content_hash} [start]"


def test_resolve_override_wins_per_side(tmp_path: Path, rules_and_detection: tuple) -> None:
    rules, det = rules_and_detection
    ov = load_overrides(write(tmp_path, GOOD))
    seg = resolve(det, ov.for_episode(3), 1000)
    assert (seg.start_frame, seg.end_frame) == (100, 750)
    assert seg.start_source == rules.source("start")
    assert seg.end_source == "override: gripper keeps twitching; end set by hand from the video"
    seg = resolve(det, ov.for_episode(None, "episode_9.mcap"), 1000)
    assert (seg.start_frame, seg.end_frame) == (40, 400)
    assert seg.start_source == seg.end_source == "override: operator restarted"
    assert seg.end_time_s == 8.0


def test_resolve_fills_in_a_side_the_rule_missed(tmp_path: Path) -> None:
    rules = load_rules(RULES_DIR / "wash_pan.toml")
    signals = wash_pan_signals()
    signals.effort[100:800, J("left_gripper")] = 120  # never above 150: no start; end still 800
    det = detect(rules, signals)
    assert (det.status, det.end_frame) == ("no start found", 800)
    ov = load_overrides(
        write(tmp_path, 'task = "wash_pan"\n[[episode]]\nepisode = 1\nstart_frame = 200\nreason = "r"\n')
    )
    seg = resolve(det, ov.for_episode(1), 1000)
    assert (seg.start_frame, seg.end_frame, seg.start_source) == (200, 800, "override: r")
    assert seg.end_source == rules.source("end")


# --- resolve errors ---------------------------------------------------------------


def test_resolve_no_start_and_no_override(tmp_path: Path) -> None:
    rules = load_rules(RULES_DIR / "wash_pan.toml")
    signals = wash_pan_signals()
    signals.effort[:] = 0
    with pytest.raises(RulesError) as info:
        resolve(detect(rules, signals), None, 1000, episode="out/ep_1.mcap")
    assert str(info.value) == (
        f"out/ep_1.mcap: rules {rules.path} found no start (no start found); set start_frame or "
        f"start_s for this episode in {RULES_DIR / 'wash_pan.overrides.toml'}"
    )


def test_resolve_no_end_and_no_override() -> None:
    rules = load_rules(RULES_DIR / "wash_pan.toml")
    signals = wash_pan_signals()
    signals.effort[100:, J("left_gripper")] = 300
    with pytest.raises(RulesError) as info:
        resolve(detect(rules, signals), None, 1000, episode="ep.mcap")
    assert str(info.value).startswith(f"ep.mcap: rules {rules.path} found no end (no end found); set end_frame")


def test_resolve_override_end_before_rule_start(tmp_path: Path, rules_and_detection: tuple) -> None:
    rules, det = rules_and_detection
    path = write(tmp_path, 'task = "wash_pan"\n[[episode]]\nepisode = 2\nend_frame = 60\nreason = "r"\n')
    with pytest.raises(RulesError) as info:
        resolve(det, load_overrides(path).for_episode(2), 1000, episode="ep_2.mcap")
    assert str(info.value) == (
        f"{path}: episode[0]: end frame 60 (override: r) is not after start frame 100 "
        f"({rules.source('start')}) in ep_2.mcap"
    )


def test_resolve_rule_end_not_after_start() -> None:
    rules = load_rules(RULES_DIR / "elevator.toml")
    z = np.zeros((300, 14), np.float32)
    base = np.zeros((300, 2), np.float32)
    base[100:200, 0] = 0.5  # drives, never turns
    det = detect(rules, Signals(position=z, velocity=z, effort=z, action=z, base=base))
    with pytest.raises(RulesError) as info:
        resolve(det, None, 300, episode="ep.mcap")
    assert str(info.value) == (
        f"ep.mcap: rules {rules.path}: end frame 0 ({rules.source('end')}) is not after start frame 100 "
        f"({rules.source('start')})"
    )


def test_resolve_override_outside_recording(tmp_path: Path, rules_and_detection: tuple) -> None:
    _, det = rules_and_detection
    path = write(tmp_path, 'task = "wash_pan"\n[[episode]]\nepisode = 2\nend_s = 30\nreason = "r"\n')
    with pytest.raises(RulesError) as info:
        resolve(det, load_overrides(path).for_episode(2), 1000)
    assert str(info.value) == (
        f"{path}: episode[0].end_s: end_s = 30 (frame 1500) is outside the recording of episode 2 "
        "(1000 frames, last frame 999)"
    )


def test_resolve_rule_frame_outside_recording(rules_and_detection: tuple) -> None:
    rules, det = rules_and_detection
    with pytest.raises(RulesError) as info:
        resolve(det, None, 500, episode="short.mcap")
    assert str(info.value) == f"short.mcap: rules {rules.path}: end frame 800 is outside the recording (500 frames)"


# --- load errors --------------------------------------------------------------------

ENTRY = '[[episode]]\nepisode = 1\nend_frame = 10\nreason = "r"\n'
HEAD = 'task = "wash_pan"\n'

LOAD_CASES: list[tuple[str, str, str]] = [
    (
        "toml-syntax",
        HEAD + "[[episode]\n",
        "line 2: TOML syntax error: Expected ']]' at the end of an array declaration (column 10)",
    ),
    ("missing-task", ENTRY, "top level: missing 'task' (the task these overrides are for)"),
    ("task-not-identifier", 'task = "wash pan"\n' + ENTRY, "task: must be a task identifier, got 'wash pan'"),
    ("unknown-top-key", HEAD + "episodes = []\n", "top level: unknown key 'episodes' (did you mean 'episode'?)"),
    (
        "episode-not-tables",
        HEAD + "episode = 3\n",
        "episode: must be an array of tables: write each entry as [[episode]]",
    ),
    (
        "unknown-entry-key",
        HEAD + '[[episode]]\nepisode = 1\nend_sec = 10\nreason = "r"\n',
        "episode[0]: unknown key 'end_sec' (did you mean 'end_s'?)",
    ),
    (
        "missing-reason",
        HEAD + "[[episode]]\nepisode = 1\nend_frame = 10\n",
        "episode[0]: missing 'reason' (say why the rule is overridden)",
    ),
    (
        "empty-reason",
        HEAD + '[[episode]]\nepisode = 1\nend_frame = 10\nreason = "  "\n',
        "episode[0].reason: must be a non-empty string saying why",
    ),
    (
        "episode-and-file",
        HEAD + '[[episode]]\nepisode = 1\nfile = "e.mcap"\nend_frame = 10\nreason = "r"\n',
        "episode[0]: give episode or file, not both",
    ),
    (
        "neither-episode-nor-file",
        HEAD + '[[episode]]\nend_frame = 10\nreason = "r"\n',
        "episode[0]: missing 'episode' (source episode index) or 'file' (MCAP file name)",
    ),
    (
        "episode-negative",
        HEAD + '[[episode]]\nepisode = -1\nend_frame = 10\nreason = "r"\n',
        "episode[0].episode: must be a source episode index ≥ 0, got -1",
    ),
    (
        "episode-string",
        HEAD + '[[episode]]\nepisode = "3"\nend_frame = 10\nreason = "r"\n',
        "episode[0].episode: must be a source episode index ≥ 0, got string",
    ),
    (
        "file-empty",
        HEAD + '[[episode]]\nfile = ""\nend_frame = 10\nreason = "r"\n',
        "episode[0].file: must be a non-empty MCAP file name",
    ),
    (
        "sets-nothing",
        HEAD + '[[episode]]\nepisode = 1\nreason = "r"\n',
        "episode[0]: sets neither start nor end (start_frame / start_s / end_frame / end_s)",
    ),
    (
        "frame-and-seconds",
        HEAD + '[[episode]]\nepisode = 1\nend_frame = 10\nend_s = 1.0\nreason = "r"\n',
        "episode[0]: give end_frame or end_s, not both",
    ),
    (
        "end-not-after-start",
        HEAD + '[[episode]]\nepisode = 1\nstart_s = 2\nend_frame = 100\nreason = "r"\n',
        "episode[0]: end (end_frame = 100) is not after start (start_s = 2 (frame 100))",
    ),
    (
        "negative-start-s",
        HEAD + '[[episode]]\nepisode = 1\nstart_s = -0.5\nreason = "r"\n',
        "episode[0].start_s: start_s = -0.5 is outside the recording (< 0)",
    ),
    (
        "negative-end-frame",
        HEAD + '[[episode]]\nepisode = 1\nend_frame = -2\nreason = "r"\n',
        "episode[0].end_frame: end_frame = -2 is outside the recording (< 0)",
    ),
    (
        "frame-float",
        HEAD + '[[episode]]\nepisode = 1\nend_frame = 2.5\nreason = "r"\n',
        "episode[0].end_frame: must be an integer frame, got float",
    ),
    (
        "seconds-string",
        HEAD + '[[episode]]\nepisode = 1\nend_s = "2"\nreason = "r"\n',
        "episode[0].end_s: must be a number of seconds, got string",
    ),
    (
        "duplicate",
        HEAD + ENTRY + '[[episode]]\nepisode = 1\nstart_frame = 3\nreason = "again"\n',
        "episode[1]: episode 1 already has an override at episode[0]",
    ),
    (
        "duplicate-file",
        HEAD
        + '[[episode]]\nfile = "a/e.mcap"\nend_frame = 3\nreason = "r"\n[[episode]]\nfile = "b/e.mcap"\nend_frame = 4\nreason = "r"\n',
        "episode[1]: file 'b/e.mcap' already has an override at episode[0]",
    ),
]


@pytest.mark.parametrize(("text", "expected"), [(t, e) for _, t, e in LOAD_CASES], ids=[c[0] for c in LOAD_CASES])
def test_load_error(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(RulesError) as info:
        load_overrides(path)
    assert str(info.value) == f"{path}: {expected}"
    assert "\n" not in str(info.value)


def test_task_mismatch(tmp_path: Path) -> None:
    path = write(tmp_path, 'task = "cabinet"\n' + ENTRY)
    with pytest.raises(RulesError) as info:
        load_overrides(path, task="wash_pan")
    assert str(info.value) == f"{path}: task: overrides are for task 'cabinet' but the rules are for 'wash_pan'"
    with pytest.raises(RulesError):
        load_overrides(path).check_task(load_rules(RULES_DIR / "wash_pan.toml").task)
    load_overrides(path).check_task("cabinet")


def test_episode_not_in_batch(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD)
    batch = batch_index([(3, "episode_3.mcap", 1000), (5, "episode_5.mcap", 1000)])
    with pytest.raises(RulesError) as info:
        load_overrides(path, frame_counts=batch)
    assert str(info.value) == (
        f"{path}: episode[1]: file 'out/wash_pan/episode_9.mcap' is not in this batch "
        "(episodes 3, 5; files episode_3.mcap, episode_5.mcap)"
    )
    with pytest.raises(RulesError) as info:
        load_overrides(path, frame_counts={5: 100, "episode_9.mcap": 1000})
    assert str(info.value) == f"{path}: episode[0]: episode 3 is not in this batch (episodes 5; files episode_9.mcap)"


def test_override_outside_recording_at_load(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD)
    batch = batch_index([(3, "episode_3.mcap", 700), (5, "episode_5.mcap", 1000), (9, "episode_9.mcap", 1000)])
    with pytest.raises(RulesError) as info:
        load_overrides(path, frame_counts=batch)
    assert str(info.value) == (
        f"{path}: episode[0].end_s: end_s = 15 (frame 750) is outside the recording of episode 3 "
        "(700 frames, last frame 699)"
    )
    ov = load_overrides(write(tmp_path, HEAD + '[[episode]]\nepisode = 1\nend_frame = 10\nreason = "r"\n'))
    with pytest.raises(RulesError) as info:
        ov.validate_against({1: 10})
    assert str(info.value).endswith(
        "episode[0].end_frame: end_frame = 10 is outside the recording of episode 1 (10 frames, last frame 9)"
    )


def test_overrides_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(RulesError) as info:
        load_overrides(tmp_path / "x.overrides.toml")
    assert str(info.value) == f"{tmp_path / 'x.overrides.toml'}: overrides file not found"


def test_empty_overrides_file_is_valid(tmp_path: Path) -> None:
    ov = load_overrides(write(tmp_path, HEAD), frame_counts={})
    assert ov.entries == () and ov.for_episode(0) is None
