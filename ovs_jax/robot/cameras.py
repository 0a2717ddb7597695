"""Camera sources for a flown servo (an edge module: files and clocks): what
:func:`~ovs_jax.robot.mavlink.fly_offboard` calls each frame, ``camera(state) ->
(image, depth)``.

- :func:`~ovs_jax.robot.flights.rendered_world`: the default scene rendered at the
  pose the autopilot reports (the camera sees the vehicle move).
- :class:`RecordedCamera`: a recording played at its own rate, from a ROS 2 bag
  (:meth:`RecordedCamera.from_bag`) or a folder of images and depth maps
  (:meth:`RecordedCamera.from_folder`). A recording does not see the vehicle move:
  it tests the chain (frames, timing, the autopilot link, the failsafe), not the
  servoing. When it runs out, it raises :class:`CameraEnded` and the flight ends.

A frame folder holds ``camera.json`` (``fx, fy, cx, cy, width, height`` and the
mount's ``pitch`` [rad], the :class:`~ovs_jax.Camera` fields), ``goal.png`` (the goal
view), and per frame ``NNNNNN.png`` (BGR or gray) with its depth ``NNNNNN.npy``
(float metres) or ``NNNNNN_depth.png`` (16-bit millimetres, 0: none), optionally
``times.csv`` (one time [s] per frame, in order; default: 10 frames per second).
:func:`write_frame_folder` writes one from frames.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from ..geometry.camera import Camera
from .bags import read_flight

__all__ = ["CameraEnded", "RecordedCamera", "write_frame_folder"]

_CAMERA_FIELDS = ("fx", "fy", "cx", "cy", "width", "height", "pitch")


class CameraEnded(Exception):
    """A recorded camera has no frame left: the flight ends."""


class RecordedCamera:
    """A recording's frames played at their own times.

    The first call is time 0 of the recording (its first frame); each call returns the
    newest frame whose time since the first frame is at most the time elapsed since the
    first call (``clock``, monotonic seconds), skipping the frames in between (as a live
    camera read slower than its rate would). After the last frame's time plus one
    frame period it raises :class:`CameraEnded`.

    Args:
      camera: the :class:`~ovs_jax.Camera` of the frames.
      goal_image: the goal view (BGR or gray ``uint8``, the camera's size).
      times: ``(N,)`` increasing frame times [s].
      frames: ``N`` callables or pairs giving ``(image (H, W[, 3]) uint8, depth (H, W)
        [m])`` (a callable is read when its frame is first used: a folder loads lazily).
      clock: the time source (default :func:`time.monotonic`).

    Raises:
      ValueError: no frames, times not increasing or not as many as the frames.
    """

    def __init__(
        self,
        camera: Camera,
        goal_image,
        times,
        frames: Sequence,
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        times = np.asarray(times, float).reshape(-1)
        if len(frames) == 0:
            raise ValueError("a recorded camera needs at least one frame")
        if times.shape[0] != len(frames):
            raise ValueError(f"{times.shape[0]} frame times for {len(frames)} frames")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise ValueError("frame times must be finite and increasing")
        self.camera, self.goal_image = camera, goal_image
        self.times, self._frames, self._clock = times - times[0], list(frames), clock
        period = float(np.median(np.diff(self.times))) if len(times) > 1 else 0.1
        self.end = float(self.times[-1]) + period
        self._t0 = None
        self.served: list[int] = []  # the index of each frame given, in order

    def __len__(self) -> int:
        return len(self._frames)

    def __call__(self, state=None):
        """The frame for now, ``(image, depth)``; ``state`` is not used (a recording
        does not see the vehicle move).

        Raises:
          CameraEnded: past the recording's end.
        """
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        elapsed = now - self._t0
        if elapsed > self.end:
            raise CameraEnded(f"the recording ended at {self.end:.2f} s")
        i = int(np.searchsorted(self.times, elapsed, side="right")) - 1
        frame = self._frames[i]
        image, depth = frame() if callable(frame) else frame
        self.served.append(i)
        return image, depth

    @classmethod
    def from_bag(cls, path, *, topics=None, clock=time.monotonic) -> RecordedCamera:
        """The frames of the ROS 2 bag at ``path``
        (:func:`~ovs_jax.robot.bags.read_flight`, its topics ``topics``), the camera
        from its ``CameraInfo``, the goal view from its goal-image topic.

        Raises:
          ValueError: as :func:`~ovs_jax.robot.bags.read_flight`; no goal image or no
            paired frame in the bag.
        """
        flight = read_flight(path, topics=topics)
        if flight.goal_image is None:
            raise ValueError(f"{path}: no goal image (the goal-image topic is empty)")
        if not flight.frames:
            raise ValueError(f"{path}: no frame with an image, its depth and a state")
        frames = [(f.image, f.depth) for f in flight.frames]
        times = [f.t for f in flight.frames]
        return cls(flight.camera, flight.goal_image, times, frames, clock=clock)

    @classmethod
    def from_folder(cls, path, *, clock=time.monotonic) -> RecordedCamera:
        """The frames of a frame folder (module docstring), read lazily.

        Raises:
          ValueError: a missing ``camera.json``, ``goal.png`` or depth file, a bad
            camera field, no frames, a ``times.csv`` of another length, an image or
            depth of another size than the camera's.
        """
        root = Path(path)
        if not root.is_dir():
            raise ValueError(f"{root}: not a folder")
        spec_file = root / "camera.json"
        if not spec_file.exists():
            raise ValueError(f"{root}: no camera.json (fields {', '.join(_CAMERA_FIELDS)})")
        spec = json.loads(spec_file.read_text(encoding="utf-8"))
        missing = [k for k in _CAMERA_FIELDS if k not in spec]
        if missing:
            raise ValueError(f"{spec_file}: no field {missing[0]}")
        camera = Camera(
            float(spec["fx"]), float(spec["fy"]), float(spec["cx"]), float(spec["cy"]),
            int(spec["width"]), int(spec["height"]), float(spec["pitch"]),
        )  # fmt: skip
        goal = _read_image(root / "goal.png", camera)
        images = sorted(p for p in root.glob("[0-9]*.png") if not p.stem.endswith("_depth"))
        if not images:
            raise ValueError(f"{root}: no frames (NNNNNN.png)")
        times_file = root / "times.csv"
        if times_file.exists():
            times = np.loadtxt(times_file, ndmin=1)
            if times.shape[0] != len(images):
                raise ValueError(f"{times_file}: {times.shape[0]} times for {len(images)} frames")
        else:
            times = np.arange(len(images)) / 10.0
        frames = [_frame_reader(p, camera) for p in images]
        return cls(camera, goal, times, frames, clock=clock)


def _read_image(path: Path, camera: Camera) -> np.ndarray:
    """A ``uint8`` image of the camera's size from ``path``."""
    if not path.exists():
        raise ValueError(f"{path}: no such image")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint8:
        raise ValueError(f"{path}: not an 8-bit image")
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"{path} is {image.shape[1]}x{image.shape[0]}, the camera {camera.width}x"
            f"{camera.height}"
        )
    return image if image.ndim == 2 else image[..., :3]


def _frame_reader(image_path: Path, camera: Camera):
    """A callable reading the frame ``image_path`` and its depth file."""

    def read():
        image = _read_image(image_path, camera)
        metres = image_path.with_suffix(".npy")
        millimetres = image_path.with_name(image_path.stem + "_depth.png")
        if metres.exists():
            depth = np.load(metres).astype(float)
        elif millimetres.exists():
            raw = cv2.imread(str(millimetres), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16:
                raise ValueError(f"{millimetres}: not a 16-bit depth image (millimetres)")
            depth = np.where(raw > 0, raw / 1000.0, np.inf)
        else:
            raise ValueError(f"{image_path}: no depth ({metres.name} or {millimetres.name})")
        if depth.shape != image.shape[:2]:
            raise ValueError(f"{image_path}: depth {depth.shape} and image sizes differ")
        return image, depth

    return read


def write_frame_folder(path, camera: Camera, goal_image, frames) -> Path:
    """Write a frame folder (module docstring) at ``path`` (a new folder): the camera,
    the goal view and ``frames`` (each with ``t``, ``image`` and ``depth`` [m], as a
    :class:`~ovs_jax.robot.bags.FlightFrame`), depths as ``.npy`` metres.

    Raises:
      FileExistsError: ``path`` exists (nothing is replaced).
    """
    root = Path(path)
    root.mkdir(parents=True, exist_ok=False)
    spec = {k: getattr(camera, k) for k in _CAMERA_FIELDS}
    spec = {k: (int(v) if k in ("width", "height") else float(v)) for k, v in spec.items()}
    (root / "camera.json").write_text(json.dumps(spec, indent=1), encoding="utf-8")
    cv2.imwrite(str(root / "goal.png"), np.asarray(goal_image))
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / f"{i:06d}.png"), np.asarray(f.image))
        np.save(root / f"{i:06d}.npy", np.asarray(f.depth, np.float32))
    np.savetxt(root / "times.csv", [f.t for f in frames], fmt="%.9f")
    return root
