"""--feature-noise, --feature-shift and --view-dropout: noise on the head's mapped inputs in training
(`train.InputAugment`), each of the kind it says, seeded; on by default, off in --recipe paper."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from progress_model.config import TrainConfig
from progress_model.dataset import find_episodes, select
from progress_model.errors import ModelError
from progress_model.features import filled_cache_source
from progress_model.runs import open_run_for_eval
from progress_model.train import InputAugment, cached_batch, train_step

LENGTHS = [30, 50, 20] * 40  # 120 sequences, packed


def packed(fill: float = 0.0) -> torch.Tensor:
    return torch.full((sum(LENGTHS), 3, 64), fill)


def per_sequence(x: torch.Tensor) -> list[torch.Tensor]:
    return list(x.split(LENGTHS))


def test_on_by_default_and_off_in_the_papers_recipe() -> None:
    cfg = TrainConfig()
    assert (cfg.feature_noise, cfg.feature_shift, cfg.view_dropout) == (0.5, 0.3, 0.2)
    paper = TrainConfig.for_recipe("paper")
    assert not InputAugment.of(paper).active
    assert InputAugment.of(cfg) == InputAugment(0.5, 0.3, 0.2)


def test_shift_is_one_offset_per_sequence_and_view() -> None:
    torch.manual_seed(0)
    y = InputAugment(shift=0.3)(packed(), LENGTHS)
    seqs = per_sequence(y)
    for s in seqs:
        assert torch.equal(s, s[:1].expand_as(s))  # every frame of a sequence moved alike
    firsts = torch.stack([s[0] for s in seqs])
    assert not torch.equal(firsts[0], firsts[1])  # sequences apart
    assert not torch.equal(firsts[0, 0], firsts[0, 1])  # and views apart
    assert firsts.std().item() == pytest.approx(0.3, rel=0.05)


def test_noise_is_per_frame() -> None:
    torch.manual_seed(0)
    y = InputAugment(noise=0.5)(packed(), LENGTHS)
    assert not torch.equal(y[0], y[1])
    assert y.std().item() == pytest.approx(0.5, rel=0.02)
    assert abs(y.mean().item()) < 0.01


def test_view_dropout_blanks_whole_views_of_a_sequence() -> None:
    torch.manual_seed(0)
    y = InputAugment(view_dropout=0.25)(packed(1.0) + 1.0, LENGTHS)
    kept = []
    for s in per_sequence(y):
        for v in range(3):
            view = s[:, v]
            assert torch.all(view == 0) or torch.all(view == 2.0)  # blanked whole, or untouched
            kept.append(bool(view[0, 0]))
    assert 1 - sum(kept) / len(kept) == pytest.approx(0.25, abs=0.06)


def test_a_step_with_noise_differs_and_repeats_under_a_seed(tiny_run: Path) -> None:
    run = open_run_for_eval(tiny_run, device="cpu")
    model, cams = run.model, run.model.cfg.cameras
    refs = select(find_episodes(run.config.data, cams), run.split["train"])
    source = filled_cache_source(model, refs, cams, run.config.cache_dir, run.precision())
    b = cached_batch(source, refs, [(0, refs[0].frames[::2]), (1, refs[1].frames[3:40])])
    state = {k: v.clone() for k, v in model.state_dict().items()}

    def loss(aug: InputAugment | None) -> float:
        model.load_state_dict(state)
        model.eval()  # no dropout: the noise is the only randomness
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        torch.manual_seed(7)
        args = (b["feats"], b["lengths"], b["progress"], b["mask"], torch.device("cpu"), False, None, 0.5)
        return float(train_step(model, opt, *args, b["mapped"], aug))

    plain = loss(None)
    assert loss(InputAugment()) == plain  # all knobs 0: the step is the plain one
    noisy = loss(InputAugment(noise=1.0, shift=0.5, view_dropout=0.3))
    assert noisy != plain
    assert loss(InputAugment(noise=1.0, shift=0.5, view_dropout=0.3)) == noisy


@pytest.mark.parametrize(
    ("field", "value"), [("feature_noise", -0.1), ("feature_shift", float("nan")), ("view_dropout", 1.0)]
)
def test_bad_values_are_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(ModelError, match=f"bad --{field.replace('_', '-')}"):
        TrainConfig.from_flat(**{field: value}).validate()
