"""The moving target in rendered fidelity: the platform drawn where the car carries it,
seen in rendered images, measured by OpenCV features and the 4-DoF RANSAC PnP
(docs/design.md §15).

The world is two scenes: the static road (:data:`~ovs_jax.world.scene.ROAD_SCENE`)
and the platform on the car (:data:`~ovs_jax.world.scene.PLATFORM_SCENE`, a rigid
body in the target's frame at t = 0), drawn together by one
:class:`~ovs_jax.world.Renderer` with the body at the target's true pose of each
frame (:func:`~ovs_jax.planning.moving_goal.rigid_motion`). The goal image is the
platform alone (sky behind it) seen from the desired relative pose. Each frame the
rendered loop (:func:`~ovs_jax.simulation.rendered.fly_rendered`) renders the true
view + depth, estimates the goal pose against the goal image and packs the inliers
as the loop's frame; the moving controllers (the MPC with :class:`~.moving.MovingTarget`,
:class:`~.moving.TargetIBVSController`) read it as they read the ideal frames: no
ground truth reaches them (the true target only draws the image and scores the
landmarks' ground-truth view). The loop's options are the ideal moving loop's
(real-time iterations), so the two fidelities differ only in the measurement.
"""

from __future__ import annotations

import jax
import numpy as np

from ..geometry.camera import Camera
from ..perception.features import ImageFeatures, describe_image
from ..world.render import Renderer
from ..world.scene import PLATFORM_SCENE, ROAD_SCENE, Scene, load_scene, packaged_scene_path
from .loop import FrameRow, TrialTrace
from .measurement import FrontEnd
from .moving import MovingScenario, TargetControllerSpec, moving_scene
from .rendered import RenderedSensor, fly_rendered
from .sensing import SensorErrors
from .types import MPCOptions

__all__ = [
    "moving_renderer",
    "platform_goal_image",
    "run_rendered_moving_trial",
]


def _packaged(name: str) -> Scene:
    return load_scene(packaged_scene_path(name))


def moving_renderer(
    camera: Camera | None = None, road: Scene | None = None, platform: Scene | None = None
) -> Renderer:
    """The moving world's renderer: the static ``road`` (default: the packaged road
    scene) and the rigid ``platform`` (default: the packaged platform on the car),
    drawn at the ``body_pose`` of each call, for ``camera`` (default
    :meth:`Camera.default`)."""
    camera = Camera.default() if camera is None else camera
    road = _packaged(ROAD_SCENE) if road is None else road
    platform = _packaged(PLATFORM_SCENE) if platform is None else platform
    return Renderer(road, camera, body=platform)


def platform_goal_image(
    scenario: MovingScenario,
    camera: Camera | None = None,
    platform: Scene | None = None,
    *,
    detector: str = "sift",
    max_features: int | None = 1000,
) -> ImageFeatures:
    """The goal image: the ``platform`` alone (the sky behind it) seen from the desired
    relative pose (:attr:`MovingScenario.offset`, heading with the car) with the
    target at the origin, heading 0; its features (OpenCV ``detector``, at most
    ``max_features``)."""
    camera = Camera.default() if camera is None else camera
    platform = _packaged(PLATFORM_SCENE) if platform is None else platform
    view = Renderer(platform, camera)(np.asarray(scenario.offset, float), np.eye(3))
    return describe_image(view.bgr, detector=detector, max_features=max_features)


def _padded_rows(rows: list, count: int) -> FrameRow:
    """The frames' rows stacked and padded to ``count`` frames with the last row, not
    flying (the ideal trace's layout: every trial ``num_replans`` frames)."""
    stacked = jax.tree_util.tree_map(lambda *a: np.stack(a), *rows)
    extra = count - len(rows)
    if extra <= 0:
        return stacked

    def pad(a):
        return np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])

    padded = jax.tree_util.tree_map(pad, stacked)
    flying = np.concatenate([stacked.flying, np.zeros(extra, bool)])
    return padded._replace(flying=flying)


def run_rendered_moving_trial(
    scenario: MovingScenario,
    weights,
    seed: int,
    *,
    method: str = "mpc",
    options: MPCOptions,
    renderer: Renderer | None = None,
    goal_image: ImageFeatures | None = None,
    errors: SensorErrors | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
    observer=None,
) -> TrialTrace:
    """One rendered moving-target trial (module docstring) of ``method`` (``"mpc"``:
    OVS or PBVS by ``weights``; ``"ibvs"``: IBVS with the prediction fed forward) with
    force-noise ``seed``, for ``scenario.meet_time + options.margin``.

    Args:
      scenario: the :class:`~.moving.MovingScenario`.
      weights: the planner's cost weights (unused by IBVS).
      options: the loop's :class:`~ovs_jax.MPCOptions` (the moving sweep's, margin =
        the follow time).
      renderer: :func:`moving_renderer` (default: the packaged scenes, default camera).
      goal_image: :func:`platform_goal_image` (default: from the scenario).
      errors: the front end's :class:`~ovs_jax.SensorErrors` (default none).
      observer: called with each frame's :class:`~ovs_jax.simulation.ReplanEvent`.

    Returns:
      :class:`~.loop.TrialTrace` of the trial (no batch dim; ``num_replans`` frames,
      those past the stop not flying), which
      :func:`~.moving.meeting_errors` scores once stacked.
    """
    if not isinstance(scenario, MovingScenario):
        raise TypeError(f"scenario must be a MovingScenario, got {type(scenario).__name__}")
    if not isinstance(options, MPCOptions):
        raise TypeError(f"options must be an ovs_jax.MPCOptions, got {type(options).__name__}")
    fixed = moving_scene(scenario)
    renderer = moving_renderer(fixed.camera) if renderer is None else renderer
    if goal_image is None:
        goal_image = platform_goal_image(
            scenario, fixed.camera, detector=detector, max_features=max_features
        )
    spec = TargetControllerSpec(method, tuple(float(x) for x in scenario.offset))
    front_end = FrontEnd(detector, max_features, errors)
    sensor = RenderedSensor.build(
        renderer, goal_image, fixed, options, seed, spec, front_end, options.max_features
    )
    t_f = float(scenario.meet_time)
    rows, loop = fly_rendered(sensor, spec, weights, options, t_f, seed, observer)
    return TrialTrace(
        _padded_rows(rows, options.num_replans(t_f)),
        np.asarray(loop.failed),
        np.asarray(loop.failure_time),
        np.asarray(loop.state.position),
        np.asarray(fixed.start.position),
    )
