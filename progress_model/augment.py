"""Frame augmentation (`train --frame-augment K`): K augmented copies of each training episode.

Copy k of an episode shows every frame of a camera with one fixed look, drawn from the episode's
`image_digest`, the camera and k: an exposure gain, a gamma, a gain per colour channel and a small
crop (zoom ≤ 15 %, placed at random) resized back to the whole view, then encoded again as a JPEG
(quality 90) that is decoded like a recorded frame. That is an episode filmed again with another
exposure, white balance, camera placement and compression, the things that move between real
recordings of one task. A look is fixed per copy, not drawn per frame or per run, so a copy's
features are cached like the recorded frames' (the cache key names the copy) and every run with
the same K reuses them. Only training episodes get copies; validation, test, evaluate and predict
read the recorded frames.

Off by default: on the learning benchmark one copy did not beat the defaults on validation
(+0.03, SE 0.08, over 10 runs; docs/model.md, "The recipe", session 15), whose appearance varies
less between episodes than real recordings may.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from mcaptools.jpeg import imdecode

AUGMENT_VERSION = "2"  # bump when a look's draw or its application changes: the cache keys change with it
GAIN = (0.7, 1.3)
GAMMA = (0.8, 1.25)
COLOUR = (0.9, 1.1)
ZOOM = (0.85, 1.0)  # the crop's side, as a fraction of the view's
QUALITY = 90  # of the copy's JPEG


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


def apply_look(jpeg: bytes, look: Look) -> bytes:
    """A recorded frame's JPEG → the copy's: decoded whole, cropped, resized back to its size,
    colour-mapped, encoded again (a frame that does not decode is returned as it is, for the
    decoder to refuse in its own words)."""
    img = imdecode(jpeg, cv2.IMREAD_COLOR)
    if img is None:
        return jpeg
    h, w = img.shape[:2]
    img = cv2.resize(look.crop(img), (w, h), interpolation=cv2.INTER_LINEAR)
    cv2.LUT(img, look.lut(), dst=img)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    return buf.tobytes() if ok else jpeg
