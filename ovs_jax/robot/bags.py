"""Recorded flights in and out: ROS 2 bags (sqlite3 or MCAP storage) with standard
messages, read and written without ROS by the pure-Python ``rosbags`` package (an
edge module: file I/O).

A flight is a sequence of camera frames — the image (``sensor_msgs/Image``, ``rgb8``;
``bgr8`` and ``mono8`` read too), its depth (``32FC1`` metres; ``16UC1`` millimetres
read too, 0 meaning none), the ``sensor_msgs/CameraInfo`` and the vehicle's state
(``nav_msgs/Odometry``: pose in the world frame, twist in the body frame;
``geometry_msgs/PoseStamped`` read too, at rest) — plus the goal image once. The
servo's outputs are written as the goal pose it measured (``PoseStamped``), the plan
it flies (``nav_msgs/Path``) and the setpoint
(``trajectory_msgs/MultiDOFJointTrajectory``: position, attitude, velocity and body
rates, acceleration). The world frame is the planning frame (x forward, z up; ENU
for a vehicle that plans in ENU), the body frame FLU (:mod:`.frames` converts).

:func:`read_flight` pairs each image with the depth of the same stamp and the
latest state at or before it; frames it cannot pair are dropped and reported, never
flown on stale data. :func:`replay_flight` runs :class:`~ovs_jax.robot.Servo` over a
read flight tick by tick and writes its outputs to a new bag.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..planning.setpoints import Setpoint
from ..simulation.measurement import pose_in_world
from ..simulation.servo import Servo
from ..validation import check_positive
from ..vehicles.state import State
from .failsafe import Failsafe
from .frames import quaternion_from_rotation, rotation_from_quaternion

__all__ = [
    "STORAGES",
    "BagTopics",
    "Flight",
    "FlightFrame",
    "read_flight",
    "replay_flight",
    "write_flight",
]

STORAGES = ("sqlite3", "mcap")
"""The rosbag2 storage plugins written and read."""


@dataclasses.dataclass(frozen=True)
class BagTopics:
    """The topic names of a flight's bag (configurable: :func:`read_flight`)."""

    image: str = "/camera/image"
    depth: str = "/camera/depth"
    camera_info: str = "/camera/camera_info"
    state: str = "/odom"
    goal_image: str = "/goal/image"
    goal_pose: str = "/ovs/goal_pose"
    plan: str = "/ovs/plan"
    setpoint: str = "/ovs/setpoint"
    failsafe: str = "/ovs/failsafe"


class FlightFrame(NamedTuple):
    """One camera frame of a flight: time ``t`` [s], ``image`` ``(H, W, 3)`` BGR (or
    ``(H, W)`` gray) ``uint8``, ``depth (H, W)`` [m] (inf: none), the vehicle's
    ``state`` (:class:`~ovs_jax.State`) and what the servo made of it, where known:
    the measured ``pose`` (:class:`~ovs_jax.perception.GoalPose`), the ``plan`` flown
    from ``plan_time`` [s] and the ``setpoint`` (:class:`~ovs_jax.robot.Setpoint`)."""

    t: float
    image: np.ndarray
    depth: np.ndarray
    state: State
    pose: object = None
    plan: object = None
    plan_time: float | None = None
    setpoint: Setpoint | None = None


class Flight(NamedTuple):
    """A read flight: the ``camera`` (from its ``CameraInfo``), the goal image (BGR,
    None if the bag has none), the paired ``frames`` and ``dropped``, one line per
    frame that could not be paired."""

    camera: Camera
    goal_image: np.ndarray | None
    frames: list
    dropped: list


@functools.lru_cache(maxsize=1)
def _typestore():
    """The ROS 2 Humble message definitions (standard messages, built in)."""
    return get_typestore(Stores.ROS2_HUMBLE)


def _msg(name: str):
    return _typestore().types[name]


def _stamp(t: float):
    ns = int(round(float(t) * 1e9))
    return _msg("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(t: float, frame_id: str):
    return _msg("std_msgs/msg/Header")(stamp=_stamp(t), frame_id=frame_id)


def _seconds(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _vector(v):
    return _msg("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(rotation):
    w, x, y, z = (float(c) for c in np.asarray(quaternion_from_rotation(np.asarray(rotation))))
    return _msg("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)


def _rotation(q) -> np.ndarray:
    return np.asarray(rotation_from_quaternion(np.array([q.w, q.x, q.y, q.z])))


def _pose(position, rotation):
    p = _msg("geometry_msgs/msg/Point")(
        x=float(position[0]), y=float(position[1]), z=float(position[2])
    )
    return _msg("geometry_msgs/msg/Pose")(position=p, orientation=_quaternion(rotation))


# -- messages ---------------------------------------------------------------------------


def image_message(image, t: float, frame_id: str = "camera"):
    """A ``sensor_msgs/Image`` of a BGR ``(H, W, 3)`` (written ``rgb8``) or gray
    ``(H, W)`` (``mono8``) ``uint8`` image at time ``t`` [s]."""
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3):
        raise ValueError(
            f"image must be uint8 (H, W, 3) BGR or (H, W) gray, got {a.dtype} {a.shape}"
        )
    rgb = a[..., ::-1] if a.ndim == 3 else a
    channels = 1 if a.ndim == 2 else 3
    return _msg("sensor_msgs/msg/Image")(
        header=_header(t, frame_id),
        height=a.shape[0],
        width=a.shape[1],
        encoding="mono8" if channels == 1 else "rgb8",
        is_bigendian=0,
        step=a.shape[1] * channels,
        data=np.ascontiguousarray(rgb).reshape(-1),
    )


def depth_message(depth, t: float, frame_id: str = "camera"):
    """A ``sensor_msgs/Image`` ``32FC1`` of metric depths ``(H, W)`` [m] (inf: none)."""
    d = np.ascontiguousarray(np.asarray(depth, np.float32))
    return _msg("sensor_msgs/msg/Image")(
        header=_header(t, frame_id),
        height=d.shape[0],
        width=d.shape[1],
        encoding="32FC1",
        is_bigendian=0,
        step=d.shape[1] * 4,
        data=d.view(np.uint8).reshape(-1),
    )


def image_from_message(msg) -> np.ndarray:
    """The BGR (or gray) ``uint8`` image of a ``sensor_msgs/Image`` (``rgb8``,
    ``bgr8``, ``mono8``; ValueError naming any other encoding)."""
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(msg.encoding)
    if channels is None:
        raise ValueError(f"image encoding {msg.encoding!r} is not supported (rgb8, bgr8, mono8)")
    rows = np.asarray(msg.data, np.uint8).reshape(msg.height, msg.step)
    a = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.ascontiguousarray(a[..., 0])
    return np.ascontiguousarray(a[..., ::-1] if msg.encoding == "rgb8" else a)


def depth_from_message(msg) -> np.ndarray:
    """The metric depth ``(H, W)`` [m] of a ``sensor_msgs/Image``: ``32FC1`` metres,
    or ``16UC1`` millimetres (0: no depth, read as inf); ValueError otherwise."""
    if msg.encoding == "32FC1":
        dtype, scale = np.dtype("<f4" if not msg.is_bigendian else ">f4"), 1.0
    elif msg.encoding == "16UC1":
        dtype, scale = np.dtype("<u2" if not msg.is_bigendian else ">u2"), 1e-3
    else:
        raise ValueError(f"depth encoding {msg.encoding!r} is not supported (32FC1 m, 16UC1 mm)")
    rows = np.asarray(msg.data, np.uint8).reshape(msg.height, msg.step)
    raw = rows[:, : msg.width * dtype.itemsize].copy().view(dtype).reshape(msg.height, msg.width)
    depth = raw.astype(float) * scale
    if msg.encoding == "16UC1":
        depth[raw == 0] = np.inf
    return depth


def camera_info_message(camera: Camera, t: float, frame_id: str = "camera"):
    """The ``sensor_msgs/CameraInfo`` of a pinhole :class:`~ovs_jax.Camera` (no
    distortion; the mount pitch is not part of it)."""
    fx, fy, cx, cy = (float(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    return _msg("sensor_msgs/msg/CameraInfo")(
        header=_header(t, frame_id),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]),
        binning_x=0,
        binning_y=0,
        roi=_msg("sensor_msgs/msg/RegionOfInterest")(
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def camera_from_info(msg, pitch: float = 0.0) -> Camera:
    """The :class:`~ovs_jax.Camera` of a ``CameraInfo`` (its K; ``pitch`` the mount's)."""
    if np.any(np.abs(np.asarray(msg.d, float)) > 1e-12):
        raise ValueError("the CameraInfo has lens distortion: rectify the images first")
    k = np.asarray(msg.k, float)
    return Camera(k[0], k[4], k[2], k[5], int(msg.width), int(msg.height), pitch=pitch)


def odometry_message(state: State, t: float, frame_id: str = "world", child: str = "body"):
    """A ``nav_msgs/Odometry`` of ``state``: the pose in the world frame, the twist
    (``R_WBᵀ v`` and ω) in the body frame, as ROS defines it."""
    r = np.asarray(state.rotation)
    twist = _msg("geometry_msgs/msg/Twist")(
        linear=_vector(r.T @ np.asarray(state.velocity)), angular=_vector(state.angular_velocity)
    )
    return _msg("nav_msgs/msg/Odometry")(
        header=_header(t, frame_id),
        child_frame_id=child,
        pose=_msg("geometry_msgs/msg/PoseWithCovariance")(
            pose=_pose(state.position, r), covariance=np.zeros(36)
        ),
        twist=_msg("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)),
    )


def state_from_message(msg) -> State:
    """The :class:`~ovs_jax.State` of a ``nav_msgs/Odometry`` (twist in the body
    frame) or a ``geometry_msgs/PoseStamped`` (at rest)."""
    pose = msg.pose.pose if hasattr(msg, "twist") else msg.pose
    p = pose.position
    r = _rotation(pose.orientation)
    if hasattr(msg, "twist"):
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        v = r @ np.array([lin.x, lin.y, lin.z])
        w = np.array([ang.x, ang.y, ang.z])
    else:
        v, w = np.zeros(3), np.zeros(3)
    return State(np.array([p.x, p.y, p.z]), v, r, w)


def _servo_messages(frame: FlightFrame) -> list:
    """The goal pose, plan and setpoint messages of a frame (those it has)."""
    out, t = [], frame.t
    if frame.pose is not None and frame.pose.ok:
        goal_p, goal_yaw, _, _ = pose_in_world(frame.pose, frame.state)
        pose = _pose(goal_p, np.asarray(yaw_rotation(float(goal_yaw))))
        stamped = _msg("geometry_msgs/msg/PoseStamped")
        out.append(("goal_pose", stamped(header=_header(t, "world"), pose=pose)))
    if frame.plan is not None:
        start = t if frame.plan_time is None else frame.plan_time
        poses = [
            _msg("geometry_msgs/msg/PoseStamped")(
                header=_header(start + float(s), "world"), pose=_pose(p, np.eye(3))
            )
            for s, p in zip(
                np.asarray(frame.plan.times), np.asarray(frame.plan.position), strict=True
            )
        ]
        out.append(("plan", _msg("nav_msgs/msg/Path")(header=_header(t, "world"), poses=poses)))
    sp = frame.setpoint
    if sp is not None:
        twist = _msg("geometry_msgs/msg/Twist")
        point = _msg("trajectory_msgs/msg/MultiDOFJointTrajectoryPoint")(
            transforms=[
                _msg("geometry_msgs/msg/Transform")(
                    translation=_vector(sp.state.position), rotation=_quaternion(sp.state.rotation)
                )
            ],
            velocities=[
                twist(linear=_vector(sp.state.velocity), angular=_vector(sp.state.angular_velocity))
            ],
            accelerations=[twist(linear=_vector(sp.flat[2, :3]), angular=_vector(np.zeros(3)))],
            time_from_start=_msg("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
        )
        trajectory = _msg("trajectory_msgs/msg/MultiDOFJointTrajectory")
        out.append(
            (
                "setpoint",
                trajectory(header=_header(t, "world"), joint_names=["body"], points=[point]),
            )
        )
    return out


# -- bags -------------------------------------------------------------------------------


def write_flight(
    path,
    camera: Camera,
    frames,
    *,
    goal_image=None,
    storage: str = "sqlite3",
    topics=None,
    events=(),
) -> Path:
    """Write a flight as a new ROS 2 bag at ``path`` (a folder; refused if it exists):
    per :class:`FlightFrame` its image, depth, camera info and odometry (and those of
    the servo's goal pose, plan and setpoint it has), the goal image at the first
    frame's time, and each failsafe event (``events``) as a ``std_msgs/String`` on
    ``topics.failsafe``. ``storage``: ``"sqlite3"`` or ``"mcap"``. Returns the path."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    path, topics = Path(path), topics or BagTopics()
    if path.exists():
        raise ValueError(f"{path} exists: a bag is written only into a new folder")
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to write")
    ts = _typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    kinds = {
        "image": "sensor_msgs/msg/Image",
        "depth": "sensor_msgs/msg/Image",
        "camera_info": "sensor_msgs/msg/CameraInfo",
        "state": "nav_msgs/msg/Odometry",
        "goal_image": "sensor_msgs/msg/Image",
        "goal_pose": "geometry_msgs/msg/PoseStamped",
        "plan": "nav_msgs/msg/Path",
        "setpoint": "trajectory_msgs/msg/MultiDOFJointTrajectory",
        "failsafe": "std_msgs/msg/String",
    }
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {
            k: writer.add_connection(getattr(topics, k), kind, typestore=ts)
            for k, kind in kinds.items()
        }

        def put(kind, msg, t):
            writer.write(conns[kind], int(round(t * 1e9)), ts.serialize_cdr(msg, kinds[kind]))

        if goal_image is not None:
            put("goal_image", image_message(goal_image, frames[0].t), frames[0].t)
        for f in frames:
            put("image", image_message(f.image, f.t), f.t)
            put("depth", depth_message(f.depth, f.t), f.t)
            put("camera_info", camera_info_message(camera, f.t), f.t)
            put("state", odometry_message(f.state, f.t), f.t)
            for kind, msg in _servo_messages(f):
                put(kind, msg, f.t)
        for e in events:
            text = f"{e.previous} -> {e.mode}: {e.reason}"
            put("failsafe", _msg("std_msgs/msg/String")(data=text), e.t)
    return path


def read_flight(
    path, *, topics=None, max_skew: float = 0.005, max_state_age: float = 0.5
) -> Flight:
    """Read a flight from the ROS 2 bag at ``path`` (sqlite3 or MCAP).

    Each image is paired with the depth whose stamp is within ``max_skew`` [s] of its
    own and the latest state at most ``max_state_age`` [s] before it (or ``max_skew``
    after); an image without them is dropped (``Flight.dropped`` says why).

    Raises:
      ValueError: the bag lacks a named topic (the topics it has are listed), an
        encoding is not supported, an image and its depth differ in size, the camera
        info changes, or a topic's stamps go backwards.
    """
    topics, path = topics or BagTopics(), Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such bag")
    ts = _typestore()
    try:
        reader = Reader(path)
    except Exception as exc:  # rosbags' own errors: not a rosbag2 folder, a bad metadata.yaml
        raise ValueError(f"{path}: not a readable ROS 2 bag ({exc})") from None
    with reader:
        have = sorted(reader.topics)
        needed = (topics.image, topics.depth, topics.camera_info, topics.state)
        missing = [t for t in needed if t not in have]
        if missing:
            raise ValueError(f"{path}: no topic {missing[0]} (the bag has {', '.join(have)})")
        by_topic: dict = {t: [] for t in (*needed, topics.goal_image)}
        wanted = [c for c in reader.connections if c.topic in by_topic]
        for con, _, raw in reader.messages(connections=wanted):
            msg = ts.deserialize_cdr(raw, con.msgtype)
            by_topic[con.topic].append((_seconds(msg.header), msg))
    for topic, items in by_topic.items():
        stamps = [s for s, _ in items]
        back = next((i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]), None)
        if back is not None:
            raise ValueError(
                f"{topic}: stamps go backwards at message {back} ({stamps[back - 1]:.6f} s, then "
                f"{stamps[back]:.6f} s)"
            )
    infos = by_topic[topics.camera_info]
    if not infos:
        raise ValueError(f"{path}: {topics.camera_info} holds no message")
    camera = camera_from_info(infos[0][1])
    for s, info in infos[1:]:
        if camera_from_info(info) != camera:
            raise ValueError(f"{topics.camera_info}: the camera changes at {s:.3f} s")
    goals = by_topic[topics.goal_image]
    goal = image_from_message(goals[0][1]) if goals else None
    depths = by_topic[topics.depth]
    depth_stamps = np.array([s for s, _ in depths])
    states = by_topic[topics.state]
    state_stamps = np.array([s for s, _ in states])
    frames, dropped = [], []
    for s, msg in by_topic[topics.image]:
        j = int(np.argmin(np.abs(depth_stamps - s))) if len(depths) else -1
        if j < 0 or abs(depth_stamps[j] - s) > max_skew:
            dropped.append(f"image at {s:.3f} s: no depth within {max_skew} s")
            continue
        k = int(np.searchsorted(state_stamps, s + max_skew, side="right")) - 1
        if k < 0 or s - state_stamps[k] > max_state_age:
            dropped.append(f"image at {s:.3f} s: no state within {max_state_age} s before it")
            continue
        image, depth = image_from_message(msg), depth_from_message(depths[j][1])
        if image.shape[:2] != depth.shape:
            raise ValueError(
                f"image at {s:.3f} s is {image.shape[1]}x{image.shape[0]}, its depth "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )
        if image.shape[:2] != (camera.height, camera.width):
            raise ValueError(
                f"image at {s:.3f} s is {image.shape[1]}x{image.shape[0]}, the camera info "
                f"{camera.width}x{camera.height}"
            )
        frames.append(FlightFrame(s, image, depth, state_from_message(states[k][1])))
    return Flight(camera, goal, frames, dropped)


def replay_flight(
    flight: Flight,
    *,
    t_f: float,
    goal_image=None,
    camera: Camera | None = None,
    failsafe: dict | None = None,
    setpoint_rate: float = 20.0,
    **servo_options,
):
    """Run a :class:`~ovs_jax.robot.Servo` (``t_f``, ``servo_options``) inside a
    :class:`~ovs_jax.robot.failsafe.Failsafe` (its options: ``failsafe``) over a read
    :class:`Flight` tick by tick, the setpoints streamed at ``setpoint_rate`` [Hz]
    between frames as a vehicle would ask for them (so a gap in the frames is a
    failsafe event, as in flight). The goal image is the flight's (or
    ``goal_image``), the camera its CameraInfo's (``camera``, when given, must agree
    with it). Returns ``(frames, ticks, events)``: the frames with the servo's pose,
    plan and the setpoint flown at each (write them with :func:`write_flight`), its
    :class:`~ovs_jax.robot.ServoTick` s and the
    :class:`~ovs_jax.robot.failsafe.FailsafeEvent` s.

    Raises:
      ValueError: no goal image, or a ``camera`` that disagrees with the bag's.
    """
    goal = flight.goal_image if goal_image is None else goal_image
    if goal is None:
        raise ValueError("the bag has no goal image: pass goal_image")
    if camera is not None:
        mine = (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
        c = flight.camera
        theirs = (c.fx, c.fy, c.cx, c.cy, c.width, c.height)
        if not all(
            math.isclose(float(a), float(b), rel_tol=1e-9)
            for a, b in zip(mine, theirs, strict=True)
        ):
            raise ValueError(f"the bag's CameraInfo {theirs} disagrees with the camera {mine}")
    check_positive(setpoint_rate, "setpoint_rate")
    servo = Servo(goal, camera or flight.camera, t_f=t_f, **servo_options)
    guard = Failsafe(servo, **(failsafe or {}))
    frames, ticks, previous = [], [], None
    for f in flight.frames:
        if previous is not None:  # the setpoints streamed between the frames
            for t in np.arange(previous + 1.0 / setpoint_rate, f.t - 1e-9, 1.0 / setpoint_rate):
                guard.setpoint(float(t))
        tick = guard.tick(f.image, f.depth, f.state, f.t)
        _, setpoint = guard.setpoint(f.t)
        ticks.append(tick)
        frames.append(
            f._replace(pose=tick.pose, plan=tick.plan, plan_time=tick.plan_time, setpoint=setpoint)
        )
        previous = f.t
    return frames, ticks, list(guard.events)
