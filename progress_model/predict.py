"""Online prediction: one multiview frame in, progress out, LSTM state carried between calls.

    p = Predictor.load("runs/cabinet")
    p.reset()                                     # a new episode
    for frames in camera_stream:                  # {"cam_high": HxWx3 RGB uint8, ...}
        progress = p.step(frames)

`predict_episodes` drives the same model over recorded episodes (every frame, including
those outside the annotated action) and writes the predicted-progress channel.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from mcaptools import contract
from mcaptools.errors import McapprogError, ModelError
from progress_model.cache import extract, set_channels_last
from progress_model.dataset import decode_flag, decode_frame
from progress_model.model import LSTMState, ProgressModel


class Predictor:
    """A trained model run causally, frame by frame."""

    def __init__(self, model: ProgressModel, precision: str = "fp32", device: torch.device | None = None) -> None:
        self.model = model.eval()
        self.device = device or model.out.weight.device
        self.precision = precision
        self.cameras = tuple(model.cfg.cameras)
        self.size = model.cfg.input_size
        self.state: LSTMState | None = None
        self.frames_seen = 0
        set_channels_last(self.model.backbone, precision == "bf16")

    @classmethod
    def load(cls, run_dir: str | Path, checkpoint: str = "best.pt", device: str = "auto") -> Predictor:
        """The model of a run directory (best.pt, else last.pt), with the run's extraction precision."""
        from progress_model.train import open_run_for_eval

        run = open_run_for_eval(Path(run_dir), checkpoint, device)
        return cls(run.model, run.precision(), run.device)

    def reset(self) -> None:
        """Forget the past: the next step starts a new episode."""
        self.state, self.frames_seen = None, 0

    def _prepare(self, frames_by_camera: dict[str, np.ndarray]) -> torch.Tensor:
        missing = [c for c in self.cameras if c not in frames_by_camera]
        if missing:
            raise ModelError(None, f"step() lacks camera(s) {', '.join(missing)} (model uses {', '.join(self.cameras)})")
        out = []
        for c in self.cameras:
            img = np.asarray(frames_by_camera[c])
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ModelError(None, f"{c}: expected an H×W×3 uint8 RGB image, got {img.shape} {img.dtype}")
            if img.shape[:2] != (self.size, self.size):
                img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
            out.append(img)
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2)  # (V, 3, S, S)

    @torch.no_grad()
    def step_resized(self, frames: torch.Tensor) -> np.ndarray:
        """Several consecutive frames at once: (T, V, 3, S, S) uint8 → progress (T,), state carried."""
        t, v = frames.shape[:2]
        feats = extract(self.model, frames.flatten(0, 1), self.precision).view(1, t, v, -1)
        y, self.state = self.model.head(feats, self.state)
        self.frames_seen += t
        return y[0].float().cpu().numpy()

    def step(self, frames_by_camera: dict[str, np.ndarray]) -> float:
        """Progress after this frame (one RGB H×W×3 uint8 image per camera of the model)."""
        return float(self.step_resized(self._prepare(frames_by_camera)[None])[0])


def _decode(reader: Any, path: Path, camera: str, frame: int, size: int, flag: int, color_order: str) -> np.ndarray:
    """One frame of one camera, decoded; a bad JPEG names the file, camera and frame."""
    try:
        return decode_frame(reader.jpeg(camera, frame), size, flag, color_order)
    except ModelError as e:
        raise ModelError(path, f"{camera} frame {frame}: {e.cause}") from e


def predict_episodes(
    run_dir: str | Path,
    mcap_paths: Sequence[str | Path],
    checkpoint: str = "best.pt",
    device: str = "auto",
    chunk: int = 32,
    write: bool = True,
) -> list[dict[str, Any]]:
    """Predict every frame of each episode (state reset per episode) and write `/progress/predicted`.

    Returns one report per episode: frames, ms per frame (decode + model), and the MAE (%) inside
    the annotated action when the episode has one.
    """
    from mcaptools.episode.reader import EpisodeReader
    from mcaptools.episode.rewrite import write_progress_channel

    pred = Predictor.load(run_dir, checkpoint, device)
    reports = []
    for path in mcap_paths:
        path = Path(path)
        try:
            reader = EpisodeReader(path)
        except McapprogError as e:
            raise ModelError(e.path, e.cause) from e
        with reader:
            info, seg = reader.info, reader.segment
            lacking = [c for c in pred.cameras if c not in info.cameras]
            if lacking:
                raise ModelError(path, f"has cameras {','.join(info.cameras)}; model needs {','.join(lacking)}")
            flag = decode_flag(tuple(info.image_size), pred.size)  # type: ignore[arg-type]
            pred.reset()
            values = np.zeros(info.frame_count, np.float32)
            t0 = time.perf_counter()
            for start in range(0, info.frame_count, chunk):
                ks = range(start, min(start + chunk, info.frame_count))
                imgs = np.stack(
                    [np.stack([_decode(reader, path, c, k, pred.size, flag, info.color_order) for c in pred.cameras]) for k in ks]
                )  # (T, V, S, S, 3)
                values[start : start + len(ks)] = pred.step_resized(torch.from_numpy(imgs).permute(0, 1, 4, 2, 3))
            ms = 1000 * (time.perf_counter() - t0) / max(info.frame_count, 1)
        bad = ~np.isfinite(values)
        if bad.any():  # a broken checkpoint: never written as progress (NaN is not even valid JSON)
            raise ModelError(
                path, f"the model predicted {int(bad.sum())} non-finite progress values (first at frame {int(np.argmax(bad))}); "
                f"checkpoint {Path(run_dir) / checkpoint} is broken; nothing written"
            )
        report: dict[str, Any] = {"path": str(path), "frames": info.frame_count, "ms_per_frame": round(ms, 3)}
        phases = None
        if seg is not None:
            labels, phases = contract.progress_labels(info.frame_count, seg)
            inside = slice(seg.start_frame, seg.end_frame + 1)
            report["mae_action"] = round(100 * float(np.abs(values[inside] - np.asarray(labels[inside])).mean()), 3)
        if write:
            meta = {
                "run_dir": str(Path(run_dir).resolve()),
                "checkpoint": checkpoint,
                "backbone": pred.model.cfg.backbone,
                "cameras": ",".join(pred.cameras),
                "input_size": str(pred.size),
                "ms_per_frame": f"{ms:.3f}",
                "producer": "progress_model.predict",
            }
            try:
                write_progress_channel(
                    path, topic=contract.PREDICTED_TOPIC, values=values.tolist(),
                    metadata_name=contract.PREDICTION_METADATA, metadata=meta, phases=phases,
                )
            except McapprogError as e:
                raise ModelError(e.path, e.cause) from e
        reports.append(report)
    return reports
