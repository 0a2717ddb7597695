"""Recorded flights in and out (ovs_jax.robot.bags): a rendered trial written as a ROS 2
bag (sqlite3 and MCAP) replays through the servo to the goal poses and plans the
in-process rendered trial had; bad bags are one-line errors or reported drops."""

import math

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from ovs_jax.robot import bags
from ovs_jax.robot.flights import rendered_flight, write_replay_recording


@pytest.fixture(scope="module")
def recorded():
    """The first three frames of a rendered OVS trial (t_f 4 s, seed 0) and the loop's
    events."""
    return rendered_flight(4.0, max_frames=3)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_recorded_flight_replays_to_the_trials_goal_poses_and_plans(recorded, storage, tmp_path):
    flight, events = recorded
    path = bags.write_flight(
        tmp_path / "flight.bag", flight.camera, flight.frames, goal_image=flight.goal_image,
        storage=storage,
    )  # fmt: skip
    read = bags.read_flight(path)
    assert read.dropped == [] and len(read.frames) == len(flight.frames) == 3
    assert read.camera == flight.camera
    np.testing.assert_array_equal(read.goal_image, flight.goal_image)
    for mine, theirs in zip(flight.frames, read.frames, strict=True):
        assert theirs.t == pytest.approx(mine.t, abs=1e-9)
        np.testing.assert_array_equal(theirs.image, mine.image)
        np.testing.assert_array_equal(theirs.depth, mine.depth.astype(np.float32))
        for field in ("position", "velocity", "rotation", "angular_velocity"):
            np.testing.assert_allclose(
                getattr(theirs.state, field), getattr(mine.state, field), atol=1e-12
            )
    frames, ticks, alarms = bags.replay_flight(read, t_f=4.0, deadline=math.inf)
    assert alarms == []  # every frame 0.1 s after the last: no failsafe
    for event, tick in zip(events, ticks, strict=True):
        assert tick.pose.num_inliers == event.pose.num_inliers
        np.testing.assert_allclose(tick.pose.position, event.pose.position, atol=1e-9)
        np.testing.assert_allclose(
            tick.plan.control_points, event.plan.control_points, rtol=1e-8, atol=1e-8
        )
    out = bags.write_flight(tmp_path / "replay.bag", read.camera, frames, storage=storage)
    rrd = write_replay_recording(tmp_path / "replay.rrd", frames)
    assert rrd.stat().st_size > 0
    again = bags.read_flight(out)  # the outputs' topics beside the frames
    assert len(again.frames) == 3 and again.goal_image is None
    with pytest.raises(ValueError, match="exists"):
        bags.write_flight(out, read.camera, frames)


def _write_raw(path, messages):
    """A bag of ``(topic, msgtype, t, msg)`` as given (for broken bags)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9) as w:
        conns = {}
        for topic, kind, t, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, kind, typestore=ts)
            w.write(conns[topic], int(t * 1e9), ts.serialize_cdr(msg, kind))


def test_bad_bags_are_one_line_errors_or_reported_drops(recorded, tmp_path):
    flight, _ = recorded
    cam, f0, f1 = flight.camera, flight.frames[0], flight.frames[1]
    kind = "sensor_msgs/msg/Image"
    info = (
        "/camera/camera_info",
        "sensor_msgs/msg/CameraInfo",
        0.0,
        bags.camera_info_message(cam, 0.0),
    )
    odom = ("/odom", "nav_msgs/msg/Odometry", 0.0, bags.odometry_message(f0.state, 0.0))

    def image(t, frame=f0, msg=None):
        return ("/camera/image", kind, t, msg or bags.image_message(frame.image, t))

    def depth(t, d=f0.depth):
        return ("/camera/depth", kind, t, bags.depth_message(d, t))

    _write_raw(tmp_path / "no_depth", [info, odom, image(0.0)])
    with pytest.raises(
        ValueError, match=r"no topic /camera/depth \(the bag has /camera/camera_info"
    ):
        bags.read_flight(tmp_path / "no_depth")
    odd = bags.image_message(f0.image, 0.0)
    odd.encoding = "yuv422"
    _write_raw(tmp_path / "yuv", [info, odom, image(0.0, msg=odd), depth(0.0)])
    with pytest.raises(ValueError, match="'yuv422' is not supported"):
        bags.read_flight(tmp_path / "yuv")
    _write_raw(tmp_path / "sizes", [info, odom, image(0.0), depth(0.0, f0.depth[:, :100])])
    with pytest.raises(ValueError, match="its depth 100x480"):
        bags.read_flight(tmp_path / "sizes")
    # logged in order, stamped out of order
    late, early = bags.image_message(f0.image, 0.1), bags.image_message(f1.image, 0.05)
    bad = [info, odom, depth(0.0), image(0.0, msg=late), image(0.1, msg=early)]
    _write_raw(tmp_path / "backwards", bad)
    with pytest.raises(ValueError, match="stamps go backwards"):
        bags.read_flight(tmp_path / "backwards")
    # an image without its depth (a dropped depth frame) is reported, not flown
    _write_raw(tmp_path / "gap", [info, odom, image(0.0), depth(0.0), image(0.1, f1)])
    gap = bags.read_flight(tmp_path / "gap")
    assert len(gap.frames) == 1 and gap.dropped == ["image at 0.100 s: no depth within 0.005 s"]
    wrong = cam.replace(fx=500.0)
    with pytest.raises(ValueError, match="disagrees with the camera"):
        bags.replay_flight(gap, t_f=4.0, goal_image=flight.goal_image, camera=wrong)
    with pytest.raises(ValueError, match="no goal image"):
        bags.replay_flight(gap, t_f=4.0)
    with pytest.raises(ValueError, match="no such bag"):
        bags.read_flight(tmp_path / "nowhere")
    (tmp_path / "junk").mkdir()
    with pytest.raises(ValueError, match="not a readable ROS 2 bag"):
        bags.read_flight(tmp_path / "junk")


def test_depth_in_millimetres_and_poses_read():
    """16UC1 depths are millimetres (0: none), a PoseStamped state is at rest."""
    mm = np.array([[0, 1500], [250, 65535]], np.uint16)
    msg = bags.depth_message(np.zeros((2, 2)), 0.0)
    msg.encoding, msg.step, msg.data = "16UC1", 4, mm.view(np.uint8).reshape(-1)
    np.testing.assert_allclose(bags.depth_from_message(msg), [[np.inf, 1.5], [0.25, 65.535]])
    ts = get_typestore(Stores.ROS2_HUMBLE)
    odom = bags.odometry_message(
        bags.State(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0]), np.eye(3), np.zeros(3)),
        0.0,
    )
    stamped = ts.types["geometry_msgs/msg/PoseStamped"](header=odom.header, pose=odom.pose.pose)
    state = bags.state_from_message(stamped)
    np.testing.assert_allclose(state.position, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(state.velocity, 0.0)


def test_a_gap_in_the_frames_is_a_failsafe_event(recorded, tmp_path):
    """Frames 0.8 s apart: the setpoints streamed in between hold; the next frame's
    state resumes the servo; the events are written to the output bag."""
    flight, _ = recorded
    f0, f1 = flight.frames[0], flight.frames[1]
    gap = bags.Flight(flight.camera, flight.goal_image, [f0, f1._replace(t=0.8)], [])
    frames, _, alarms = bags.replay_flight(gap, t_f=4.0, deadline=math.inf)
    assert [(e.previous, e.mode) for e in alarms] == [("servo", "hold"), ("hold", "servo")]
    assert alarms[0].t == pytest.approx(0.5) and alarms[1].t == pytest.approx(0.8)
    out = bags.write_flight(tmp_path / "out", flight.camera, frames, events=alarms)
    assert len(bags.read_flight(out).frames) == 2


def test_record_and_replay_refuse_bad_paths_in_one_line(tmp_path, capsys):
    from ovs_jax.cli import main

    (tmp_path / "taken").mkdir()
    assert main(["record", "--out", str(tmp_path / "taken")]) == 2
    assert "exists: a bag is written only into a new folder" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    assert "no such bag" in capsys.readouterr().err
