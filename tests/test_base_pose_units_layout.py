"""The base pose (Odometry.pose and /tf odom → base_link), units in the metadata, and `mcapprog layout`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from conftest import assert_one_line_error, run_app
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

from mcaptools import contract
from mcaptools.episode.odometry import decode_base, decode_odometry, integrate_pose
from mcaptools.episode.reader import EpisodeReader


def test_integrator_follows_an_arc_and_a_line() -> None:
    v, w, n = 0.5, 0.3, 500
    pose = integrate_pose(np.tile([v, w], (n, 1)))
    t = (n - 1) / contract.FPS
    yaw = w * t
    # midpoint heading: chord length v·dt instead of 2v/ω·sin(ω·dt/2), relative error (ω·dt)²/24
    np.testing.assert_allclose(pose[-1], [v / w * np.sin(yaw), v / w * (1 - np.cos(yaw)), yaw], rtol=2e-6, atol=1e-12)
    straight = integrate_pose(np.tile([0.2, 0.0], (51, 1)))
    np.testing.assert_allclose(straight[-1], [0.2, 0.0, 0.0], atol=1e-12)  # 1 s at 0.2 m/s
    assert (integrate_pose(np.tile([0.2, 0.1], (3, 1)))[0] == 0).all()  # starts at the origin


def test_converted_episode_drives_in_odom(converted_hdf5: Path) -> None:
    r = EpisodeReader(converted_hdf5 / "episode_0.mcap")
    base = r.signals().base
    odo = r.iter_topic(contract.BASE_TOPIC)
    tf = [FrameTransform.FromString(m) for m in r.iter_topic(contract.TF_TOPIC)]
    expected = integrate_pose(base)
    assert len(tf) == len(odo) == r.frame_count
    last = Odometry.FromString(odo[-1])
    assert (last.frame_id, last.body_frame_id) == ("odom", "base_link")
    assert (tf[-1].parent_frame_id, tf[-1].child_frame_id) == ("odom", "base_link")
    for k in (0, 60, r.frame_count - 1):
        o = Odometry.FromString(odo[k])
        assert (o.pose.position.x, o.pose.position.y) == (tf[k].translation.x, tf[k].translation.y)
        assert o.pose.position.x == expected[k, 0] and o.pose.orientation.z == np.sin(expected[k, 2] / 2)
        assert tf[k].rotation.w == np.cos(expected[k, 2] / 2) and tf[k].timestamp == o.timestamp
    assert expected[-1, 0] > 0.05  # the sample's cabinet base drives forward
    np.testing.assert_array_equal(decode_odometry(odo)[:, :2], expected[:, :2])


def test_contract1_odometry_still_reads() -> None:
    rows = np.array([[0.25, -0.5], [0.0, 1.0]])
    msgs = []
    for lin, ang in rows:  # contract 1: frame ids and velocities, no pose
        msg = Odometry(frame_id="odom", body_frame_id="base_link")
        msg.linear_velocity.x, msg.angular_velocity.z = lin, ang
        msgs.append(msg.SerializeToString())
    np.testing.assert_array_equal(decode_base(msgs), rows)
    assert (decode_odometry(msgs)[:, 3] == 1).all()  # identity orientation where a file has no pose


def test_units_in_channel_and_episode_metadata(converted_hdf5: Path) -> None:
    r = EpisodeReader(converted_hdf5 / "episode_0.mcap")
    meta = {c.topic: dict(c.metadata) for c in r.summary.channels.values()}
    js = meta[contract.JOINT_STATES_TOPIC]
    assert js["unit.effort"].startswith("mA") and "normalised" in js["unit.position"]
    assert meta[contract.BASE_TOPIC]["unit.base_linear"].startswith("m/s")
    assert r.info.units == contract.UNITS and r.info.contract_version == contract.CONTRACT_VERSION == "3"


def test_layout_for_a_file(converted_hdf5: Path, tmp_path: Path) -> None:
    r = run_app("layout", converted_hdf5 / "episode_0.mcap")
    assert r.returncode == 0, r.stderr
    layout = json.loads(r.stdout)
    cfg = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    panels = leaves(layout["layout"])
    assert sorted(panels) == sorted(cfg)  # every panel placed once, every placed panel configured
    images = [cfg[p]["imageMode"]["imageTopic"] for p in panels if p.startswith("ImageViewPanel!")]
    assert images == [contract.image_topic(c) for c in contract.CAMERAS]
    paths = [x["value"] for p in panels if p.startswith("Plot!") for x in cfg[p]["paths"]]
    topics = EpisodeReader(converted_hdf5 / "episode_0.mcap").topics | {
        contract.PREDICTED_TOPIC,
        contract.PROGRESS_TOPIC,
    }
    assert all(p.split(".")[0] in topics for p in paths)
    assert "/progress.progress" in paths and "/progress/predicted.progress" in paths
    for side in contract.SIDES:
        for field in contract.JOINT_FIELDS:
            assert f'/joint_states.joints[:]{{name=="{side}_elbow"}}.{field}' in paths
    assert '/joint_states.joints[:]{name=="right_gripper"}.effort' in paths
    assert "/base/odometry.linear_velocity.x" in paths and any(p.startswith("3D!") for p in panels)
    r = run_app("layout", "--cameras", "cam_high")
    assert (
        r.returncode == 0
        and len([p for p in json.loads(r.stdout)["configById"] if p.startswith("ImageViewPanel!")]) == 1
    )
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nope")
    r = run_app("layout", bad)
    assert r.returncode != 0 and r.stdout == ""
    assert_one_line_error(r.stderr, "x.mcap", "not an MCAP file")
