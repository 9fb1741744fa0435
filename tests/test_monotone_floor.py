"""`--monotone` (an option, off by default): at inference progress never falls more than the slack below its running
maximum, in one call or carried across calls; training's outputs are untouched; old runs and the
paper's recipe keep it off."""

from __future__ import annotations

import pytest
import torch

from progress_model.config import ModelConfig, TrainConfig
from progress_model.errors import ModelError
from progress_model.model import LSTMState, ProgressModel, causal_floor


def tiny(monotone: bool = True) -> ProgressModel:
    torch.manual_seed(3)
    cfg = ModelConfig(backbone="tiny", weights="none", cameras=("cam_high",), pca=0, monotone=monotone)
    m = ProgressModel(cfg).eval()
    with torch.no_grad():  # a freshly built head's output hardly moves; this one swings over (0, 1)
        m.out.weight.mul_(60.0)
    return m


def drops(y: torch.Tensor) -> float:
    """The largest fall of y below its running maximum."""
    return float((torch.cummax(y, dim=-1).values - y).max())


def test_causal_floor_on_a_known_sequence() -> None:
    y = torch.tensor([[0.1, 0.5, 0.2, 0.6, 0.58, 0.0]])
    out, peak = causal_floor(y, torch.tensor([-torch.inf]), 0.05)
    assert torch.allclose(out, torch.tensor([[0.1, 0.5, 0.45, 0.6, 0.58, 0.55]]))
    assert float(peak) == float(y[0, 3])
    out, _ = causal_floor(y[:, :2], torch.tensor([0.9]), 0.05)  # a peak from an earlier call holds
    assert torch.allclose(out, torch.tensor([[0.85, 0.85]]))


def test_the_model_never_falls_below_its_running_maximum_less_the_slack() -> None:
    feats = torch.randn(1, 80, 1, tiny().cfg.feature_dim) * 3
    with torch.no_grad():
        plain, _ = tiny(monotone=False).head(feats)
        floored, _ = tiny().head(feats)
    slack = tiny().cfg.monotone_slack
    assert drops(plain[0]) > slack + 0.02  # the test's input makes the plain model fall back
    assert drops(floored[0]) <= slack + 1e-6
    assert torch.equal(floored, torch.maximum(plain, torch.cummax(plain, dim=1).values - slack))


def test_online_calls_carry_the_maximum() -> None:
    m = tiny()
    feats = torch.randn(1, 60, 1, m.cfg.feature_dim) * 3
    with torch.no_grad():
        whole, _ = m.head(feats)
        state, parts, forgetful, lost = None, [], [], None
        for chunk in feats.split(7, dim=1):
            y, state = m.head(chunk, state)
            parts.append(y)
            y, lost = m.head(chunk, None if lost is None else LSTMState(lost.h, lost.c, torch.full((1,), -torch.inf)))
            forgetful.append(y)
    assert torch.allclose(torch.cat(parts, dim=1), whole, atol=1e-6)
    assert state is not None and float(state.peak) == float(torch.cummax(whole, dim=1).values[0, -1])
    assert not torch.allclose(torch.cat(forgetful, dim=1), whole, atol=1e-3)  # a peak not carried differs


def test_training_outputs_are_not_floored() -> None:
    m = tiny()
    feats = torch.randn(1, 80, 1, m.cfg.feature_dim) * 3
    m.train()
    m.drop.p = 0.0  # same weights, no dropout: only the floor could differ
    with torch.no_grad():
        y_train, _ = m.head(feats)
    plain = tiny(monotone=False)
    with torch.no_grad():
        y_plain, _ = plain.head(feats)
    assert drops(y_train[0]) > m.cfg.monotone_slack + 0.02
    assert torch.allclose(y_train, y_plain, atol=1e-6)


def test_old_runs_and_the_paper_recipe_keep_it_off() -> None:
    d = ModelConfig(backbone="tiny", monotone=True).to_dict()
    assert d["monotone"] is True and ModelConfig.from_dict(d).monotone is True
    del d["monotone"]
    assert ModelConfig.from_dict(d).monotone is False  # a run from before the floor evaluates as it did
    assert TrainConfig.for_recipe("paper", monotone=True).model.monotone is True
    assert TrainConfig.for_recipe("paper").model.monotone is False
    assert TrainConfig().model.monotone is False


def test_a_bad_slack_in_a_checkpoint_is_one_line() -> None:
    d = ModelConfig(backbone="tiny").to_dict() | {"monotone_slack": 2.0}
    with pytest.raises(ModelError, match=r"bad monotone slack 2\.0: in \[0, 1\]") as e:
        ModelConfig.from_dict(d)
    assert "\n" not in str(e.value)
