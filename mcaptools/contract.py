"""The MCAP episode contract: topics, schemas, names and metadata keys.

Every other part of mcapprog imports its names from here; docs/contract.md
describes the same contract for people. Changing anything here is a format
change: bump CONTRACT_VERSION.
"""

from __future__ import annotations

import json
import re
from dataclasses import MISSING, asdict, dataclass, field
from pathlib import Path, PurePath
from typing import Any, NoReturn

# 3: a rewritten file (annotate, predict) has data-section CRC 0 and no CRC-checkpoint record;
# 2: base pose + /tf, ICC-tagged recorded JPEGs, units. 1 and 2 are still read.
CONTRACT_VERSION = "3"

FPS = 50
FRAME_NS = 1_000_000_000 // FPS  # 20 ms between frames; every channel shares this clock

CAMERAS: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")
# Every camera name the ALOHA recorders use, in their configs' order (stationary ALOHA and
# ALOHA 2 add cam_low); an episode lists its cameras in this order, unknown names after.
CAMERA_ORDER: tuple[str, ...] = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
ARM_JOINTS: tuple[str, ...] = (
    "waist",
    "shoulder",
    "elbow",
    "forearm_roll",
    "wrist_angle",
    "wrist_rotate",
    "gripper",
)
SIDES: tuple[str, ...] = ("left", "right")
JOINT_NAMES: tuple[str, ...] = tuple(f"{s}_{j}" for s in SIDES for j in ARM_JOINTS)
N_JOINTS = len(JOINT_NAMES)  # 14, left arm first
BASE_FIELDS: tuple[str, ...] = ("linear", "angular")  # m/s, rad/s
JOINT_FIELDS: tuple[str, ...] = ("position", "velocity", "effort")
# Name in EpisodeInfo.absent of each optional Signals field the source may lack.
ABSENT_NAMES: dict[str, str] = {"velocity": "joint_velocity", "effort": "joint_effort", "base": "base_velocity"}

TASKS: tuple[str, ...] = ("cabinet", "chair", "elevator", "shrimp", "wash_pan", "wipe_wine")
# Each task's instruction, the task string its dataset frames carry (sample datasets, export lerobot).
TASK_TEXT: dict[str, str] = {
    "cabinet": "Open the cabinet, store the pot inside and close the cabinet.",
    "chair": "Push the chairs in under the table.",
    "elevator": "Press the elevator button and ride into the elevator.",
    "shrimp": "Saute the shrimp, flip them and serve them on the plate.",
    "wash_pan": "Rinse and scrub the pan in the sink.",
    "wipe_wine": "Lift the wine glass, wipe the spilled wine and put the glass back.",
}

# --- topics -----------------------------------------------------------------
JOINT_STATES_TOPIC = "/joint_states"  # foxglove.JointStates: position, velocity, effort
ACTION_TOPIC = "/action"  # foxglove.JointStates: commanded position only
BASE_TOPIC = "/base/odometry"  # foxglove.Odometry: linear_velocity.x, angular_velocity.z, pose (integrated)
TF_TOPIC = "/tf"  # foxglove.FrameTransform odom → base_link, the integrated base pose (contract 2)
PROGRESS_TOPIC = "/progress"  # JSON, one message per frame (annotate)
SEGMENT_TOPIC = "/progress/segment"  # JSON, one message (annotate)
PREDICTED_TOPIC = "/progress/predicted"  # JSON, one message per frame (predict)


def image_topic(camera: str) -> str:
    """Topic of one camera's foxglove.CompressedImage stream."""
    return f"/cameras/{camera}/image"


def camera_of_topic(topic: str) -> str | None:
    """Inverse of image_topic; None for non-image topics."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[1] == "cameras" and parts[3] == "image":
        return parts[2]
    return None


SIGNAL_TOPICS: tuple[str, ...] = (JOINT_STATES_TOPIC, ACTION_TOPIC, BASE_TOPIC, TF_TOPIC)
ANNOTATION_TOPICS: tuple[str, ...] = (PROGRESS_TOPIC, SEGMENT_TOPIC)
PREDICTION_TOPICS: tuple[str, ...] = (PREDICTED_TOPIC,)

# --- schemas ----------------------------------------------------------------
COMPRESSED_IMAGE_SCHEMA = "foxglove.CompressedImage"
JOINT_STATES_SCHEMA = "foxglove.JointStates"
ODOMETRY_SCHEMA = "foxglove.Odometry"
FRAME_TRANSFORM_SCHEMA = "foxglove.FrameTransform"

# Units as recorded, never converted (foxglove.JointState documents N·m and rad; the recorder's
# effort is motor current). Written into the episode metadata and each signal channel's metadata.
UNITS: dict[str, str] = {
    "position": "rad; grippers: normalised finger position, 0 closed .. 1 open",
    "velocity": "rad/s; grippers: normalised units/s",
    "effort": "mA (raw motor current, not torque)",
    "action": "rad (commanded position); grippers: normalised 0 closed .. 1 open",
    "base_linear": "m/s (wheel odometry, forward)",
    "base_angular": "rad/s (yaw rate, counter-clockwise)",
    "base_pose": "m, m, rad (x, y, yaw in odom, integrated from the base velocities)",
}
PROGRESS_SCHEMA = "mcapprog.Progress"
SEGMENT_SCHEMA = "mcapprog.Segment"

PHASES: tuple[str, ...] = ("before", "during", "after")

# JSON schemas carry `properties`: Foxglove rejects a JSON channel whose schema has none.
PROGRESS_JSON_SCHEMA: dict[str, Any] = {
    "title": PROGRESS_SCHEMA,
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "description": "frame index in the episode"},
        "progress": {"type": "number", "minimum": 0, "maximum": 1},
        "phase": {"type": "string", "enum": list(PHASES)},
    },
    "required": ["frame", "progress", "phase"],
}
SEGMENT_JSON_SCHEMA: dict[str, Any] = {
    "title": SEGMENT_SCHEMA,
    "type": "object",
    "properties": {
        "start_frame": {"type": "integer"},
        "end_frame": {"type": "integer"},
        "start_time_s": {"type": "number", "description": "seconds from episode start"},
        "end_time_s": {"type": "number"},
        "start_source": {"type": "string"},
        "end_source": {"type": "string"},
    },
    "required": ["start_frame", "end_frame"],
}

# --- metadata records -------------------------------------------------------
EPISODE_METADATA = "mcapprog.episode"
ANNOTATION_METADATA = "mcapprog.annotation"
PREDICTION_METADATA = "mcapprog.prediction"


def ordered_cameras(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Camera names in CAMERA_ORDER, names it does not know after them, alphabetically."""
    known = [c for c in CAMERA_ORDER if c in names]
    return (*known, *sorted(c for c in names if c not in CAMERA_ORDER))


# Names that may become part of a file or folder name (task ids, cameras): no separators, no dots.
SAFE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_\-]{0,63}")
MAX_FRAMES = 10**8  # ~23 days at 50 Hz: anything beyond is a forged count


def episode_index_of(path: PurePath) -> int:
    """N of `episode_N.hdf5` / `episode_N.mcap` (0 when the name has no number)."""
    m = re.search(r"episode_(\d+)$", path.stem)
    return int(m.group(1)) if m else 0


def mcap_files_under(folder: Path) -> list[Path]:
    """Every episode file (*.mcap, hidden temp files skipped) under `folder`, naturally sorted:
    per folder, episode_2 before episode_10. The one finder every stage uses."""
    return sorted(
        (p for p in folder.rglob("*.mcap") if not p.name.startswith(".")),
        key=lambda p: (p.parent, episode_index_of(p), p.name),
    )


def frame_log_time(start_time_ns: int, frame: int) -> int:
    """Log time of frame `frame`: start + frame × 20 ms."""
    return start_time_ns + frame * FRAME_NS


@dataclass(frozen=True)
class EpisodeInfo:
    """The episode-level Metadata record written by convert.

    MCAP metadata is a str→str map; scalar fields are stored as text and
    structured fields as JSON (see to_metadata / from_metadata).
    """

    task: str
    source_path: str
    source_format: str  # "hdf5" | "hdf5-raw" | "lerobot"
    source_fingerprint: str
    source_episode: int
    frame_count: int
    start_time_ns: int
    image_digest: str  # xxh3-128 over every camera's JPEG bytes (see episode.writer.ImageDigest)
    converter_version: str
    fps: int = FPS
    cameras: tuple[str, ...] = CAMERAS
    joint_names: tuple[str, ...] = JOINT_NAMES
    image_size: tuple[int, int] = (480, 640)  # height, width
    color_order: str = "RGB"  # channel order of the arrays cv2.imdecode returns (see docs/contract.md)
    color_tag: str = "none"  # "icc-swap-red-blue": recorded JPEGs tagged for true colours in viewers
    jpeg_quality: str = "passthrough"  # "passthrough" or the cv2 quality used to encode
    derived: dict[str, str] = field(default_factory=dict)  # signal -> how it was derived
    absent: tuple[str, ...] = ()  # signals the source does not have (never invented)
    units: dict[str, str] = field(default_factory=lambda: dict(UNITS))
    contract_version: str = CONTRACT_VERSION

    def to_metadata(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for key, value in asdict(self).items():
            out[key] = value if isinstance(value, str) else json.dumps(value)
        return out

    @classmethod
    def from_metadata(cls, data: dict[str, str]) -> EpisodeInfo:
        kwargs: dict[str, Any] = {}
        for name, f in cls.__dataclass_fields__.items():
            if name not in data:
                continue
            raw = data[name]
            if f.type == "str":
                kwargs[name] = raw
            else:
                try:
                    value = json.loads(raw)
                except ValueError:
                    raise ValueError(f"field {name} is not JSON: {raw[:40]!r}") from None
                kwargs[name] = tuple(value) if isinstance(value, list) else value
        missing = [
            n
            for n, f in cls.__dataclass_fields__.items()
            if n not in kwargs and f.default is MISSING and f.default_factory is MISSING
        ]
        if missing:
            raise ValueError(f"missing field {', '.join(missing)}")
        info = cls(**kwargs)
        info.validate()
        return info

    def validate(self) -> None:
        """ValueError naming the first field that is not what convert writes (forged or
        third-party metadata): every later stage may then trust types, ranges and names."""

        def bad(name: str, why: str) -> NoReturn:
            raise ValueError(f"field {name} {why}, got {getattr(self, name)!r:.60}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        if not SAFE_NAME.fullmatch(self.task):
            bad("task", "must be a task id (letters, digits, '_', '-')")
        if not is_int(self.source_episode) or not 0 <= self.source_episode < 10**12:
            bad("source_episode", "must be an integer ≥ 0")
        if not is_int(self.frame_count) or not 1 <= self.frame_count <= MAX_FRAMES:
            bad("frame_count", f"must be an integer 1..{MAX_FRAMES}")
        if not is_int(self.fps) or self.fps != FPS:
            bad("fps", f"must be {FPS}")
        if not is_int(self.start_time_ns) or not 0 < self.start_time_ns < 2**63 - MAX_FRAMES * FRAME_NS:
            bad("start_time_ns", "must be a positive integer of nanoseconds")
        if (
            not isinstance(self.cameras, tuple)
            or not self.cameras
            or len(set(self.cameras)) != len(self.cameras)
            or not all(isinstance(c, str) and SAFE_NAME.fullmatch(c) for c in self.cameras)
        ):
            bad("cameras", "must be a list of distinct camera names")
        if self.joint_names != JOINT_NAMES:
            bad("joint_names", f"must be the {N_JOINTS} Mobile ALOHA joints")
        if (
            not isinstance(self.image_size, tuple)
            or len(self.image_size) != 2
            or not all(is_int(v) and 0 < v <= 65535 for v in self.image_size)
        ):
            bad("image_size", "must be [height, width]")
        if not isinstance(self.derived, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.derived.items()
        ):
            bad("derived", "must be a map of signal → text")
        if not isinstance(self.absent, tuple) or not all(isinstance(a, str) for a in self.absent):
            bad("absent", "must be a list of signal names")

    @property
    def has_base(self) -> bool:
        return "base_velocity" not in self.absent


@dataclass(frozen=True)
class Segment:
    """The annotated action: frames [start_frame, end_frame] and where each side came from."""

    start_frame: int
    end_frame: int
    start_source: str  # e.g. "rule cabinet.toml#3f2a… [start]" or "override: reason"
    end_source: str
    fps: int = FPS

    @property
    def start_time_s(self) -> float:
        return self.start_frame / self.fps

    @property
    def end_time_s(self) -> float:
        return self.end_frame / self.fps

    def to_json(self) -> dict[str, Any]:
        return {
            "start_frame": self.start_frame,
            "end_frame": self.end_frame,
            "start_time_s": self.start_time_s,
            "end_time_s": self.end_time_s,
            "start_source": self.start_source,
            "end_source": self.end_source,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Segment:
        """ValueError unless start and end are whole frames with 0 ≤ start < end."""
        if not isinstance(data, dict):
            raise ValueError("segment is not a JSON object")
        for key in ("start_frame", "end_frame"):
            v = data.get(key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"segment {key} must be a whole frame number, got {v!r:.40}")
        if not 0 <= data["start_frame"] < data["end_frame"]:
            raise ValueError(f"segment frames {data['start_frame']}..{data['end_frame']} are not 0 ≤ start < end")
        return cls(
            start_frame=int(data["start_frame"]),
            end_frame=int(data["end_frame"]),
            start_source=str(data.get("start_source", "")),
            end_source=str(data.get("end_source", "")),
        )


def progress_labels(frame_count: int, segment: Segment) -> tuple[list[float], list[str]]:
    """Linear progress p_t = (t − t_S)/(t_E − t_S) inside the segment; 0 before, 1 after."""
    span = segment.end_frame - segment.start_frame
    values: list[float] = []
    phases: list[str] = []
    for t in range(frame_count):
        if t < segment.start_frame:
            values.append(0.0)
            phases.append("before")
        elif t > segment.end_frame:
            values.append(1.0)
            phases.append("after")
        else:
            values.append((t - segment.start_frame) / span)
            phases.append("during")
    return values, phases


@dataclass
class Signals:
    """An episode's robot signals as arrays, one row per frame (float32, or float64 where the
    source stores float64).

    `velocity`, `effort` and `base` are None where the source does not have them (static
    ALOHA has no base, early recordings no effort, the LeRobot copy no base velocity);
    `derived` names the signals computed rather than recorded.
    """

    position: Any  # np.ndarray (T, 14)
    velocity: Any | None  # np.ndarray (T, 14)
    effort: Any | None  # np.ndarray (T, 14)
    action: Any  # np.ndarray (T, 14)
    base: Any | None  # np.ndarray (T, 2): linear m/s, angular rad/s
    derived: dict[str, str] = field(default_factory=dict)

    @property
    def frame_count(self) -> int:
        return int(self.position.shape[0])

    @property
    def absent(self) -> tuple[str, ...]:
        """EpisodeInfo.absent of these signals, e.g. ("joint_effort", "base_velocity")."""
        return tuple(name for f, name in ABSENT_NAMES.items() if getattr(self, f) is None)

    def joint(self, field_name: str, joint: str) -> Any:
        """One joint's column of position / velocity / effort."""
        return getattr(self, field_name)[:, JOINT_NAMES.index(joint)]
