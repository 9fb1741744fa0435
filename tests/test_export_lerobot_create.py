"""`mcapprog export lerobot NEW_ROOT --from MCAP_DIR --create`: a LeRobot v3.0 dataset made from
annotated MCAPs of HDF5 recordings, through lerobot's own writer, with sarm_progress.parquet.

Sample HDF5 episodes (the recorder's layout, with joint velocity and base) are converted,
annotated and exported; the dataset is opened with lerobot's `LeRobotDataset` (offline, local
root), its progress file goes through lerobot's RA-BC weighter, and `mcapprog convert` of the new
dataset gives back the original signals.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import RULES, assert_one_line_error, run_app

from mcaptools import contract
from mcaptools.episode.reader import EpisodeReader

FRAMES = 100
CHUNK = 10


def _rgb(reader: EpisodeReader, cam: str, t: int) -> np.ndarray:
    """True-colour RGB of an MCAP frame (the episode's recorded channel order honoured)."""
    img = cv2.imdecode(np.frombuffer(reader.jpeg(cam, t), np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if reader.info.color_order == "BGR" else img


@pytest.fixture(scope="module")
def created(tmp_path_factory: pytest.TempPathFactory):
    from mcaptools.sample.generate import generate

    base = tmp_path_factory.mktemp("create")
    generate(base / "h5" / "aloha_mobile_cabinet", count=2, task="cabinet", frames=FRAMES, seed=11)
    r = run_app("convert", base / "h5" / "aloha_mobile_cabinet", "--out", base / "mcap")
    assert r.returncode == 0, r.stderr
    mcaps = base / "mcap" / "cabinet"
    r = run_app("annotate", mcaps, "--rules", RULES / "cabinet.toml")
    assert r.returncode == 0, r.stderr
    root = base / "out" / "aloha_mobile_cabinet"
    r = run_app("export", "lerobot", root, "--from", mcaps, "--create", "--repo-id", "me/cabinet")
    assert r.returncode == 0, r.stderr
    assert "created" in r.stdout and "2 episodes, 200 frames" in r.stdout
    return root, mcaps


def test_lerobot_opens_it_with_the_recorded_signals_and_images(created) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, mcaps = created
    ds = LeRobotDataset("me/cabinet", root=root, video_backend="pyav")
    assert ds.meta.info.codebase_version == "v3.0" and ds.fps == contract.FPS
    assert ds.num_episodes == 2 and ds.num_frames == 2 * FRAMES
    cams = [f"observation.images.{c}" for c in contract.CAMERAS]
    assert ds.meta.video_keys == cams
    for key in ("observation.state", "action", "observation.velocity", "observation.effort"):
        assert ds.features[key]["names"] == list(contract.JOINT_NAMES), key
    assert ds.features["observation.base_velocity"]["names"] == ["linear", "angular"]
    table = ds.hf_dataset.with_format("numpy")
    for ep in (0, 1):
        with EpisodeReader(mcaps / f"episode_{ep}.mcap") as r:
            sig = r.signals()
        rows = np.flatnonzero(np.asarray(table["episode_index"]) == ep)
        assert len(rows) == FRAMES
        for key, want in (
            ("observation.state", sig.position),
            ("action", sig.action),
            ("observation.velocity", sig.velocity),
            ("observation.effort", sig.effort),
            ("observation.base_velocity", sig.base),
        ):
            np.testing.assert_array_equal(np.stack(table[key])[rows], want, err_msg=key)
    # frames decode close to the recorded JPEGs, in true RGB (a red/blue swap would be far off)
    for i in (3, FRAMES + 57):
        item = ds[i]
        ep, t = int(item["episode_index"]), int(item["frame_index"])
        assert item["task"] == contract.TASK_TEXT["cabinet"]
        with EpisodeReader(mcaps / f"episode_{ep}.mcap") as r:
            for cam, key in zip(contract.CAMERAS, cams):
                got = (item[key].permute(1, 2, 0).numpy() * 255).round().astype(np.int16)
                src = _rgb(r, cam, t).astype(np.int16)
                err = np.abs(got - src).mean()
                assert err < 4, (cam, i, err)  # AV1 (crf 30) of the JPEG frames: ~2 levels here
                # channel order: red minus blue kept (a swap flips its sign; the scenes are warm-lit)
                red_blue = (src[..., 0] - src[..., 2]).mean()
                assert abs((got[..., 0] - got[..., 2]).mean() - red_blue) < 1.5 and abs(red_blue) > 3, cam


def test_progress_file_beside_it_feeds_lerobots_rabc_weighter(created) -> None:
    from lerobot.utils.sample_weighting import SampleWeightingConfig, make_sample_weighter

    root, mcaps = created
    df = pq.read_table(root / "sarm_progress.parquet").to_pandas()
    assert list(df.columns) == ["index", "episode_index", "frame_index", "progress_sparse"]
    np.testing.assert_array_equal(df["index"], np.arange(2 * FRAMES))
    for ep in (0, 1):
        with EpisodeReader(mcaps / f"episode_{ep}.mcap") as r:
            np.testing.assert_array_equal(df[df.episode_index == ep].progress_sparse.to_numpy(), r.progress())
    policy = SimpleNamespace(config=SimpleNamespace(chunk_size=CHUNK))
    weighter = make_sample_weighter(
        SampleWeightingConfig(type="rabc"), policy, torch.device("cpu"), dataset_root=str(root)
    )
    assert weighter.get_stats()["num_frames"] == 2 * FRAMES
    picks = [2, 50, 60, 95, FRAMES + 10, FRAMES + 55]
    weights, stats = weighter.compute_batch_weights({"index": torch.tensor(picks)})
    prog, eps = df.progress_sparse.to_numpy(np.float64), df.episode_index.to_numpy()
    end = {e: int(np.flatnonzero(eps == e).max()) for e in set(eps)}
    delta = np.array([prog[min(i + CHUNK, end[eps[i]])] - prog[i] for i in range(len(prog))])
    mu, sigma = max(delta.mean(), 0.0), max(delta.std(), 1e-6)
    d = delta[picks]
    raw = np.where(d > 0.01, 1.0, np.where(d >= 0, np.clip((d - (mu - 2 * sigma)) / (4 * sigma + 1e-6), 0, 1), 0.0))
    assert stats["num_full_weight"] == int((d > 0.01).sum()) >= 2  # frames inside the annotated segments
    np.testing.assert_allclose(weights.numpy(), raw * len(raw) / (raw.sum() + 1e-6), rtol=1e-5)


def test_convert_of_the_new_dataset_gives_back_the_signals(created, tmp_path: Path) -> None:
    root, mcaps = created
    r = run_app("convert", root, "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    for ep in (0, 1):
        with (
            EpisodeReader(mcaps / f"episode_{ep}.mcap") as a,
            EpisodeReader(tmp_path / "cabinet" / f"episode_{ep}.mcap") as b,
        ):
            assert b.info.source_format == "lerobot" and b.info.frame_count == FRAMES
            assert (
                b.info.absent == a.info.absent == () and b.info.derived == {}
            )  # velocity and base read back as recorded
            sa, sb = a.signals(), b.signals()
            for f in ("position", "velocity", "effort", "action", "base"):
                np.testing.assert_array_equal(getattr(sb, f), getattr(sa, f), err_msg=f)
            for t in (0, FRAMES - 1):
                assert np.abs(_rgb(b, "cam_left_wrist", t).astype(int) - _rgb(a, "cam_left_wrist", t)).mean() < 4


def test_refusals_write_nothing(created, sample_lerobot, tmp_path: Path) -> None:
    from mcaptools.sample.generate import generate

    root, mcaps = created
    before = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    # an existing dataset is never overwritten
    r = run_app("export", "lerobot", root, "--from", mcaps, "--create")
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(root), "exists; --create writes a new dataset")
    r = run_app("export", "lerobot", tmp_path / "ds", "--from", mcaps, "--create", "--overwrite")
    assert r.returncode != 0
    assert_one_line_error(r.stderr, "never overwrites")
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == before
    # an episode not annotated yet (here from the LeRobot copy: no base, derived velocity)
    r = run_app("convert", sample_lerobot.root, "--episodes", "0", "--out", tmp_path / "lr")
    assert r.returncode == 0, r.stderr
    other = tmp_path / "lr" / "cabinet" / "episode_0.mcap"
    r = run_app("export", "lerobot", tmp_path / "ds", "--from", other.parent, "--create")
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(other), "no /progress channel (run annotate first)")
    # one dataset has one feature set and one camera set
    overrides = tmp_path / "set.toml"
    overrides.write_text(
        'task = "cabinet"\n[[episode]]\nepisode = 0\nstart_frame = 20\nend_frame = 70\nreason = "test"\n'
    )
    r = run_app("annotate", other, "--rules", RULES / "cabinet.toml", "--overrides", overrides)
    assert r.returncode == 0, r.stderr
    shutil.copytree(mcaps, tmp_path / "mixed" / "a")
    shutil.copytree(other.parent, tmp_path / "mixed" / "b")
    r = run_app("export", "lerobot", tmp_path / "ds", "--from", tmp_path / "mixed", "--create")
    assert r.returncode != 0
    odd = str(tmp_path / "mixed" / "b" / "episode_0.mcap")
    assert_one_line_error(r.stderr, f"{odd}: has no recorded joint velocity", "one feature set")
    generate(tmp_path / "h5" / "cabinet", count=1, task="cabinet", frames=FRAMES, seed=12, variant="static4")
    r = run_app("convert", tmp_path / "h5" / "cabinet", "--out", tmp_path / "four")
    assert r.returncode == 0, r.stderr
    four = tmp_path / "four" / "cabinet" / "episode_0.mcap"
    r = run_app("annotate", four, "--rules", RULES / "cabinet.toml", "--overrides", overrides)
    assert r.returncode == 0, r.stderr
    shutil.copytree(mcaps, tmp_path / "four" / "a")
    r = run_app("export", "lerobot", tmp_path / "ds", "--from", tmp_path / "four", "--create")
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(four), "cameras cam_high,cam_low,", "one camera set")
    # not MCAPs at all
    r = run_app("export", "lerobot", tmp_path / "ds", "--from", tmp_path / "nothing", "--create")
    assert r.returncode != 0
    assert_one_line_error(r.stderr, "nothing")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "four",
        "h5",
        "lr",
        "mixed",
        "set.toml",
    ]  # no dataset, no temp
