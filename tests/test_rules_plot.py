"""The per-episode detection plot is a real PNG of plausible size."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from mcaptools.contract import JOINT_NAMES, Signals
from mcaptools.rules import load_overrides, load_rules
from mcaptools.rules.engine import detect, resolve
from mcaptools.rules.plot import plot_detection

RULES_DIR = Path(__file__).resolve().parents[1] / "rules"
J = JOINT_NAMES.index
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    assert data.rstrip(b"\x00")[-8:-4] == b"IEND"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def cabinet_signals() -> Signals:
    z = np.zeros((1000, 14), np.float32)
    velocity = z.copy()
    velocity[300:800, J("right_elbow")] = -1.0
    velocity[300:600, J("left_shoulder")] = 0.8
    base = np.zeros((1000, 2), np.float32)
    base[30, 0] = 0.5
    base[100:300, 0] = 0.5
    return Signals(position=z, velocity=velocity, effort=z, action=z, base=base)


def test_plot_detection_writes_a_png(tmp_path: Path) -> None:
    rules = load_rules(RULES_DIR / "cabinet.toml")
    signals = cabinet_signals()
    det = detect(rules, signals)
    segment = resolve(det, None, signals.frame_count)
    out = plot_detection(rules, signals, det, segment, tmp_path / "plots" / "episode_0.png", "cabinet episode 0")
    assert out == tmp_path / "plots" / "episode_0.png"
    width, height = png_size(out)
    assert width == 1200 and 400 <= height <= 1200  # two panels at 100 dpi
    assert 20_000 < out.stat().st_size < 2_000_000
    assert not list(out.parent.glob(".mcapprog-tmp-*"))


def test_plot_with_override_and_no_segment(tmp_path: Path) -> None:
    rules = load_rules(RULES_DIR / "cabinet.toml")
    signals = cabinet_signals()
    ov_path = tmp_path / "cabinet.overrides.toml"
    ov_path.write_text('task = "cabinet"\n[[episode]]\nepisode = 0\nstart_frame = 90\nreason = "by eye"\n')
    override = load_overrides(ov_path).for_episode(0)
    det = detect(rules, signals, override=override)
    segment = resolve(det, override, signals.frame_count)
    with_override = plot_detection(rules, signals, det, segment, tmp_path / "a.png", "override")
    assert png_size(with_override)[0] == 1200

    idle = Signals(*(np.zeros((500, 14), np.float32),) * 4, base=np.zeros((500, 2), np.float32))
    never = detect(rules, idle)
    assert never.status == "no start found"
    empty = plot_detection(rules, idle, never, None, tmp_path / "b.png", "nothing found")
    assert png_size(empty)[0] == 1200 and empty.stat().st_size > 10_000
