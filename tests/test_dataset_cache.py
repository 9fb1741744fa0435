"""The frozen-backbone feature cache: values, keys, resuming after SIGKILL, report and clear."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from mcaptools import contract
from progress_model.cache import Extractor, FeatureCache, bf16_supported, cache_report, clear_cache, extract
from progress_model.dataset import FrameDataset, find_episodes
from progress_model.model import ModelConfig, build_model

CAMS = list(contract.CAMERAS)


def tiny(seed: int = 0, size: int = 0, levels: tuple[int, ...] = (1, 2, 3)) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_model(ModelConfig(backbone="tiny", weights="none", input_size=size, spp_levels=levels))


def test_cached_rows_are_the_backbone_features(tmp_path: Path, sample: list[Path]) -> None:
    refs = find_episodes(sample[:2], CAMS)
    model = tiny().eval()
    cache = FeatureCache(tmp_path / "c")
    ext = Extractor.of(model, "fp32")
    frames = [r.frames[:50] for r in refs]
    assert cache.fill(model, refs, CAMS, frames, ext, batch_size=16) == 2 * 50 * 3
    assert cache.fill(model, refs, CAMS, frames, ext) == 0  # all there: nothing recomputed
    got = torch.from_numpy(np.asarray(cache.read(refs[1], "cam_left_wrist", ext)[frames[1]])).float()
    x = FrameDataset(refs, ["cam_left_wrist"], 64, [(1, int(k)) for k in frames[1]])
    want = extract(model, torch.stack([x[i][0] for i in range(len(x))]), "fp32")
    assert torch.allclose(got, want, rtol=2e-3, atol=2e-3)  # fp16 storage
    assert cache.read(refs[1], "cam_left_wrist", ext).dtype == np.float16
    # only what was asked is computed; the rest of the episode's rows stay unfilled
    assert len(cache.missing(refs[0], "cam_high", ext, refs[0].frames)) == refs[0].length - 50


def test_key_covers_everything_that_changes_features(sample: list[Path]) -> None:
    ref = find_episodes(sample[:1], CAMS)[0]
    base = Extractor.of(tiny(0), "fp32")
    keys = {
        base.key(ref.image_digest, "cam_high"),
        base.key(ref.image_digest, "cam_left_wrist"),
        base.key("another-episode-digest", "cam_high"),
        Extractor.of(tiny(1), "fp32").key(ref.image_digest, "cam_high"),  # other weights
        Extractor.of(tiny(0, size=96), "fp32").key(ref.image_digest, "cam_high"),  # other input size
        Extractor.of(tiny(0), "bf16").key(ref.image_digest, "cam_high"),  # other precision
        Extractor.of(tiny(0, levels=(1, 2)), "fp32").key(ref.image_digest, "cam_high"),  # other SPP levels
    }
    assert len(keys) == 7
    # torchvision backbones hash too (BatchNorm's 0-d counters included)
    r18 = build_model(ModelConfig(backbone="resnet18", weights="none"))
    assert Extractor.of(r18, "fp32").dim == 7168 and len(Extractor.of(r18, "fp32").weights_sha256) == 64
    assert Extractor.of(tiny(0), "fp32").key(ref.image_digest, "cam_high") == base.key(ref.image_digest, "cam_high")


KILLER = textwrap.dedent(
    """
    import os, signal, sys, torch
    from progress_model.cache import Extractor, FeatureCache
    from progress_model.dataset import find_episodes
    from progress_model.model import ModelConfig, build_model
    refs = find_episodes(sys.argv[2:], ["cam_high"])
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="tiny", weights="none"))
    def on_batch(done, total):
        if done >= 3 * 16:
            os.kill(os.getpid(), signal.SIGKILL)  # die mid-extraction, no cleanup
    FeatureCache(sys.argv[1]).fill(model, refs, ["cam_high"], [r.frames for r in refs],
                                   Extractor.of(model, "fp32"), batch_size=16, on_batch=on_batch)
    """
)


def test_extraction_killed_midway_resumes(tmp_path: Path, sample: list[Path]) -> None:
    root = tmp_path / "cache"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(root), str(sample[0])], capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    ref = find_episodes(sample[:1], ["cam_high"])[0]
    model = tiny(0).eval()
    ext = Extractor.of(model, "fp32")
    cache = FeatureCache(root)
    left = cache.missing(ref, "cam_high", ext, ref.frames)
    assert len(left) == ref.length - 3 * 16  # three flushed batches survived the kill
    assert cache.fill(model, [ref], ["cam_high"], [ref.frames], ext) == len(left)
    clean = FeatureCache(tmp_path / "clean")
    clean.fill(model, [ref], ["cam_high"], [ref.frames], ext)
    resumed = np.asarray(cache.read(ref, "cam_high", ext)[ref.frames])
    assert np.array_equal(resumed, np.asarray(clean.read(ref, "cam_high", ext)[ref.frames]))


def test_report_and_clear(tmp_path: Path, sample: list[Path]) -> None:
    refs = find_episodes(sample[:1], ["cam_high"])
    model = tiny().eval()
    root = tmp_path / "c"
    FeatureCache(root).fill(model, refs, ["cam_high"], [refs[0].frames[:40]], Extractor.of(model, "fp32"))
    rep = cache_report(root)
    assert rep["entries"] == 1 and rep["frames"] == 40 and rep["bytes"] > 0
    assert rep["by_backbone"]["tiny"]["entries"] == 1
    assert clear_cache(root) == rep["bytes"]
    assert cache_report(root)["entries"] == 0
    assert clear_cache(tmp_path / "never-made") == 0


@pytest.mark.skipif(not bf16_supported(torch.device("cpu")), reason="this CPU has no native bf16 (oneDNN)")
def test_bf16_channels_last_extraction_is_close_to_fp32(sample: list[Path]) -> None:
    model = tiny().eval()
    x = torch.randint(0, 256, (8, 3, 64, 64), dtype=torch.uint8)
    a = extract(model, x, "fp32")
    b = extract(model, x, "bf16")
    assert torch.nn.functional.cosine_similarity(a, b).min() > 0.99
