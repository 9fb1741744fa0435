"""The multiview progress model (Zoppellari et al., "Multiview Progress Prediction of Robot Activities").

Read top to bottom:

    per view:  frame ─ backbone ─ feature map ─ SPP(1×1, 2×2, 3×3) ─ FC 512 ─ dropout ─ ReLU
    fused:     concat(views) ─ FC 64 ─ dropout ─ ReLU ─ LSTM(32) ─ LSTM(32) ─ Linear ─ sigmoid

Training also fits a per-frame readout, Linear(FC 64) ─ sigmoid (`frame_out`, TrainConfig.frame_loss);
with `skip_readout` (an option outside the paper) its logit is added to the LSTM's output logit.

The model is causal: progress at frame t depends on frames ≤ t only, and its state (the LSTMs'
and, with `monotone`, the running maximum of its progress) can be carried from one call to the
next (online use, see predict.py). With `monotone` (an option outside the paper; inference only)
progress never falls more than `monotone_slack` below its running maximum: `causal_floor`.
`forward` takes either frames (B, T, V, 3, H, W) or precomputed SPP vectors
(B, T, V, F) from the frozen-backbone feature cache (cache.py).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from progress_model.config import BACKBONES, BackboneSpec, ModelConfig, check_backbone, spp_length
from progress_model.errors import ModelError

REPO = Path(__file__).resolve().parents[1]
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class LSTMState(NamedTuple):
    """What the head carries from one call to the next: the LSTMs' (h, c), each (layers, B, hidden),
    and, for `monotone`'s floor, the running maximum of the progress so far, (B,) (−inf before the
    first frame, and throughout when the floor is off: nothing else reads it)."""

    h: torch.Tensor
    c: torch.Tensor
    peak: torch.Tensor


def causal_floor(y: torch.Tensor, peak: torch.Tensor, slack: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Progress (B, T) floored at its running maximum less `slack` (the maximum carried in from
    earlier calls: `peak`, (B,)) → (floored progress, the running maximum after the last step).
    The maximum is of the model's own outputs (a frame read too high holds the floor up for the
    rest of the video, `slack` below it); frame rate and video length do not enter (no clock)."""
    if y.shape[1] == 0:
        return y, peak
    top = torch.maximum(torch.cummax(y, dim=1).values, peak[:, None].to(y.dtype))
    return torch.maximum(y, top - slack), top[:, -1]


# --- backbones ------------------------------------------------------------------------------


class TinyCNN(nn.Module):
    """A four-layer CNN for tests and CPU demos (64² input → 64×4×4)."""

    def __init__(self) -> None:
        super().__init__()
        chans = [3, 16, 32, 64, 64]
        self.layers = nn.Sequential(
            *[
                m
                for cin, cout in zip(chans[:-1], chans[1:])
                for m in (nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.ReLU(inplace=True))
            ]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class Backbone(nn.Module):
    """A torchvision classifier without its head, returning the last feature map (N, C, h, w).

    `net` keeps torchvision's attribute names, so a torchvision state dict loads into it
    once its classifier keys are dropped.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, name: str) -> None:
        super().__init__()
        import torchvision.models as tvm

        self.name = name
        self.spec = check_backbone(name)
        if name == "tiny":
            self.net: nn.Module = TinyCNN()
        elif name == "efficientnet_lite2":
            from progress_model.effnet_lite import EfficientNetLite

            self.net = EfficientNetLite(width=1.1, depth=1.2)
        else:
            self.net = getattr(tvm, name)(weights=None)
            for attr in ("fc", "classifier", "heads"):
                if hasattr(self.net, attr):
                    setattr(self.net, attr, nn.Identity())
        self.register_buffer("mean", torch.tensor(self.spec.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.spec.std).view(1, 3, 1, 1), persistent=False)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 RGB (N, 3, H, W) → float normalised as the weights were trained (ImageNet mean/std; 0.5/0.5
        for EfficientNet-Lite); float input is taken as normalised."""
        if x.dtype == torch.uint8:
            x = (x.float() / 255.0 - self.mean) / self.std
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.normalize(x)
        net: Any = self.net  # torchvision's submodules, by their own names
        if self.name in ("tiny", "efficientnet_lite2"):
            return net(x)
        if self.name.startswith("resnet"):
            x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
            return net.layer4(net.layer3(net.layer2(net.layer1(x))))
        if self.name == "mobilenet_v2":
            return net.features(x)
        # vit_b_16: patch tokens without the CLS token, back on their 14×14 grid
        tokens = net._process_input(x)
        cls = net.class_token.expand(tokens.shape[0], -1, -1)
        tokens = net.encoder(torch.cat([cls, tokens], dim=1))[:, 1:]
        side = int(tokens.shape[1] ** 0.5)
        return tokens.transpose(1, 2).reshape(tokens.shape[0], -1, side, side)


def torch_home() -> Path:
    """$TORCH_HOME; else a source checkout's .cache/torch if scripts/fetch_weights.sh filled it;
    else torch's own default (~/.cache/torch)."""
    if os.environ.get("TORCH_HOME"):
        return Path(os.environ["TORCH_HOME"])
    local = REPO / ".cache" / "torch"
    if (REPO / "pyproject.toml").is_file() and local.is_dir():
        return local
    import torch.hub

    return Path(torch.hub.get_dir()).parent


def _imagenet_state_dict(name: str) -> dict[str, torch.Tensor]:
    """torchvision's ImageNet weights for `name`, from the hub cache only (never downloads)."""
    import torchvision.models as tvm

    spec = check_backbone(name)
    if spec.weights is None:
        raise ModelError(None, f"backbone {name!r} has no ImageNet weights (use --weights none or PATH)")
    if spec.weights.startswith("file:"):
        return _pinned_file_state_dict(name, *spec.weights[5:].split("@"))
    enum_name, member = spec.weights.split(".")
    weights = getattr(getattr(tvm, enum_name), member)
    file_name = weights.url.rsplit("/", 1)[-1]
    candidates = [torch_home() / "hub" / "checkpoints"]
    if "TORCH_HOME" not in os.environ:  # torch's own default cache, if the file is there already
        candidates.append(Path(torch.hub.get_dir()) / "checkpoints")
    for folder in candidates:
        if (folder / file_name).is_file():
            try:
                return weights.get_state_dict(progress=False, model_dir=str(folder), check_hash=True)
            except RuntimeError as e:  # hash mismatch or unreadable file
                raise ModelError(folder / file_name, f"bad ImageNet weights file: {e}") from e
    hint = " (scripts/fetch_weights.sh fetches it)" if name == "mobilenet_v2" else ""
    raise ModelError(
        candidates[0] / file_name,
        f"ImageNet weights for {name} not found: put {file_name} at this path{hint}, "
        "or set TORCH_HOME, or use --weights none|PATH",
    )


def _pinned_file_state_dict(name: str, file_name: str, sha256: str) -> dict[str, torch.Tensor]:
    """ImageNet weights that torchvision does not ship: a file in the hub cache, checked by sha256."""
    path = torch_home() / "hub" / "checkpoints" / file_name
    if not path.is_file():
        raise ModelError(
            path, f"ImageNet weights for {name} not found: scripts/fetch_weights.sh puts {file_name} at this path"
        )
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    if h.hexdigest() != sha256:
        raise ModelError(path, f"bad ImageNet weights file: sha256 {h.hexdigest()[:16]}…, expected {sha256[:16]}…")
    return _file_state_dict(path)


def _file_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from a .safetensors or torch file (weights_only: never unpickles objects)."""
    if not path.is_file():
        raise ModelError(path, "weights file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd: Any = load_file(str(path))
        else:
            with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": the refusal is our one line
                warnings.simplefilter("ignore")
                sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to parse is the same user error
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(path, f"not a readable state-dict file ({type(e).__name__}: {first[:160]})") from e
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ModelError(path, "not a state dict (expected a mapping of names to tensors)")
    return sd


def load_backbone_weights(backbone: Backbone, weights: str) -> None:
    """Apply `weights` ('imagenet', 'none' or a file path) to `backbone`; any misfit is a ModelError."""
    if weights == "none":
        return
    source: str | Path
    if weights == "imagenet":
        sd, source = _imagenet_state_dict(backbone.name), "imagenet"
    else:
        source = Path(weights)
        sd = _file_state_dict(source)
    sd = {k: v for k, v in sd.items() if not k.startswith(backbone.spec.head_prefixes)}
    if sd and all(k.startswith("net.") for k in sd):  # a saved Backbone, not a torchvision model
        sd = {k[4:]: v for k, v in sd.items()}
    own = backbone.net.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [k for k in own if k in sd and sd[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            parts.append(f"{len(shapes)} shape mismatches (e.g. {k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)})")
        raise ModelError(source, f"weights do not fit backbone {backbone.name}: " + ", ".join(parts))
    backbone.net.load_state_dict(sd, strict=True)


def state_digest(module: nn.Module) -> str:
    """sha256 over a module's state (names, dtypes, shapes, bytes): identifies its weights exactly."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# --- spatial pyramid pooling ----------------------------------------------------------------


def spp(x: torch.Tensor, levels: tuple[int, ...]) -> torch.Tensor:
    """Spatial pyramid (max) pooling: (N, C, h, w) → (N, C·Σ l²), level by level, flattened."""
    return torch.cat([F.adaptive_max_pool2d(x, lv).flatten(1) for lv in levels], dim=1)


# --- the model ------------------------------------------------------------------------------


class MaskDropout(nn.Module):
    """nn.Dropout's function (zero with probability p while training, scale the rest by 1/(1 − p)),
    its mask drawn with torch.rand_like from the same global stream. Own code for a measured
    reason: on the CPU, torch's dropout draws its mask with bernoulli_, 21.9 ms for a 3200 × 512
    batch against 5.7 ms for this (2-core VM, torch 2.11); in a benchmark run's profile it took
    23.8 s of 67 s of epochs. Validation over 10 runs: inside the noise (docs/model.md, session 17)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not self.p:
            return x
        return x * (torch.rand_like(x) >= self.p) * (1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


class ProgressModel(nn.Module):
    feat_shift: torch.Tensor
    feat_scale: torch.Tensor
    feat_proj: torch.Tensor

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg.backbone)
        # Per view and SPP dimension: x ↦ (x − shift) · scale before the FC 512s. A fixed affine map
        # (absorbable into FC 512), saved with the weights; identity until set_feature_stats.
        n_views = len(cfg.cameras)
        self.register_buffer("feat_shift", torch.zeros(n_views, cfg.feature_dim))
        self.register_buffer("feat_scale", torch.ones(n_views, cfg.feature_dim))
        view_in = min(cfg.pca, cfg.feature_dim) or cfg.feature_dim
        if cfg.pca:  # (V, F, K): standardised vector ↦ whitened principal coordinates (set_feature_pca)
            self.register_buffer("feat_proj", torch.zeros(n_views, cfg.feature_dim, view_in))
        self.view_fc = nn.ModuleList(nn.Linear(view_in, cfg.fc_view) for _ in cfg.cameras)
        self.fused_fc = nn.Linear(cfg.fc_view * len(cfg.cameras), cfg.fc_fused)
        self.drop = MaskDropout(cfg.dropout)
        self.lstm = nn.LSTM(cfg.fc_fused, cfg.lstm_hidden, num_layers=cfg.lstm_layers, batch_first=True)
        self.out = nn.Linear(cfg.lstm_hidden, 1)
        # A per-frame readout of the fused features, used only by the training loss
        # (TrainConfig.frame_loss); the model's prediction is always the LSTM's.
        self.frame_out = nn.Linear(cfg.fc_fused, 1)
        self.set_frozen(not cfg.finetune)

    def set_frozen(self, frozen: bool) -> None:
        self.frozen = frozen
        for p in self.backbone.parameters():
            p.requires_grad_(not frozen)

    def train(self, mode: bool = True) -> ProgressModel:
        super().train(mode)
        if self.frozen:  # a frozen backbone keeps its BatchNorm statistics and has no dropout
            self.backbone.eval()
        return self

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """SPP vectors of single frames: (N, 3, H, W) uint8 or normalised float → (N, F)."""
        return spp(self.backbone(frames), self.cfg.spp_levels)

    def set_feature_stats(self, mean: torch.Tensor, std: torch.Tensor, floor: float = 1e-2) -> None:
        """Standardise SPP vectors with the training frames' per-view mean and std, each (V, F).

        ImageNet SPP maxima are all positive with a large shared mean, so unscaled, every frame
        maps to nearly the same FC 512 output and the head fits slowly (docs/model.md, recipe
        table). `floor` keeps near-constant dimensions from being blown up.
        """
        self.feat_shift.copy_(mean.float())
        self.feat_scale.copy_(1.0 / (std.float() + floor))

    def set_feature_pca(self, proj: torch.Tensor) -> None:
        """The whitened principal directions (V, F, K) of the standardised training vectors."""
        self.feat_proj.copy_(proj.float())

    def input_map(self, feats: torch.Tensor) -> torch.Tensor:
        """The fixed part of the per-frame layers (no parameters, no randomness): SPP vectors
        (…, V, F) standardised, then projected on the whitened principal directions with --pca K:
        (…, V, K), float32."""
        feats = (feats.float() - self.feat_shift) * self.feat_scale
        if self.cfg.pca:
            feats = torch.einsum("...vf,vfk->...vk", feats, self.feat_proj)
        return feats

    def embed(self, feats: torch.Tensor, mapped: bool = False) -> torch.Tensor:
        """The per-frame layers: SPP vectors (…, V, F), or `input_map`'s output (mapped), → (…, fc_fused)."""
        if not mapped:
            feats = self.input_map(feats)
        views = [F.relu(self.drop(fc(feats[..., v, :]))) for v, fc in enumerate(self.view_fc)]
        return F.relu(self.drop(self.fused_fc(torch.cat(views, dim=-1))))

    def _temporal(self, x: torch.Tensor, state: LSTMState | None) -> tuple[torch.Tensor, LSTMState]:
        h, (h_n, c_n) = self.lstm(x, None if state is None else (state.h, state.c))
        y = self.out(h).squeeze(-1)
        if self.cfg.skip_readout:
            y = y + self.frame_out(x).squeeze(-1)
        if self.cfg.output == "sigmoid":
            y = torch.sigmoid(y)
        elif not self.training:
            y = y.clamp(0.0, 1.0)
        peak = state.peak if state is not None else torch.full((x.shape[0],), -torch.inf, device=x.device)
        if self.cfg.monotone and not self.training:  # the only reader of `peak`
            y, peak = causal_floor(y, peak, self.cfg.monotone_slack)
        return y, LSTMState(h_n, c_n, peak)

    def head(
        self, feats: torch.Tensor, state: LSTMState | None = None, mapped: bool = False
    ) -> tuple[torch.Tensor, LSTMState]:
        """SPP vectors (B, T, V, F), or their `input_map` (mapped), → progress (B, T) and the state
        after the last step (`LSTMState`: the LSTMs' and the running maximum of the progress)."""
        return self._temporal(self.embed(feats, mapped), state)

    def packed_head(self, feats: torch.Tensor, lengths: list[int]) -> torch.Tensor:
        """Training path: packed SPP vectors (ΣT, V, F) of B sequences → progress (B, T_max).

        The per-frame layers (the costly FC 512s) see only real frames; the LSTM runs on the
        batch padded at the end, which (causal) leaves the real steps' outputs unchanged.
        """
        return self.packed_outputs(feats, lengths)[0]

    def packed_outputs(
        self, feats: torch.Tensor, lengths: list[int], mapped: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`packed_head`'s progress (B, T_max) and the per-frame readout (ΣT,) of the same embeddings
        (`feats`: SPP vectors, or their `input_map` with mapped)."""
        e = self.embed(feats, mapped)
        x = nn.utils.rnn.pad_sequence(list(e.split(lengths)), batch_first=True)
        return self._temporal(x, None)[0], torch.sigmoid(self.frame_out(e)).squeeze(-1)

    def forward(self, x: torch.Tensor, state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """Frames (B, T, V, 3, H, W) or cached SPP vectors (B, T, V, F) → (progress (B, T), state)."""
        if x.dim() == 6:
            b, t, v = x.shape[:3]
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
                feats = self.features(x.flatten(0, 2)).view(b, t, v, -1)
        elif x.dim() == 4:
            feats = x
        else:
            raise ValueError(f"expected (B,T,V,3,H,W) frames or (B,T,V,F) features, got {tuple(x.shape)}")
        return self.head(feats, state)


def build_model(cfg: ModelConfig) -> ProgressModel:
    """A model with its backbone weights applied (ImageNet / file / random)."""
    model = ProgressModel(cfg)
    load_backbone_weights(model.backbone, cfg.weights)
    return model


__all__ = [
    "BACKBONES",
    "Backbone",
    "BackboneSpec",
    "LSTMState",
    "ModelConfig",
    "ProgressModel",
    "build_model",
    "causal_floor",
    "check_backbone",
    "load_backbone_weights",
    "spp",
    "spp_length",
    "state_digest",
    "torch_home",
]
