"""Damaged message payloads inside an otherwise valid episode are one line naming the file, never
a traceback (issue 25): JointStates of 5 joints in annotate and predict (A36), an empty JPEG
payload in train (also when a DataLoader worker process decodes it) and predict (cv2.error),
and a corrupt JPEG that libjpeg still decodes prints none of libjpeg's `Corrupt JPEG data` lines."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

import pytest
from conftest import assert_one_line_error, tiny_train_args
from forge import replaced_topic
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from mcaptools import contract
from mcaptools.cli import main


def run_main(*args: str | Path) -> tuple[int, str]:
    """`mcapprog ARGS` in process; (exit code, everything written to fd 2 and sys.stderr)."""
    err = io.StringIO()
    with tempfile.TemporaryFile() as fd2:
        saved = os.dup(2)
        os.dup2(fd2.fileno(), 2)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                try:
                    main([str(a) for a in args])
                    code = 0
                except SystemExit as e:
                    code = int(e.code or 0)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        fd2.seek(0)
        return code, err.getvalue() + fd2.read().decode(errors="replace")


def one_line(code: int, stderr: str, *needles: str) -> None:
    assert code == 1, stderr
    assert len([ln for ln in stderr.splitlines() if ln.strip()]) == 1, stderr
    assert_one_line_error(stderr, *needles)


def five_joints(payloads: list[bytes]) -> list[bytes]:
    out = []
    for data in payloads:
        msg = JointStates.FromString(data)
        del msg.joints[5:]
        out.append(msg.SerializeToString())
    return out


def empty_frames(payloads: list[bytes]) -> list[bytes]:
    out = []
    for data in payloads:
        msg = CompressedImage.FromString(data)
        msg.data = b""
        out.append(msg.SerializeToString())
    return out


def corrupt_frames(payloads: list[bytes]) -> list[bytes]:
    """Every frame cut after 70 % of its bytes, then its end marker: libjpeg decodes it, printing
    `Corrupt JPEG data: premature end of data segment` on fd 2."""
    out = []
    for data in payloads:
        msg = CompressedImage.FromString(data)
        msg.data = msg.data[: len(msg.data) * 7 // 10] + b"\xff\xd9"
        out.append(msg.SerializeToString())
    return out


def test_five_joints_annotate(converted_hdf5: Path, tmp_path: Path) -> None:
    ep = replaced_topic(
        converted_hdf5 / "episode_0.mcap", tmp_path / "episode_0.mcap", contract.JOINT_STATES_TOPIC, five_joints
    )
    one_line(*run_main("annotate", ep, "--rules", "cabinet"), "episode_0.mcap", "has 5 joints")


def test_five_joints_predict(tiny_run: Path, sample: list[Path], tmp_path: Path) -> None:
    ep = replaced_topic(sample[0], tmp_path / sample[0].name, contract.JOINT_STATES_TOPIC, five_joints)
    one_line(*run_main("predict", tiny_run, ep, "--dry-run"), sample[0].name, "has 5 joints")


def test_empty_jpeg_predict(tiny_run: Path, sample: list[Path], tmp_path: Path) -> None:
    ep = replaced_topic(sample[0], tmp_path / sample[0].name, contract.image_topic("cam_high"), empty_frames)
    one_line(*run_main("predict", tiny_run, ep, "--dry-run", "--from-start"), sample[0].name, "empty JPEG")


@pytest.mark.parametrize("workers", ["0", "1"])  # 1: the error is raised in a DataLoader worker process
def test_empty_jpeg_train(sample: list[Path], tmp_path: Path, workers: str) -> None:
    data = tmp_path / "data"
    data.mkdir()
    for p in sample[:5]:
        (data / p.name).symlink_to(p)
    (data / sample[0].name).unlink()
    replaced_topic(sample[0], data / sample[0].name, contract.image_topic("cam_high"), empty_frames)
    args = tiny_train_args(data, tmp_path / "run", tmp_path / "cache", "--epochs", "1", "--cameras", "cam_high")
    args[args.index("--num-workers") + 1] = workers
    one_line(*run_main(*args), sample[0].name, "empty JPEG")


def test_corrupt_jpeg_decodes_quietly(tiny_run: Path, sample: list[Path], tmp_path: Path) -> None:
    ep = replaced_topic(sample[0], tmp_path / sample[0].name, contract.image_topic("cam_high"), corrupt_frames)
    code, stderr = run_main("predict", tiny_run, ep, "--dry-run", "--from-start")
    assert code == 0, stderr
    assert "Corrupt JPEG" not in stderr and "premature end" not in stderr, stderr
