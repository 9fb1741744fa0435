"""`mcapprog export lerobot`: rule-based progress as lerobot 0.6.1's RA-BC `sarm_progress.parquet`.

A LeRobot dataset written by lerobot's own writer (the sample generator) is converted, annotated,
exported, and the file is loaded by lerobot's RA-BC sample weighter (`make_sample_weighter`),
whose weights for a batch of real dataset indices are checked against the paper's formula.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import RULES, assert_one_line_error, run_app

from mcaptools.episode.reader import EpisodeReader

SEGMENTS = {0: (20, 70), 1: (30, 80)}  # frames; LeRobot episodes have no base, so overrides set them
CHUNK = 10


def _refused(r, *needles: str) -> None:
    assert r.returncode != 0
    assert_one_line_error(r.stderr, *needles)


@pytest.fixture(scope="module")
def exported(sample_lerobot, tmp_path_factory: pytest.TempPathFactory):
    base = tmp_path_factory.mktemp("export")
    root = base / "aloha_mobile_cabinet"
    shutil.copytree(sample_lerobot.root, root)  # copy2 keeps mtimes: same source fingerprint
    r = run_app("convert", root, "--out", base / "mcap")
    assert r.returncode == 0, r.stderr
    overrides = base / "lerobot.overrides.toml"
    overrides.write_text(
        'task = "cabinet"\n'
        + "".join(
            f'[[episode]]\nepisode = {e}\nstart_frame = {s}\nend_frame = {t}\nreason = "set from the video"\n'
            for e, (s, t) in SEGMENTS.items()
        )
    )
    mcaps = base / "mcap" / "cabinet"
    r = run_app("annotate", mcaps, "--rules", RULES / "cabinet.toml", "--overrides", overrides)
    assert r.returncode == 0, r.stderr
    r = run_app("export", "lerobot", root, "--from", mcaps)
    assert r.returncode == 0, r.stderr
    return root, mcaps


def test_progress_file_matches_dataset_and_labels(exported) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, mcaps = exported
    table = pq.read_table(root / "sarm_progress.parquet")
    assert table.schema.names == ["index", "episode_index", "frame_index", "progress_sparse"]
    assert [str(t) for t in table.schema.types] == ["int64", "int64", "int64", "float"]
    df = table.to_pandas()
    ds = LeRobotDataset("x/y", root=root, video_backend="pyav")
    data = pq.read_table(
        next((root / "data").rglob("*.parquet")), columns=["index", "episode_index", "frame_index"]
    ).to_pandas()
    assert len(df) == len(data) == ds.num_frames
    np.testing.assert_array_equal(
        df[["index", "episode_index", "frame_index"]].to_numpy(), data.sort_values("index").to_numpy()
    )
    for ep, (s, e) in SEGMENTS.items():
        p = df[df.episode_index == ep].sort_values("frame_index")["progress_sparse"].to_numpy()
        np.testing.assert_array_equal(p, EpisodeReader(mcaps / f"episode_{ep}.mcap").progress())
        assert (p[:s] == 0).all() and (p[e + 1 :] == 1).all() and p[(s + e) // 2] == pytest.approx(0.5, abs=0.02)


def test_lerobot_rabc_weighter_reads_it(exported) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.sample_weighting import SampleWeightingConfig, make_sample_weighter

    root, _ = exported
    policy = SimpleNamespace(config=SimpleNamespace(chunk_size=CHUNK))  # all RA-BC reads of a policy
    weighter = make_sample_weighter(
        SampleWeightingConfig(type="rabc"), policy, torch.device("cpu"), dataset_root=str(root)
    )
    assert type(weighter).__name__ == "RABCWeights"
    ds = LeRobotDataset("x/y", root=root, video_backend="pyav")
    assert weighter.get_stats()["num_frames"] == ds.num_frames
    # a batch as a training loop sees it: dataset items' global indices
    picks = [5, 40, 65, 95, 100 + 10, 100 + 50, 100 + 99]
    batch = {"index": torch.stack([ds.hf_dataset[i]["index"] for i in picks])}
    weights, stats = weighter.compute_batch_weights(batch)
    # the paper's Eq. 8-9 on the labels, independently: Δ = p[t+chunk] − p[t] within the episode
    df = pq.read_table(root / "sarm_progress.parquet").to_pandas()
    prog, eps = df.progress_sparse.to_numpy(np.float64), df.episode_index.to_numpy()
    end = {e: int(np.flatnonzero(eps == e).max()) for e in set(eps)}
    delta = np.array([prog[min(i + CHUNK, end[eps[i]])] - prog[i] for i in range(len(prog))])
    mu, sigma = max(delta.mean(), 0.0), max(delta.std(), 1e-6)
    d = delta[picks]
    soft = np.clip((d - (mu - 2 * sigma)) / (4 * sigma + 1e-6), 0, 1)
    raw = np.where(d > 0.01, 1.0, np.where(d >= 0, soft, 0.0))
    assert stats["num_full_weight"] == int((d > 0.01).sum()) == 3  # inside the segments
    np.testing.assert_allclose(weights.numpy(), raw * len(raw) / (raw.sum() + 1e-6), rtol=1e-5)
    assert weights[1] > weights[0] and weights[1] > weights[3]  # progressing frames weigh more than idle ones


def test_refusals_leave_nothing(exported, converted_hdf5: Path, tmp_path: Path) -> None:
    root, mcaps = exported
    # an existing file is not replaced by surprise
    r = run_app("export", "lerobot", root, "--from", mcaps)
    _refused(r, "sarm_progress.parquet", "--overwrite")
    before = (root / "sarm_progress.parquet").read_bytes()
    # MCAPs of another dataset
    r = run_app("export", "lerobot", root, "--from", converted_hdf5, "--overwrite")
    _refused(r, "episode_0.mcap", "another dataset")
    # an episode missing
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(mcaps / "episode_0.mcap", one)
    r = run_app("export", "lerobot", root, "--from", one, "--overwrite")
    _refused(r, "no MCAP for dataset episode(s) 1")
    # not predicted yet
    r = run_app("export", "lerobot", root, "--from", mcaps, "--overwrite", "--predicted")
    _refused(r, "no /progress/predicted channel")
    # the dataset changed since convert (a video rewritten): fingerprints differ
    other = tmp_path / "aloha_mobile_cabinet"
    shutil.copytree(root, other)
    video = next((other / "videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes() + b"\0")
    r = run_app("export", "lerobot", other, "--from", mcaps, "--overwrite")
    _refused(r, "source fingerprint does not match")
    assert (root / "sarm_progress.parquet").read_bytes() == before
    assert sorted(p.name for p in root.iterdir()) == [
        "data",
        "meta",
        "sample_truth.json",
        "sarm_progress.parquet",
        "videos",
    ]
    r = run_app("export", "lerobot", tmp_path, "--from", mcaps)
    _refused(r, "not a LeRobot dataset")
