"""The head's dropout (model.MaskDropout): nn.Dropout's function with a cheaper mask on the CPU."""

from __future__ import annotations

import torch

from progress_model.model import MaskDropout


def test_training_zeroes_p_of_the_entries_and_rescales_the_rest() -> None:
    torch.manual_seed(0)
    drop = MaskDropout(0.3).train()
    x = torch.rand(200_000) + 0.5
    x.requires_grad_(True)
    y = drop(x)
    kept = y != 0
    share = 1 - kept.double().mean().item()
    assert abs(share - 0.3) < 0.005  # binomial sd ≈ 0.001
    assert torch.allclose(y[kept], x[kept] / 0.7)
    y.sum().backward()
    assert x.grad is not None
    assert torch.equal(x.grad, kept.float() / 0.7)  # gradient through the kept entries only


def test_evaluation_and_zero_rate_are_the_identity_and_a_seed_repeats_the_mask() -> None:
    x = torch.randn(64, 32)
    assert torch.equal(MaskDropout(0.5).eval()(x), x)
    assert torch.equal(MaskDropout(0.0).train()(x), x)
    torch.manual_seed(3)
    a = MaskDropout(0.5).train()(x)
    torch.manual_seed(3)
    b = MaskDropout(0.5).train()(x)
    assert torch.equal(a, b) and not torch.equal(a, x)
