"""Backbone weights: ImageNet through torchvision's cache (offline), local state-dict files, errors."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torchvision

from progress_model.errors import ModelError
from progress_model.model import REPO, Backbone, ModelConfig, build_model, load_backbone_weights, torch_home

MOBILENET_FILE = "mobilenet_v2-b0353104.pth"
MOBILENET_SHA256 = "b03531047ffacf1e2488318dcd2aba1126cde36e3bfe1aa5cb07700aeeee9889"


def test_imagenet_weights_absent_says_which_file_to_put_where(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    with pytest.raises(ModelError) as e:
        build_model(ModelConfig(backbone="mobilenet_v2", weights="imagenet"))
    msg = str(e.value)
    assert "\n" not in msg
    assert str(tmp_path / "th" / "hub" / "checkpoints" / MOBILENET_FILE) in msg
    assert "fetch_weights.sh" in msg
    with pytest.raises(ModelError, match="no ImageNet weights"):
        build_model(ModelConfig(backbone="tiny", weights="imagenet"))


def test_torchvision_state_dict_file_loads(tmp_path: Path) -> None:
    torch.manual_seed(1)
    src = torchvision.models.resnet18(weights=None)  # a full classifier, head included
    path = tmp_path / "r18.pth"
    torch.save(src.state_dict(), path)
    model = build_model(ModelConfig(backbone="resnet18", weights=str(path)))
    assert torch.equal(model.backbone.net.conv1.weight, src.conv1.weight)
    assert torch.equal(model.backbone.net.layer4[1].bn2.running_var, src.layer4[1].bn2.running_var)

    from safetensors.torch import save_file

    st = tmp_path / "r18.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(st))
    model2 = build_model(ModelConfig(backbone="resnet18", weights=str(st)))
    assert torch.equal(model2.backbone.net.conv1.weight, src.conv1.weight)


def test_weights_of_the_wrong_architecture_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "r18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    with pytest.raises(ModelError) as e:
        build_model(ModelConfig(backbone="mobilenet_v2", weights=str(path)))
    msg = str(e.value)
    assert msg.startswith(f"{path}: weights do not fit backbone mobilenet_v2") and "\n" not in msg
    assert "missing keys" in msg and "unexpected keys" in msg
    # same key names, other shapes: resnet18 file into resnet152 fails on shapes/keys too
    with pytest.raises(ModelError, match="do not fit backbone resnet152"):
        build_model(ModelConfig(backbone="resnet152", weights=str(path)))


def test_unreadable_and_foreign_weights_files(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file at all")
    with pytest.raises(ModelError, match="not a readable state-dict file"):
        build_model(ModelConfig(backbone="tiny", weights=str(junk)))
    notdict = tmp_path / "list.pt"
    torch.save([torch.zeros(1)], notdict)
    with pytest.raises(ModelError, match="not a state dict"):
        build_model(ModelConfig(backbone="tiny", weights=str(notdict)))
    with pytest.raises(ModelError, match="weights file not found"):
        build_model(ModelConfig(backbone="tiny", weights=str(tmp_path / "absent.pt")))


def _imagenet_file() -> Path | None:
    for folder in (torch_home(), REPO / ".cache" / "torch"):
        p = folder / "hub" / "checkpoints" / MOBILENET_FILE
        if p.is_file():
            return p
    return None


@pytest.mark.skipif(
    _imagenet_file() is None,
    reason=f"{MOBILENET_FILE} absent: run scripts/fetch_weights.sh (puts it under $TORCH_HOME/hub/checkpoints/)",
)
def test_real_imagenet_mobilenet_v2_is_used_offline(monkeypatch: pytest.MonkeyPatch) -> None:
    """The offline ImageNet weights are loaded and used: Grace Hopper's photo is a military uniform."""
    path = _imagenet_file()
    assert path is not None
    assert hashlib.sha256(path.read_bytes()).hexdigest() == MOBILENET_SHA256
    monkeypatch.setenv("TORCH_HOME", str(path.parents[2]))
    bb = Backbone("mobilenet_v2")
    load_backbone_weights(bb, "imagenet")
    bb.eval()
    ref = torch.load(path, map_location="cpu", weights_only=True)
    assert torch.equal(bb.net.features[0][0].weight, ref["features.0.0.weight"])

    # matplotlib ships the classic test photo; ImageNet MobileNetV2 puts it first in class 652
    import matplotlib

    img = cv2.cvtColor(
        cv2.imread(str(Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg")), cv2.COLOR_BGR2RGB
    )
    x = torch.from_numpy(cv2.resize(img, (224, 224), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None]
    with torch.no_grad():
        pooled = bb(x).mean(dim=(2, 3))  # our headless backbone, then the file's own classifier
        logits = pooled @ ref["classifier.1.weight"].T + ref["classifier.1.bias"]
    categories = torchvision.models.MobileNet_V2_Weights.IMAGENET1K_V1.meta["categories"]
    top = int(logits.argmax())
    assert categories[top] == "military uniform", categories[top]
    random_bb = Backbone("mobilenet_v2").eval()
    with torch.no_grad():
        rand_logits = random_bb(x).mean(dim=(2, 3)) @ ref["classifier.1.weight"].T
    assert not np.isclose(float(rand_logits.max()), float(logits.max()))
