"""Online prediction: one multiview frame in, progress out, LSTM state carried between calls.

    p = Predictor.load("runs/cabinet")
    p.reset()                                     # a new episode
    for frames in camera_stream:                  # {"cam_high": HxWx3 RGB uint8, ...}
        progress = p.step(frames)

`predict_episodes` drives the same model over recorded episodes (every frame, including
those outside the annotated action) and writes the predicted-progress channel.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from mcaptools import contract
from mcaptools.contract import Signals
from mcaptools.errors import McapprogError
from progress_model.cache import extract, set_channels_last
from progress_model.dataset import decode_flag, decode_frame
from progress_model.errors import ModelError
from progress_model.model import LSTMState, ProgressModel

if TYPE_CHECKING:
    from mcaptools.rules.language import Rules


def signals_prefix(signals: Signals, n: int) -> Signals:
    """The first `n` frames of `signals` (views, no copies); absent arrays stay None."""
    arrays = ("position", "velocity", "effort", "action", "base")
    cut: dict[str, Any] = {k: None if getattr(signals, k) is None else getattr(signals, k)[:n] for k in arrays}
    return dataclasses.replace(signals, **cut)


class CausalStart:
    """The task's start rule run online: is the action under way, given the signals so far?

    The rule is evaluated on the prefix of the episode seen so far; with `at = "first"` and a
    hold of h frames, a start at t_S is known from frame t_S + h − 1 on (`lag_frames`). Only
    `at = "first"` start rules can run online (the others need the future).
    """

    def __init__(self, rules: Rules) -> None:
        side = rules.start
        if side.at != "first":
            raise ModelError(
                rules.path, f"start rule at = {side.at!r} needs the future; online prediction needs at = 'first'"
            )
        self.rules = rules
        self.side = side
        smooth = max((leaf.smooth_frames for leaf in side.leaves()), default=1)
        # frames after t_S before the rule can tell (offsets move the boundary, not the knowledge)
        self.lag_frames = max(side.hold_frames, 1) - 1 + smooth // 2 + max(side.offset_frames, 0)

    def find(self, signals: Signals) -> int | None:
        """The start frame the rule finds in `signals` (a prefix), or None yet."""
        from mcaptools.rules.engine import side_frame

        return side_frame(self.side, signals)

    def scan(self, signals: Signals) -> tuple[int, int] | None:
        """(t_S, first frame at which it is known) over a recorded episode, as online; None: never."""
        for t in range(signals.frame_count):
            found = self.find(signals_prefix(signals, t + 1))
            if found is not None:
                return found, t
        return None


def _unlike(member: ProgressModel, first: ProgressModel) -> str | None:
    """Why `member` cannot be averaged with `first` frame by frame (other views or input side), or None."""
    a, b = member.cfg, first.cfg
    if (tuple(a.cameras), a.side) == (tuple(b.cameras), b.side):
        return None
    return (
        f"ensemble member reads {','.join(a.cameras)} at {a.side}², the first run {','.join(b.cameras)} at "
        f"{b.side}²: members must read the same views at the same size"
    )


class Predictor:
    """A trained model run causally, frame by frame.

    With a start rule (`CausalStart`), progress is 0 until the rule finds the action's start;
    then the model runs from a fresh state over the frames since t_S (kept in a short buffer)
    and on, as evaluation feeds it the action. Without one, the model runs from the first frame.
    Features are computed as the cache computes them (same decode, precision, fp16 rounding).
    `others`: more (model, precision) members of an ensemble; progress is then the mean of every
    member's, each with its own LSTM state (as `evaluate --ensemble` scores them). Members read the
    same cameras at the same input side.
    """

    def __init__(
        self,
        model: ProgressModel,
        precision: str = "fp32",
        device: torch.device | None = None,
        start: CausalStart | None = None,
        others: Sequence[tuple[ProgressModel, str]] = (),
    ) -> None:
        self.model = model.eval()
        self.device = device or model.out.weight.device
        self.precision = precision
        self.cameras = tuple(model.cfg.cameras)
        self.size = model.cfg.side
        self.members = [(self.model, precision), *((m.eval(), p) for m, p in others)]
        for m, _ in self.members[1:]:
            if (why := _unlike(m, self.model)) is not None:
                raise ModelError(None, why)
        self.start = start
        self.states: list[LSTMState | None] = [None] * len(self.members)
        self.frames_seen = 0
        self.started_at: int | None = None  # t_S once the rule has found it
        self.detected_at: int | None = None  # the frame at which it did
        self._pending: collections.deque[tuple[int, torch.Tensor]] = collections.deque(
            maxlen=(start.lag_frames + 2) if start else 1
        )
        for m, p in self.members:
            set_channels_last(m.backbone, p == "bf16")

    @classmethod
    def load(
        cls,
        run_dir: str | Path,
        checkpoint: str = "best.pt",
        device: str = "auto",
        rules: str | Path | None = None,
        ensemble_with: Sequence[str | Path] = (),
    ) -> Predictor:
        """The model of a run directory (best.pt, else last.pt), with the run's extraction precision;
        `rules`: a rules file whose start rule gates the model (None: run from the first frame);
        `ensemble_with`: more run directories whose models are averaged with it."""
        from mcaptools.rules import load_rules
        from progress_model.runs import open_run_for_eval

        run = open_run_for_eval(Path(run_dir), checkpoint, device)
        others = [open_run_for_eval(Path(d), checkpoint, device) for d in ensemble_with]
        for d, o in zip(ensemble_with, others):
            if (why := _unlike(o.model, run.model)) is not None:
                raise ModelError(Path(d), why)
        start = CausalStart(load_rules(rules)) if rules is not None else None
        return cls(run.model, run.precision(), run.device, start, [(o.model, o.precision()) for o in others])

    def reset(self) -> None:
        """Forget the past: the next step starts a new episode."""
        self.states, self.frames_seen = [None] * len(self.members), 0
        self.started_at = self.detected_at = None
        self._pending.clear()

    def _prepare(self, frames_by_camera: dict[str, np.ndarray]) -> torch.Tensor:
        missing = [c for c in self.cameras if c not in frames_by_camera]
        if missing:
            raise ModelError(
                None, f"step() lacks camera(s) {', '.join(missing)} (model uses {', '.join(self.cameras)})"
            )
        out = []
        for c in self.cameras:
            img = np.asarray(frames_by_camera[c])
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ModelError(None, f"{c}: expected an H×W×3 uint8 RGB image, got {img.shape} {img.dtype}")
            if img.shape[:2] != (self.size, self.size):
                # as the loader decodes JPEGs: DCT-domain halving (≈ INTER_AREA by 2) while both
                # sides stay ≥ the input size, then INTER_AREA to the square
                while img.shape[0] // 2 >= self.size and img.shape[1] // 2 >= self.size:
                    img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
                img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
            out.append(img)
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2)  # (V, 3, S, S)

    @torch.no_grad()
    def step_resized(self, frames: torch.Tensor) -> np.ndarray:
        """Consecutive model-input frames (T, V, 3, S, S) uint8 → progress (T,), state carried."""
        t, v = frames.shape[:2]
        ys = []
        for i, (model, precision) in enumerate(self.members):
            feats = extract(model, frames.flatten(0, 1), precision).view(1, t, v, -1)
            feats = feats.to(torch.float16)  # what the feature cache stores, so training sees the same
            y, self.states[i] = model.head(feats, self.states[i])
            ys.append(y[0].float().cpu().numpy())
        self.frames_seen += t
        return ys[0] if len(ys) == 1 else np.mean(ys, axis=0)

    def step(
        self, frames_by_camera: dict[str, np.ndarray], signals: Signals | None = None, frame: int | None = None
    ) -> float:
        """Progress at this frame (one RGB H×W×3 uint8 image per camera of the model).

        signals: the episode's signals up to and including this frame (needed with a start rule);
        frame: this frame's index in the episode (default: one more than the last), so a caller
        that falls behind can skip frames (the model is trained at variable frame rates).
        """
        frame = self.frames_seen if frame is None else frame
        x = self._prepare(frames_by_camera)
        if self.start is None:
            self.frames_seen = frame
            return float(self.step_resized(x[None])[0])
        if self.started_at is None:
            if signals is None:
                raise ModelError(None, "this Predictor has a start rule: step() needs the signals so far")
            self._pending.append((frame, x))
            found = self.start.find(signals)
            self.frames_seen = frame + 1
            if found is None:
                return 0.0
            self.started_at, self.detected_at = found, frame
            catch_up = [f for k, f in self._pending if k >= found] or [x]
            self._pending.clear()
            return float(self.step_resized(torch.stack(catch_up))[-1])
        y = float(self.step_resized(x[None])[0])
        self.frames_seen = frame + 1
        return y


def default_rules(task: str) -> Path:
    """The shipped rules file of a task (`mcapprog rules list`)."""
    from mcaptools.rules.shipped import rules_dir, shipped_rules

    return shipped_rules().get(task, rules_dir() / f"{task}.toml")


def _decode(
    reader: Any, path: Path, camera: str, frame: int, size: int, flag: int, color_order: str, image_hw: Any
) -> np.ndarray:
    """One frame of one camera, decoded; a bad JPEG names the file, camera and frame."""
    try:
        return decode_frame(reader.jpeg(camera, frame), size, flag, color_order, image_hw=tuple(image_hw))
    except ModelError as e:
        raise ModelError(path, f"{camera} frame {frame}: {e.cause}") from e


class StartRules:
    """The causal start rule of each episode (`rules`, default the shipped rules of its task),
    each rules file loaded once."""

    def __init__(self, rules: str | Path | None) -> None:
        self.rules = Path(rules) if rules is not None else None
        self.loaded: dict[Path, CausalStart] = {}

    def __call__(self, path: Path, info: contract.EpisodeInfo) -> CausalStart:
        """The episode's start rule; ModelError when it is for another task or reads a signal the episode lacks."""
        from mcaptools.rules import load_rules

        rules_path = self.rules or default_rules(info.task)
        if rules_path not in self.loaded:
            if self.rules is None and not rules_path.is_file():
                raise ModelError(path, f"no shipped rules for task {info.task!r}: pass --rules FILE or --from-start")
            self.loaded[rules_path] = CausalStart(load_rules(rules_path))
        start = self.loaded[rules_path]
        if info.task != start.rules.task:  # the check annotate makes
            raise ModelError(path, f"episode is task '{info.task}' but {rules_path.name} is for '{start.rules.task}'")
        lacking = sorted(
            {
                (contract.ABSENT_NAMES[ref.array], ref.name)
                for leaf in start.side.leaves()
                for ref in leaf.series
                if contract.ABSENT_NAMES.get(ref.array) in info.absent
            }
        )
        if lacking:
            names = [n for _, n in lacking]
            shown = ", ".join(names[:4]) + (", …" if len(names) > 4 else "")
            raise ModelError(
                path,
                f"has no {', '.join(sorted({a.replace('_', ' ') for a, _ in lacking}))}, but the start rule of "
                f"{rules_path} reads {shown}: pass --from-start, or --rules FILE whose start rule reads "
                "signals the episode has",
            )
        return start


def predict_episodes(
    run_dir: str | Path,
    mcap_paths: Sequence[str | Path],
    checkpoint: str = "best.pt",
    device: str = "auto",
    chunk: int = 32,
    write: bool = True,
    rules: str | Path | None = None,
    from_start: bool = False,
    on_episode: Callable[[], None] | None = None,
    ensemble_with: Sequence[str | Path] = (),
) -> list[dict[str, Any]]:
    """Predict every frame of each episode as the online Predictor would, and write `/progress/predicted`.
    `ensemble_with`: more run directories, averaged with `run_dir`'s model (Predictor's `others`).

    The start rule (`rules`, default the shipped rules of each episode's task) is run causally on
    the recorded signals: progress is 0 until it finds t_S, then the model runs from a fresh state
    over t_S … (as evaluation feeds the action), so inside the action from the detection frame on
    the values are the evaluation's whole-video predictions. `from_start`: no rule, the model runs
    from frame 0. Frames are decoded as the training loader decodes them and processed `chunk` at a
    time (the same results as one by one).

    Returns one report per episode: frames, ms per frame (decode + model), the start found and
    when it was known, and the MAE (%) inside the annotated action when the episode has one
    (`mae_action`, as emitted online; `mae_action_known`: from the detection frame on).
    """
    from mcaptools.episode.reader import EpisodeReader

    paths = [Path(p) for p in mcap_paths]
    starts = None if from_start else StartRules(rules)
    if starts is not None:  # before loading the model: every episode has what its start rule reads
        for path in paths:
            with EpisodeReader(path) as reader:
                starts(path, reader.info)
    pred = Predictor.load(run_dir, checkpoint, device, ensemble_with=ensemble_with)
    reports = []
    for path in paths:
        ep = predict_episode(pred, path, starts, chunk)
        values, found, ms = ep.values, ep.found, ep.ms
        bad = ~np.isfinite(values)
        if bad.any():  # a broken checkpoint: never written as progress (NaN is not even valid JSON)
            raise ModelError(
                path,
                f"the model predicted {int(bad.sum())} non-finite progress values (first at frame {int(np.argmax(bad))}); "
                f"checkpoint {Path(run_dir) / checkpoint} is broken; nothing written",
            )
        report, phases = episode_report(ep)
        if write:
            start = (
                "frame 0" if from_start else (f"rule {found[0]} known at {found[1]}" if found else "rule never fired")
            )
            meta = {
                "run_dir": str(Path(run_dir).resolve()),
                **({"ensemble_with": ",".join(str(Path(d).resolve()) for d in ensemble_with)} if ensemble_with else {}),
                "checkpoint": checkpoint,
                "backbone": ",".join(m.cfg.backbone for m, _ in pred.members),
                "cameras": ",".join(pred.cameras),
                "input_size": str(pred.size),
                "ms_per_frame": f"{ms:.3f}",
                "start": start,
                "producer": "progress_model.predict",
            }
            write_predicted(path, values, phases, meta)
        reports.append(report)
        if on_episode is not None:
            on_episode()
    return reports


@dataclasses.dataclass
class EpisodePrediction:
    """One recorded episode, predicted: 0 before t_S and until the rule tells, the model from t_S on."""

    path: Path
    info: contract.EpisodeInfo
    segment: contract.Segment | None  # the annotated action, if any
    values: np.ndarray  # progress per frame
    found: tuple[int, int] | None  # (t_S, the frame it was known at); None: the rule never fired
    ms: float  # per frame, decode + model


def predict_episode(pred: Predictor, path: Path, starts: StartRules | None, chunk: int) -> EpisodePrediction:
    """Every frame of one episode through `pred`, `chunk` frames at a time, from the start `starts` finds."""
    from mcaptools.episode.reader import EpisodeReader

    with EpisodeReader(path) as reader:
        info, seg = reader.info, reader.segment
        lacking = [c for c in pred.cameras if c not in info.cameras]
        if lacking:
            raise ModelError(path, f"has cameras {','.join(info.cameras)}; model needs {','.join(lacking)}")
        found: tuple[int, int] | None = (0, 0)
        if starts is not None:
            try:
                found = starts(path, info).scan(reader.signals())
            except McapprogError as e:  # a signal the rule reads, unreadable: name the episode
                raise ModelError(e.path or path, e.cause) from e
        flag = decode_flag(tuple(info.image_size), pred.size)  # type: ignore[arg-type]
        pred.reset()
        values = np.zeros(info.frame_count, np.float32)
        t0 = time.perf_counter()
        if found is not None:
            first, known = found
            for start in range(first, info.frame_count, chunk):
                ks = range(start, min(start + chunk, info.frame_count))
                imgs = np.stack(
                    [
                        np.stack(
                            [
                                _decode(reader, path, c, k, pred.size, flag, info.color_order, info.image_size)
                                for c in pred.cameras
                            ]
                        )
                        for k in ks
                    ]
                )  # (T, V, S, S, 3)
                values[start : start + len(ks)] = pred.step_resized(torch.from_numpy(imgs).permute(0, 1, 4, 2, 3))
            values[first:known] = 0.0  # not known yet online: the rule tells at frame `known`
        ms = 1000 * (time.perf_counter() - t0) / max(info.frame_count, 1)
    return EpisodePrediction(path, info, seg, values, found, ms)


def episode_report(ep: EpisodePrediction) -> tuple[dict[str, Any], list[str] | None]:
    """(the episode's report, its annotated phases or None): the MAE inside the action when annotated."""
    info, seg, values, found = ep.info, ep.segment, ep.values, ep.found
    report: dict[str, Any] = {"path": str(ep.path), "frames": info.frame_count, "ms_per_frame": round(ep.ms, 3)}
    report["start_frame"], report["start_known_at"] = found if found is not None else (None, None)
    phases = None
    if seg is not None:
        labels, phases = contract.progress_labels(info.frame_count, seg)
        lab = np.asarray(labels)
        inside = slice(seg.start_frame, seg.end_frame + 1)
        report["mae_action"] = round(100 * float(np.abs(values[inside] - lab[inside]).mean()), 3)
        if found is not None and found[1] <= seg.end_frame:
            since = slice(max(found[1], seg.start_frame), seg.end_frame + 1)
            report["mae_action_known"] = round(100 * float(np.abs(values[since] - lab[since]).mean()), 3)
    return report, phases


def write_predicted(path: Path, values: np.ndarray, phases: list[str] | None, meta: dict[str, str]) -> None:
    """The predicted-progress channel and its metadata, written into the episode."""
    from mcaptools.episode.rewrite import write_progress_channel

    write_progress_channel(
        path,
        topic=contract.PREDICTED_TOPIC,
        values=values.tolist(),
        metadata_name=contract.PREDICTION_METADATA,
        metadata=meta,
        phases=phases,
    )
