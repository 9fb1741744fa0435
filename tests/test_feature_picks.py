"""The frames the normaliser and the projection are computed from, and computing them only once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from progress_model.dataset import find_episodes
from progress_model.features import ComputedFeatures, PickedFeatures, feature_pca, feature_stats, frame_picks
from progress_model.model import ModelConfig, build_model

CAMS = ("cam_high", "cam_left_wrist")


class Counting:
    """A real feature source that counts the frames it is asked to compute."""

    def __init__(self, source: ComputedFeatures) -> None:
        self.source, self.frames = source, 0

    def get(self, ep: int, frames: np.ndarray) -> torch.Tensor:
        self.frames += len(frames)
        return self.source.get(ep, frames)


def test_picks_are_evenly_spaced_and_capped(sample: list[Path]) -> None:
    refs = find_episodes(sample[:4], CAMS)
    assert [list(p) for p in frame_picks(refs)] == [list(r.frames) for r in refs]
    picks = frame_picks(refs, 8)
    assert all(len(p) == 8 and p[0] == r.start and p[-1] == r.end for p, r in zip(picks, refs, strict=True))
    assert sum(len(p) for p in frame_picks(refs, 8, total=12)) == 4 * 3  # the total cap wins


def test_stats_and_projection_compute_each_picked_frame_once(sample: list[Path]) -> None:
    refs = find_episodes(sample[:4], CAMS)
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="tiny", weights="none", cameras=CAMS)).eval()
    picks = frame_picks(refs, 6)
    direct = Counting(ComputedFeatures(model, refs, CAMS))
    mean, std = feature_stats(direct, picks)
    proj = feature_pca(direct, picks, mean, 1 / (std + 1e-2), 5)
    assert direct.frames == 24 * (1 + len(CAMS))  # the stats, then one pass per view: recomputed each time

    once = Counting(ComputedFeatures(model, refs, CAMS))
    held = PickedFeatures(once, picks)
    mean2, std2 = feature_stats(held, picks)
    proj2 = feature_pca(held, picks, mean2, 1 / (std2 + 1e-2), 5)
    assert once.frames == 24  # every picked frame through the backbone once
    # the same statistics and directions, up to the fp16 the rows are held in (as cached)
    assert torch.allclose(mean, mean2, atol=2e-3) and torch.allclose(std, std2, atol=2e-3)
    cos = torch.nn.functional.cosine_similarity(proj, proj2, dim=1)
    assert (cos.abs() > 0.99).all(), cos
