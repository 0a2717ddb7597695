"""Flights for the robot path: a rendered trial of the default scenario as a
:class:`~ovs_jax.robot.bags.Flight` (what ``ovs record`` writes as a bag), and a
Rerun recording of a replayed flight (an edge module: rendering and file output).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.rotations import yaw_rotation
from ..perception.landmarks import goal_landmarks
from ..planning.setpoints import sample_plan
from ..simulation.measurement import pose_in_world
from ..simulation.rendered import run_rendered_trial
from ..simulation.types import Scenario
from ..world.render import Renderer
from ..world.scene import DEFAULT_SCENE, load_scene, packaged_scene_path
from .bags import Flight, FlightFrame

__all__ = ["rendered_flight", "rendered_world", "write_replay_recording"]


class _Enough(Exception):
    """Ends a rendered trial after the frames asked for."""


def _default_world():
    """The default scenario, its scene's renderer and the goal view."""
    scenario = Scenario.default()
    renderer = Renderer(load_scene(packaged_scene_path(DEFAULT_SCENE)), scenario.camera)
    goal = scenario.goal
    goal_view = renderer(np.asarray(goal.position), np.asarray(yaw_rotation(float(goal.yaw))))
    return scenario, renderer, goal_view


def rendered_world():
    """The default scenario's world (docs/design.md §6) for a servo: ``(scenario, the
    goal view (a :class:`~ovs_jax.world.render.Render`), camera(state) -> (image,
    depth))``, the camera rendering the scene at a state's pose."""
    scenario, renderer, goal_view = _default_world()

    def camera(state):
        view = renderer(np.asarray(state.position), np.asarray(state.rotation))
        return view.bgr, view.depth

    return scenario, goal_view, camera


def rendered_flight(
    t_f: float = 4.0,
    *,
    weights=None,
    seed: int = 0,
    max_frames: int | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
) -> tuple[Flight, list]:
    """A rendered OVS (or, with ``weights.image = 0``, PBVS) trial of the default
    scenario (docs/design.md §6) with force-noise ``seed``, as a :class:`Flight`: per
    frame the rendered image and depth, the true state, and what the loop measured
    and flew (the goal pose, the plan flown from that frame and when it started, the
    setpoint at the frame). ``max_frames``: stop after that many frames (None: the
    whole trial). Returns ``(flight, the loop's ReplanEvents)``."""
    scenario, renderer, goal_view = _default_world()
    landmarks = goal_landmarks(goal_view.bgr, goal_view.depth, scenario.camera, scenario.goal)
    weights = scenario.vehicle.default_weights() if weights is None else weights
    events = []

    def observe(event):
        events.append(event)
        if max_frames is not None and len(events) >= max_frames:
            raise _Enough

    try:
        run_rendered_trial(
            scenario, renderer, goal_view.bgr, landmarks, t_f, weights, seed,
            observer=observe, detector=detector, max_features=max_features,
        )  # fmt: skip
    except _Enough:
        pass
    frames, plan_time, last = [], None, None
    for e in events:
        view = renderer(np.asarray(e.state.position), np.asarray(e.state.rotation))
        setpoint = None
        if e.plan is not None:
            cp = np.asarray(e.plan.control_points)
            if last is None or not np.array_equal(cp, last):
                plan_time, last = e.time, cp  # a new plan flies from this frame
            setpoint = sample_plan(e.plan, plan_time, e.time, scenario.vehicle)
        frames.append(
            FlightFrame(
                e.time, e.image, view.depth, e.state, e.pose, e.plan,
                None if e.plan is None else plan_time, setpoint,
            )
        )  # fmt: skip
    return Flight(scenario.camera, goal_view.bgr, frames, []), events


def write_replay_recording(path, frames) -> Path:
    """A Rerun recording (``.rrd``) of a replayed flight's frames: the vehicle's
    position (``world/vehicle``), the goal pose it measured (``world/goal_pose``),
    the plan flown (``world/plan``), the camera image (``camera/image``) and the
    measured image error (``plots/pixel_error``) along ``sim_time``."""
    import rerun as rr

    rec = rr.RecordingStream("ovs_jax_replay")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for f in frames:
        rec.set_time("sim_time", duration=float(f.t))
        rec.log("world/vehicle", rr.Points3D([np.asarray(f.state.position)], radii=0.12))
        rec.log("camera/image", rr.Image(np.asarray(f.image)[..., ::-1]))
        if f.pose is not None and f.pose.ok:
            goal_p, _, _, _ = pose_in_world(f.pose, f.state)
            rec.log("world/goal_pose", rr.Points3D([goal_p], colors=[0, 200, 0], radii=0.15))
            pix = np.asarray(f.pose.pixels) - np.asarray(f.pose.goal_pixels)
            if pix.size:
                error = float(np.mean(np.linalg.norm(pix, axis=-1)))
                rec.log("plots/pixel_error", rr.Scalars([error]))
        if f.plan is not None:
            rec.log("world/plan", rr.LineStrips3D([np.asarray(f.plan.position)], radii=0.03))
    rec.flush()
    rec.disconnect()
    return Path(path)
