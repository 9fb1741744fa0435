"""Frame augmentation (`train --frame-augment K`): K augmented copies of each training episode.

Copy k of an episode shows every frame of a camera with one fixed look, drawn from the episode's
`image_digest`, the camera and k: an exposure gain, a gamma, a gain per colour channel and a small
crop (zoom ≤ 15 %, placed at random) resized back to the whole view. That is an episode filmed
again with another exposure, white balance and camera placement, the things that move between
real recordings of one task. A look is fixed per copy, not drawn per frame or per run, so a copy's
features are cached like the recorded frames' (the cache key names the copy) and every run with
the same K reuses them. Only training episodes get copies; validation, test, evaluate and predict
read the recorded frames.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from progress_model.dataset import EpisodeRef

AUGMENT_VERSION = "1"  # bump when a look's draw or its application changes: the cache keys change with it
GAIN = (0.7, 1.3)
GAMMA = (0.8, 1.25)
COLOUR = (0.9, 1.1)
ZOOM = (0.85, 1.0)  # the crop's side, as a fraction of the view's


@dataclass(frozen=True)
class Look:
    gain: float
    gamma: float
    colour: tuple[float, float, float]
    zoom: float
    x: float  # where the crop sits, 0 = left/top edge, 1 = right/bottom
    y: float

    @classmethod
    def draw(cls, image_digest: str, camera: str, copy: int) -> Look:
        seed = hashlib.sha256(f"{AUGMENT_VERSION}|{image_digest}|{camera}|{copy}".encode()).digest()
        rng = np.random.default_rng(list(seed[:16]))
        colour = rng.uniform(*COLOUR, size=3)
        return cls(
            float(rng.uniform(*GAIN)),
            float(rng.uniform(*GAMMA)),
            (float(colour[0]), float(colour[1]), float(colour[2])),
            float(rng.uniform(*ZOOM)),
            float(rng.uniform(0, 1)),
            float(rng.uniform(0, 1)),
        )

    def crop(self, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        ch, cw = max(1, round(h * self.zoom)), max(1, round(w * self.zoom))
        y0, x0 = int(self.y * (h - ch)), int(self.x * (w - cw))
        return img[y0 : y0 + ch, x0 : x0 + cw]

    def lut(self) -> np.ndarray:
        """(256, 1, 3) uint8: value v of channel c → 255 · (v/255)^gamma · gain · colour[c]."""
        v = (np.arange(256) / 255.0) ** self.gamma * 255.0 * self.gain
        return np.clip(np.stack([v * c for c in self.colour], -1), 0, 255).round().astype(np.uint8)[:, None, :]


def look_of(ref: EpisodeRef, camera: str) -> Look | None:
    """The look of a camera's frames in `ref` (None for the recorded frames, copy 0)."""
    return Look.draw(ref.image_digest, camera, ref.look) if ref.look else None


def with_copies(refs: list[EpisodeRef], copies: int) -> list[EpisodeRef]:
    """`refs`, then their copy 1, …, then their copy `copies` (so refs[i + k·len(refs)] is copy k of refs[i])."""
    return refs + [replace(r, look=k) for k in range(1, copies + 1) for r in refs]


def apply_look(img: np.ndarray, look: Look, size: int, out: np.ndarray) -> None:
    """A decoded view (H, W, 3) uint8 → its crop resized to (size, size) into `out`, then the
    exposure and colour map, in place."""
    cv2.resize(look.crop(img), (size, size), dst=out, interpolation=cv2.INTER_AREA)
    cv2.LUT(out, look.lut(), dst=out)
