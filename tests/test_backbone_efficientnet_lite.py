"""--backbone efficientnet_lite2: our module loads the PyPI-shipped ImageNet file strictly and reads images.

(Checked once against ml-illustrated's EfficientNet-Lite-PyTorch, which pads for a fixed 260² input:
identical feature maps at 260², max abs difference 0.0; not a dependency, so not in this test.)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import pytest
import torch
import torchvision

from progress_model.config import BACKBONES, spp_length
from progress_model.model import Backbone, ModelConfig, build_model, load_backbone_weights, torch_home

FILE = "efficientnet-lite2-9656183e.pth"
SHA256 = "9656183eaeafe8cbf0cf560089305d34668787f6a26377ccbe5be192ed3f855d"


def _file() -> Path | None:
    p = torch_home() / "hub" / "checkpoints" / FILE
    return p if p.is_file() else None


def test_shape_and_spp_length_without_weights() -> None:
    model = build_model(ModelConfig(backbone="efficientnet_lite2", weights="none", cameras=("cam_high",)))
    with torch.no_grad():
        fmap = model.backbone(torch.zeros(2, 3, 224, 224, dtype=torch.uint8))
    assert tuple(fmap.shape) == (2, 1280, 7, 7)
    assert spp_length("efficientnet_lite2", (1, 2, 3)) == 1280 * 14 == model.cfg.feature_dim
    assert BACKBONES["efficientnet_lite2"].mean == (0.5, 0.5, 0.5)


@pytest.mark.skipif(_file() is None, reason=f"{FILE} absent: run scripts/fetch_weights.sh")
def test_imagenet_file_loads_strictly_and_classifies_grace_hopper() -> None:
    path = _file()
    assert path is not None and hashlib.sha256(path.read_bytes()).hexdigest() == SHA256
    bb = Backbone("efficientnet_lite2")
    load_backbone_weights(bb, "imagenet")  # strict: every key and shape of the file but the classifier
    bb.eval()
    ref = torch.load(path, map_location="cpu", weights_only=True)
    assert torch.equal(bb.net._blocks[20]._project_conv.weight, ref["_blocks.20._project_conv.weight"])
    import matplotlib

    img = cv2.cvtColor(
        cv2.imread(str(Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg")), cv2.COLOR_BGR2RGB
    )
    x = torch.from_numpy(cv2.resize(img, (224, 224), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None]
    categories = torchvision.models.MobileNet_V2_Weights.IMAGENET1K_V1.meta["categories"]  # the same 1000 classes
    with torch.no_grad():
        logits = bb(x).mean(dim=(2, 3)) @ ref["_fc.weight"].T + ref["_fc.bias"]
        rand = Backbone("efficientnet_lite2").eval()(x).mean(dim=(2, 3)) @ ref["_fc.weight"].T + ref["_fc.bias"]
    assert categories[int(logits.argmax())] == "military uniform"
    assert categories[int(rand.argmax())] != "military uniform"


def test_a_wrong_weights_file_is_refused_in_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from progress_model.errors import ModelError

    folder = tmp_path / "th" / "hub" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / FILE).write_bytes(b"not the weights")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    with pytest.raises(ModelError, match="sha256") as e:
        build_model(ModelConfig(backbone="efficientnet_lite2", weights="imagenet"))
    assert "\n" not in str(e.value)
    (folder / FILE).unlink()
    with pytest.raises(ModelError, match="fetch_weights.sh"):
        build_model(ModelConfig(backbone="efficientnet_lite2", weights="imagenet"))
