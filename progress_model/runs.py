"""Run directories: their layout, checkpoint load/save, and opening a trained run.

train writes runs; evaluate and predict open them (`open_run_for_eval`). This module imports
neither (train → evaluate → runs, predict → runs), so the layout lives in one place.

A checkpoint is a `torch.save`d dict of tensors and plain Python values only, so it
loads with `torch.load(weights_only=True)` (nothing is unpickled but tensors and
builtins). It is written atomically (temp file, fsync, rename).

    {"format": FORMAT, "version": 1, "model_config": {...}, "model": state_dict,
     "epoch": int, "step": int, "best_score": float,
     # last.pt only: "optimizer": state_dict, "rng": {"torch", "numpy", "python"}}
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mcaptools.atomic import atomic_write
from progress_model.config import TrainConfig
from progress_model.errors import ModelError
from progress_model.model import ModelConfig, ProgressModel

FORMAT = "mcapprog.progress_model"
VERSION = 1

CONFIG_FILE = "config.json"
SPLIT_FILE = "split.json"
METRICS_FILE = "metrics.jsonl"
LAST = "last.pt"
BEST = "best.pt"
EVAL_DIR = "eval"
# Written first into every run directory: only a folder holding it is ever cleared by --overwrite.
RUN_MARKER = ".mcapprog-run"
RUN_MARKER_FORMAT = "mcapprog.run"
RUN_FILES = (CONFIG_FILE, SPLIT_FILE, METRICS_FILE, LAST, BEST)
# flock(2)ed by the train or resume writing the run, for its whole length (see lock_run_dir)
LOCK_FILE = ".mcapprog-lock"
# Every evaluation lists the files it writes under its folder (tables, report, results, plots) in
# this manifest, before writing them; --overwrite removes those and nothing else of eval/.
EVAL_MANIFEST = ".mcapprog-eval.json"
EVAL_MANIFEST_FORMAT = "mcapprog.eval"


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Atomically write a checkpoint (temp file, fsync, rename)."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, buf)
    try:
        with atomic_write(path) as f:
            f.write(buf.getbuffer())
    except OSError as e:
        raise ModelError(path, f"write failed: {e.strerror or e}") from e


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint dict; anything unreadable, foreign or from a newer format is a ModelError."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(path, "checkpoint not found")
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": the refusal is our one line
            warnings.simplefilter("ignore")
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
        for name, value in model.frame_out.state_dict().items():  # runs from before the readout (training-only)
            state.setdefault(f"frame_out.{name}", value)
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
    if not os.path.lexists(path) and which == BEST and (run_dir / LAST).is_file():
        path = run_dir / LAST  # a run stopped before any validation: its only checkpoint
    if os.path.lexists(path) and not path.is_file():
        raise ModelError(path, "checkpoint is not a regular file")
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
    except RecursionError:  # json's parser recurses per nesting level
        raise ModelError(path, "unreadable JSON: nested too deeply") from None


def write_json(path: Path, data: Any) -> None:
    try:
        with atomic_write(path) as f:
            f.write((json.dumps(data, indent=2, sort_keys=False) + "\n").encode())
    except OSError as e:
        raise ModelError(path, f"write failed: {e.strerror or e}") from e


def mark_run_dir(run_dir: Path) -> None:
    """Write the marker that makes `run_dir` a run directory (see is_run_dir)."""
    write_json(run_dir / RUN_MARKER, {"format": RUN_MARKER_FORMAT, "version": 1})


def is_run_dir(run_dir: Path) -> bool:
    """A folder mcapprog train made: its marker, or (runs from before the marker) a run's
    config.json and nothing but run files."""
    marker = run_dir / RUN_MARKER
    if marker.is_file() and not marker.is_symlink():
        try:
            return json.loads(marker.read_text()).get("format") == RUN_MARKER_FORMAT
        except (OSError, ValueError, AttributeError):
            return False
    try:
        cfg = json.loads((run_dir / CONFIG_FILE).read_text())
        names = {p.name for p in run_dir.iterdir()}
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and {"train", "model"} <= cfg.keys() and names <= {*RUN_FILES, EVAL_DIR}


@contextlib.contextmanager
def lock_run_dir(run_dir: Path) -> Iterator[None]:
    """Hold an exclusive flock on the run's lock file (made if absent; never removed, it is only
    a name to lock): two trains or resumes of one run at once would both write its checkpoints and
    metrics. The kernel drops the lock when the process ends, however it ends."""
    import fcntl

    path = run_dir / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as e:
        raise ModelError(path, f"cannot open the run's lock file: {e.strerror or e}") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ModelError(
                run_dir, "in use by another mcapprog train or resume (its lock is held); wait for it to finish"
            ) from None
        yield
    finally:
        os.close(fd)  # closing releases the lock


def has_checkpoint(run_dir: Path) -> bool:
    return any(os.path.lexists(run_dir / name) for name in (LAST, BEST))


def _eval_name(name: object) -> bool:
    """A name an evaluation writes: `NAME` or `plots/NAME`, no hidden names, no way out."""
    if not isinstance(name, str):
        return False
    parts = name.split("/")
    return (len(parts) == 1 or (len(parts) == 2 and parts[0] == "plots")) and not parts[-1].startswith(".")


def eval_outputs(out_dir: Path) -> list[str]:
    """The names (relative to `out_dir`) its evaluations' manifest lists; none if it has none."""
    try:
        doc = json.loads((out_dir / EVAL_MANIFEST).read_text())
    except (OSError, ValueError):
        return []
    files = doc.get("files") if isinstance(doc, dict) and doc.get("format") == EVAL_MANIFEST_FORMAT else None
    return [n for n in files if _eval_name(n)] if isinstance(files, list) else []


def record_eval_outputs(out_dir: Path, names: list[str]) -> None:
    """Add `names` to `out_dir`'s manifest (written before the files, so a killed evaluation's are known)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = sorted({*eval_outputs(out_dir), *names})
    write_json(out_dir / EVAL_MANIFEST, {"format": EVAL_MANIFEST_FORMAT, "files": files})


def remove_run_files(run_dir: Path) -> None:
    """Remove what a run writes (its files, temp files, the outputs its evaluations' manifest
    lists under eval/); anything else stays."""
    from mcaptools.atomic import TMP_PREFIX

    doomed = [run_dir / name for name in RUN_FILES] + list(run_dir.glob(f"{TMP_PREFIX}*"))
    ev = run_dir / EVAL_DIR
    if ev.is_dir() and not ev.is_symlink():
        names = eval_outputs(ev) + [EVAL_MANIFEST] + [p.name for p in ev.glob(f"{TMP_PREFIX}*")]
        if not (ev / "plots").is_symlink():  # never into a linked folder
            names += [f"plots/{p.name}" for p in ev.glob(f"plots/{TMP_PREFIX}*")]
        doomed += [ev / n for n in names if not (n.startswith("plots/") and (ev / "plots").is_symlink())]
    try:
        for p in doomed:
            if p.is_symlink() or p.is_file():
                p.unlink()
        for d in (ev / "plots", ev):
            if d.is_dir() and not d.is_symlink() and not any(d.iterdir()):
                d.rmdir()
        (run_dir / RUN_MARKER).unlink(missing_ok=True)
    except OSError as e:
        raise ModelError(run_dir, f"cannot clear the run directory: {e.strerror or e}") from e


# --- runs opened for evaluation and prediction -------------------------------------------------


def resolve_device(name: str) -> torch.device:
    """`auto` → cuda if available, else cpu; `cpu` / `cuda` as asked."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ModelError(None, "--device cuda asked but no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise ModelError(None, f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def extraction_precision(config: TrainConfig, device: torch.device) -> str:
    """The precision a run's backbone features are computed in: a fine-tuned backbone in bf16 on
    CUDA and fp32 elsewhere (as it trained); a frozen one as its config asks (auto → bf16 where supported)."""
    from progress_model.cache import resolve_precision

    if config.model.finetune:
        return "bf16" if device.type == "cuda" else "fp32"
    return resolve_precision(config.precision, device)


@dataclass
class LoadedRun:
    """A trained run opened for evaluation or prediction."""

    run_dir: Path
    config: TrainConfig
    split: dict[str, Any]
    model: ProgressModel
    checkpoint: dict[str, Any]
    device: torch.device

    def precision(self) -> str:
        return extraction_precision(self.config, self.device)


def open_run_for_eval(run_dir: Path, which: str = BEST, device: str = "auto") -> LoadedRun:
    """A trained run: its config, split and model (best.pt by default), on `device`."""
    cfg_path = run_dir / CONFIG_FILE
    if not run_dir.is_dir():
        raise ModelError(run_dir, "run directory not found")
    stored = read_json(cfg_path)
    if not isinstance(stored, dict) or "train" not in stored:
        raise ModelError(cfg_path, "not a progress-model run config")
    cfg = TrainConfig.from_dict(stored["train"])
    split = read_json(run_dir / SPLIT_FILE)
    model, ckpt = load_model(run_dir, which)
    dev = resolve_device(device)
    return LoadedRun(run_dir, cfg, split, model.to(dev), ckpt, dev)


def source_commit() -> str | None:
    """The git commit of mcapprog's source when it runs from a checkout (its root holds .git),
    else None (an installed wheel). `git rev-parse`, bounded: None if git is missing or slow."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if len(commit) == 40 else None


def provenance(device: torch.device, precision: str, cache_dir: str | None, digests: dict[str, str]) -> dict[str, Any]:
    """What produced a run, for config.json's "provenance": versions, source commit, the resolved
    device and precision, the feature cache folder and each episode's image digest (by path)."""
    from importlib import metadata

    from mcaptools import __version__
    from progress_model.cache import default_cache_dir

    try:
        lerobot: str | None = metadata.version("lerobot")
    except metadata.PackageNotFoundError:
        lerobot = None
    return {
        "mcapprog": __version__,
        "torch": torch.__version__,
        "lerobot": lerobot,
        "git_commit": source_commit(),
        "device": str(device),
        "precision": precision,
        "cache_dir": str(Path(cache_dir or default_cache_dir()).resolve()),
        "image_digests": digests,
    }
