"""Checkpoints and run directories.

A checkpoint is a `torch.save`d dict of tensors and plain Python values only, so it
loads with `torch.load(weights_only=True)` (nothing is unpickled but tensors and
builtins). It is written atomically (temp file, fsync, rename).

    {"format": FORMAT, "version": 1, "model_config": {...}, "model": state_dict,
     "epoch": int, "step": int, "best_score": float,
     # last.pt only: "optimizer": state_dict, "rng": {"torch", "numpy", "python"}}
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch

from mcaptools.atomic import atomic_write
from mcaptools.errors import ModelError
from progress_model.model import ModelConfig, ProgressModel

FORMAT = "mcapprog.progress_model"
VERSION = 1

CONFIG_FILE = "config.json"
SPLIT_FILE = "split.json"
METRICS_FILE = "metrics.jsonl"
LAST = "last.pt"
BEST = "best.pt"
EVAL_DIR = "eval"


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Atomically write a checkpoint (temp file, fsync, rename)."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, buf)
    with atomic_write(path) as f:
        f.write(buf.getbuffer())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint dict; anything unreadable, foreign or from a newer format is a ModelError."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(path, "checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated zip, pickle of foreign objects, not a torch file…
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(path, f"not a readable checkpoint ({type(e).__name__}: {first[:160]})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ModelError(path, "not an mcapprog progress-model checkpoint (foreign file)")
    if ckpt.get("version") != VERSION:
        raise ModelError(path, f"checkpoint format version {ckpt.get('version')}, this code reads {VERSION}")
    for key in ("model_config", "model", "epoch"):
        if key not in ckpt:
            raise ModelError(path, f"checkpoint lacks '{key}'")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path) -> ProgressModel:
    """Rebuild the model from a checkpoint's own config and weights (no weights file needed)."""
    try:
        cfg = ModelConfig.from_dict(dict(ckpt["model_config"]))
        model = ProgressModel(cfg)
        state = dict(ckpt["model"])
        for name in ("feat_shift", "feat_scale"):  # runs from before the feature normaliser: identity
            state.setdefault(name, getattr(model, name))
        model.load_state_dict(state, strict=True)
    except ModelError as e:
        raise ModelError(path, e.cause) from e
    except (RuntimeError, TypeError, KeyError, ValueError) as e:
        first = str(e).strip().splitlines()[0]
        raise ModelError(path, f"checkpoint weights do not fit its model config ({first[:160]})") from e
    return model


def load_model(run_dir: str | Path, which: str = BEST) -> tuple[ProgressModel, dict[str, Any]]:
    """(model in eval mode, checkpoint dict) of a run directory's best.pt or last.pt."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ModelError(run_dir, "run directory not found")
    path = run_dir / which
    if not path.is_file() and which == BEST and (run_dir / LAST).is_file():
        path = run_dir / LAST
    ckpt = load_checkpoint(path)
    model = model_from_checkpoint(ckpt, path)
    model.eval()
    return model, ckpt


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise ModelError(path, "not found") from e
    except (OSError, ValueError) as e:
        raise ModelError(path, f"unreadable JSON: {e}") from e


def write_json(path: Path, data: Any) -> None:
    with atomic_write(path) as f:
        f.write((json.dumps(data, indent=2, sort_keys=False) + "\n").encode())
