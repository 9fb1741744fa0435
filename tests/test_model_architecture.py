"""The model: shapes, SPP lengths, causality, carried state, frozen backbone."""

from __future__ import annotations

import pytest
import torch

from progress_model.errors import ModelError
from progress_model.model import (
    BACKBONES,
    Backbone,
    ModelConfig,
    ProgressModel,
    build_model,
    spp,
    spp_length,
)

TWO = ("cam_high", "cam_left_wrist")


def tiny(**kw: object) -> ProgressModel:
    torch.manual_seed(0)
    kw.setdefault("pca", 0)  # the paper's input: the SPP vector itself (a projection needs fitting)
    return build_model(ModelConfig(backbone="tiny", weights="none", cameras=TWO, **kw))  # type: ignore[arg-type]


def test_spp_lengths_match_the_measured_backbones() -> None:
    # feature maps 512×7×7, 1280×7×7, 2048×7×7, 768×14×14 → C·(1+4+9)
    assert spp_length("resnet18", (1, 2, 3)) == 7168
    assert spp_length("mobilenet_v2", (1, 2, 3)) == 17920
    assert spp_length("resnet152", (1, 2, 3)) == 28672
    assert spp_length("vit_b_16", (1, 2, 3)) == 10752
    x = torch.arange(2 * 3 * 6 * 6, dtype=torch.float32).view(2, 3, 6, 6)
    out = spp(x, (1, 2, 3))
    assert out.shape == (2, 3 * 14)
    assert out[0, 0] == x[0, 0].max()  # level 1 is the global max of each channel


@pytest.mark.parametrize("name", ["resnet18", "vit_b_16"])
def test_torchvision_backbones_give_their_feature_maps(name: str) -> None:
    torch.manual_seed(0)
    bb = Backbone(name).eval()
    with torch.no_grad():
        fmap = bb(torch.randint(0, 256, (1, 3, 224, 224), dtype=torch.uint8))
    side = 14 if name == "vit_b_16" else 7  # ViT: patch tokens without CLS on a 14×14 grid
    assert fmap.shape == (1, BACKBONES[name].channels, side, side)


def test_forward_frames_and_features_agree() -> None:
    m = tiny().eval()
    frames = torch.randint(0, 256, (2, 5, 2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        y, (h, c, peak) = m(frames)
        feats = m.features(frames.flatten(0, 2)).view(2, 5, 2, -1)
        y2, _ = m(feats)
    assert y.shape == (2, 5) and h.shape == (2, 2, 32) and c.shape == (2, 2, 32) and peak.shape == (2,)
    assert torch.allclose(y, y2, atol=1e-6)
    assert ((y >= 0) & (y <= 1)).all()


def test_causal_and_state_carries_across_calls() -> None:
    m = tiny().eval()
    feats = torch.randn(1, 12, 2, m.cfg.feature_dim)
    with torch.no_grad():
        full, _ = m(feats)
        changed = feats.clone()
        changed[:, 8:] = torch.randn_like(changed[:, 8:])
        y_changed, _ = m(changed)
        first, state = m(feats[:, :5])
        rest, _ = m(feats[:, 5:], state)
    assert torch.allclose(full[:, :8], y_changed[:, :8])  # the future does not change the past
    assert torch.allclose(torch.cat([first, rest], 1), full, atol=1e-6)  # online == offline


def test_frozen_backbone_is_not_trained() -> None:
    m = tiny()
    assert not any(p.requires_grad for p in m.backbone.parameters())
    m.train()
    assert not m.backbone.training and m.view_fc.training
    y, _ = m(torch.randint(0, 256, (1, 3, 2, 3, 64, 64), dtype=torch.uint8))
    y.sum().backward()
    assert all(p.grad is None for p in m.backbone.parameters())
    ft = tiny(finetune=True)
    y, _ = ft(torch.randint(0, 256, (1, 3, 2, 3, 64, 64), dtype=torch.uint8))
    y.sum().backward()
    assert all(p.grad is not None for p in ft.backbone.parameters())


def test_one_fc512_per_view_and_the_paper_sizes() -> None:
    cfg = ModelConfig(backbone="resnet18", weights="none", pca=0)  # the paper's: no projection
    m = ProgressModel(cfg)
    assert len(m.view_fc) == 3 and m.view_fc[0].in_features == 7168 and m.view_fc[0].out_features == 512
    assert m.fused_fc.in_features == 3 * 512 and m.fused_fc.out_features == 64
    assert m.lstm.hidden_size == 32 and m.lstm.num_layers == 2 and m.drop.p == 0.5


def test_unknown_backbone_and_bad_sizes_are_one_line_errors() -> None:
    with pytest.raises(ModelError, match="unknown backbone 'resnet19'") as e:
        ModelConfig(backbone="resnet19")
    assert "\n" not in str(e.value)
    with pytest.raises(ModelError, match="224"):
        ModelConfig(backbone="vit_b_16", input_size=112)


def test_packed_training_head_matches_the_padded_one() -> None:
    m = tiny().eval()
    a, b = torch.randn(7, 2, m.cfg.feature_dim), torch.randn(4, 2, m.cfg.feature_dim)
    packed = m.packed_head(torch.cat([a, b]), [7, 4])
    with torch.no_grad():
        ya, _ = m.head(a[None])
        yb, _ = m.head(b[None])
    assert packed.shape == (2, 7)
    assert torch.allclose(packed[0], ya[0], atol=1e-6) and torch.allclose(packed[1, :4], yb[0], atol=1e-6)
