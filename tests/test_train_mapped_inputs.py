"""With cached features and --pca, the training and validation rows go through the head's fixed
input map once (`features.MappedFeatures`, `train.map_inputs`), not in every step: the steps and the
validation must see exactly what mapping them in each step gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from progress_model.dataset import find_episodes, select
from progress_model.features import MappedFeatures, filled_cache_source, predict_video
from progress_model.runs import open_run_for_eval
from progress_model.train import batch_error, cached_batch


def test_mapped_rows_give_the_steps_and_the_validation_what_mapping_each_step_gives(
    tiny_run: Path, tmp_path: Path
) -> None:
    run = open_run_for_eval(tiny_run, device="cpu")
    model, cams = run.model.eval(), run.model.cfg.cameras
    refs = select(find_episodes(run.config.data, cams), run.split["train"])
    raw = filled_cache_source(model, refs, cams, run.config.cache_dir, run.precision())
    mapped = MappedFeatures(model, raw, refs, tmp_path, chunk=7)  # several chunks per action
    assert not list(tmp_path.iterdir())  # its file has no name: nothing is left in the run directory

    for ep, r in enumerate(refs):
        want = model.input_map(raw.get(ep, r.frames))
        got = mapped.get(ep, r.frames)
        assert got.shape == want.shape == (r.length, len(cams), model.cfg.pca)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        # validation's path: the same progress from either rows
        np.testing.assert_allclose(
            predict_video(model, mapped, ep, r.frames), predict_video(model, raw, ep, r.frames), atol=1e-5
        )

    # a training batch (strided and partial sequences, as sampling draws them): the same loss and gradients
    batch = [(0, refs[0].frames[::2]), (1, refs[1].frames[3:40]), (2, refs[2].frames[-17:])]
    grads = []
    for source in (raw, mapped):
        b = cached_batch(source, refs, batch)
        assert b["mapped"] is (source is mapped)
        model.zero_grad()
        err, n = batch_error(
            model, b["feats"], b["lengths"], b["progress"], b["mask"], torch.device("cpu"), False, 0.5, b["mapped"]
        )
        err.backward()
        grads.append((err.detach(), [p.grad.clone() for p in model.view_fc.parameters()]))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-5, atol=1e-4)
    for a, b in zip(grads[0][1], grads[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)

    with pytest.raises(KeyError, match="outside its action"):
        mapped.get(0, np.array([refs[0].end + 1]))
