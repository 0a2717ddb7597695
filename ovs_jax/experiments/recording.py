"""Rerun recordings of closed-loop trials (an edge module: rerun-sdk and file output).

One ``.rrd`` file holds a whole sweep so that OVS and PBVS at every speed can be
compared in one viewer. Timeline ``sim_time`` (seconds since the trial start).
Entity layout (``<trial>`` = ``ovs_tf3.00_s0`` etc.):

* ``world/scene/<quad>``: the scene's quads as textured meshes (static);
  ``world/landmarks`` the goal-image landmarks, ``world/goal`` the goal pose.
* ``world/<trial>/flown``: the flown path (static, whole trial);
  ``world/<trial>/plan``: the plan flown from each re-plan;
  ``world/<trial>/vehicle``: the body pose at each re-plan, with
  ``world/<trial>/vehicle/camera`` its pinhole camera and (rendered trials)
  ``.../camera/image`` the rendered view, ``.../camera/image/matches`` the inlier
  features (green) and ``.../camera/image/goal_pixels`` their goal positions (red)
  joined by ``.../camera/image/errors`` segments.
* ``goal_image``: the goal view (static) with its landmarks.
* ``plots/pixel_error/<trial>``, ``plots/gt_pixel_error/<trial>``,
  ``plots/inliers/<trial>``, ``plots/matches/<trial>``, ``plots/visible/<trial>``
  and the vehicle's control series ``plots/<series>/<trial>`` (its ``control_series``:
  the quadrotor's ``thrust`` and ``torque_norm``, the car's ``speed`` and
  ``steering``): time series.

Nothing is logged from jitted code: the recorder consumes the host-side
:class:`~ovs_jax.simulation.TrialRecord` and
:class:`~ovs_jax.simulation.ReplanEvent` objects.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "TIMELINE",
    "SweepRecorder",
    "recorded_entities",
    "trial_name",
    "write_moving_recording",
]

TIMELINE = "sim_time"
"""The recordings' timeline: seconds since the trial start."""


def trial_name(method: str, t_f: float, seed: int) -> str:
    """Entity-path name of a trial, e.g. ``ovs_tf3.00_s0``."""
    return f"{method}_tf{float(t_f):.2f}_s{int(seed)}"


def _jpeg(bgr: np.ndarray, quality: int = 80):
    import cv2
    import rerun as rr

    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


class SweepRecorder:
    """Writes a Rerun recording of a sweep's trials to ``path`` (``.rrd``).

    Use :meth:`observer` as the ``observer`` of
    :func:`~ovs_jax.simulation.run_rendered_trial` (camera images and matched
    features at every re-plan) and :meth:`log_trial` after each trial (paths,
    plans, poses, time series); :meth:`close` writes the default blueprint (3D
    view, camera views and error plots side by side) and flushes.
    """

    def __init__(self, path, application_id: str = "ovs_jax"):
        import rerun as rr

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rr = rr
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self._static_done = False
        self.trials: list[str] = []
        self._rendered: set[str] = set()
        self._series: list[str] = []  # the vehicle's control series, in first-logged order

    # -- static content -------------------------------------------------------------------

    def log_scene(self, scene, scenario, landmarks, goal_image) -> None:
        """The scene meshes, landmarks, goal pose and goal image (static, once)."""
        if self._static_done:
            return
        rr, rec = self._rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if scene is not None:
            for q, name in enumerate(scene.names):
                o, u, v = scene.origins[q], scene.u[q], scene.v[q]
                verts = np.stack([o, o + u, o + u + v, o + v])
                ru, rv = scene.repeat[q]
                uv = np.array([[0, rv], [ru, rv], [ru, 0], [0, 0]], float)
                tex = scene.mip_levels[min(2, len(scene.mip_levels) - 1)][scene.texture_index[q]]
                rgb = (np.clip(tex[..., ::-1], 0, 1) * 255).astype(np.uint8)
                rec.log(
                    f"world/scene/{name}",
                    rr.Mesh3D(
                        vertex_positions=verts,
                        triangle_indices=[[0, 1, 2], [0, 2, 3]],
                        vertex_texcoords=uv,
                        albedo_texture=rgb,
                    ),
                    static=True,
                )
        rec.log(
            "world/landmarks",
            rr.Points3D(landmarks.points, colors=[255, 200, 0], radii=0.05),
            static=True,
        )
        rec.log(
            "world/goal",
            rr.Points3D([np.asarray(scenario.goal.position)], colors=[0, 200, 0], radii=0.15),
            static=True,
        )
        rec.log("goal_image", _jpeg(np.asarray(goal_image)), static=True)
        rec.log(
            "goal_image/landmarks",
            rr.Points2D(landmarks.goal_pixels, colors=[255, 200, 0], radii=2.0),
            static=True,
        )
        self._static_done = True

    # -- per trial --------------------------------------------------------------------------

    def observer(self, method: str, t_f: float, seed: int):
        """A callback for :func:`run_rendered_trial` logging each re-plan's camera view,
        its inlier features and their goal pixels."""
        rr, rec = self._rr, self.rec
        base = f"world/{trial_name(method, t_f, seed)}/vehicle/camera/image"
        self._rendered.add(trial_name(method, t_f, seed))

        def log(event) -> None:
            rec.set_time(TIMELINE, duration=float(event.time))
            rec.log(base, _jpeg(event.image))
            pose = event.pose
            pix = np.asarray(pose.pixels).reshape(-1, 2)
            gpix = np.asarray(pose.goal_pixels).reshape(-1, 2)
            rec.log(f"{base}/matches", rr.Points2D(pix, colors=[0, 255, 0], radii=2.0))
            rec.log(f"{base}/goal_pixels", rr.Points2D(gpix, colors=[255, 0, 0], radii=2.0))
            rec.log(
                f"{base}/errors",
                rr.LineStrips2D(np.stack([pix, gpix], 1), colors=[255, 255, 0], radii=0.5),
            )

        return log

    def log_trial(self, record, scenario, landmarks, goal_image, scene=None) -> None:
        """Everything of a finished trial except the images (see module doc)."""
        rr, rec = self._rr, self.rec
        self.log_scene(scene, scenario, landmarks, goal_image)
        name = trial_name(record.method, record.t_f, record.seed)
        self.trials.append(name)
        color = [40, 120, 255] if record.method == "ovs" else [255, 110, 30]
        root = f"world/{name}"
        rec.log(
            f"{root}/flown",
            rr.LineStrips3D([record.positions], colors=color, radii=0.03),
            static=True,
        )
        cam = scenario.camera
        r_bc = np.asarray(cam.body_to_camera)
        rec.log(f"{root}/vehicle/camera", rr.Transform3D(mat3x3=r_bc), static=True)
        rec.log(
            f"{root}/vehicle/camera",
            rr.Pinhole(
                image_from_camera=np.asarray(cam.K),
                resolution=[cam.width, cam.height],
                image_plane_distance=0.5,
            ),
            static=True,
        )
        # the flown sample at each re-plan time (positions[j] is at times[j])
        at_replan = np.minimum(
            np.searchsorted(record.times, record.replan_times - 1e-9), record.positions.shape[0] - 1
        )
        for i, t in enumerate(record.replan_times):
            rec.set_time(TIMELINE, duration=float(t))
            rec.log(
                f"{root}/vehicle",
                rr.Transform3D(
                    translation=record.positions[at_replan[i]], mat3x3=record.replan_rotations[i]
                ),
            )
            if i < len(record.plan_positions):
                rec.log(
                    f"{root}/plan",
                    rr.LineStrips3D(
                        [record.plan_positions[i]], colors=[200, 200, 200], radii=0.015
                    ),
                )
            for key, val in (
                ("pixel_error", record.pixel_error[i]),
                ("gt_pixel_error", record.gt_pixel_error[i]),
                ("inliers", record.num_inliers[i]),
                ("matches", record.num_matches[i]),
                ("visible", record.num_visible[i]),
            ):
                if np.isfinite(val):
                    rec.log(f"plots/{key}/{name}", rr.Scalars([float(val)]))
        series = scenario.vehicle.control_series(record.controls)
        stride = 10  # 50 Hz is plenty for a plot
        for j in range(0, record.controls.shape[0], stride):
            rec.set_time(TIMELINE, duration=float(record.times[j]))
            for key, values in series.items():
                rec.log(f"plots/{key}/{name}", rr.Scalars([float(values[j])]))
        self._series += [key for key in series if key not in self._series]
        if record.failed:
            rec.set_time(TIMELINE, duration=float(record.failure_time))
            rec.log(
                f"{root}/failure",
                rr.Points3D([record.positions[-1]], colors=[255, 0, 0], radii=0.2),
            )

    def blueprint(self):
        """The default layout: 3D view | camera views | error and count plots."""
        import rerun.blueprint as rrb

        cams = [
            rrb.Spatial2DView(origin=f"world/{n}/vehicle/camera/image", name=f"camera {n}")
            for n in self.trials
            if n in self._rendered
        ]
        cams.append(rrb.Spatial2DView(origin="goal_image", name="goal image"))
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="3D"),
                rrb.Tabs(*cams, name="camera"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="plots/pixel_error", name="image error (px)"),
                    rrb.TimeSeriesView(origin="plots/gt_pixel_error", name="GT image error (px)"),
                    rrb.Tabs(
                        rrb.TimeSeriesView(origin="plots/inliers", name="RANSAC inliers"),
                        rrb.TimeSeriesView(origin="plots/matches", name="ratio-test matches"),
                        rrb.TimeSeriesView(origin="plots/visible", name="landmarks in view"),
                    ),
                    rrb.Tabs(
                        *(
                            rrb.TimeSeriesView(origin=f"plots/{key}", name=key.replace("_", " "))
                            for key in self._series or ["thrust", "torque_norm"]
                        )
                    ),
                ),
                column_shares=[2, 2, 1.5],
            ),
            collapse_panels=False,
        )

    def close(self) -> None:
        """Send the default blueprint and flush the file."""
        self.rec.send_blueprint(self.blueprint())
        self.rec.flush()
        self.rec.disconnect()


def recorded_entities(path) -> dict[str, list[float]]:
    """Read an ``.rrd`` back with rerun-sdk's reader: entity path → sorted
    ``sim_time`` values [s] logged to it (empty for static entities)."""
    import rerun.chunk as rrc

    out: dict[str, set[float]] = {}
    for chunk in rrc.RrdReader(str(path)).stream():
        times = out.setdefault(chunk.entity_path, set())
        if TIMELINE in chunk.timeline_names:
            col = chunk.to_record_batch().column(TIMELINE).to_pylist()
            times.update(_seconds(v) for v in col if v is not None)
    return {k: sorted(v) for k, v in out.items()}


def _seconds(v) -> float:
    if hasattr(v, "total_seconds"):
        return float(v.total_seconds())
    return float(v) * 1e-9


def write_moving_recording(path, paths: dict, config, dt: float) -> None:
    """A Rerun recording (``.rrd`` at ``path``) of a moving sweep: per speed the
    platform's path (``world/platform_<v>/path``, static) and its box along the
    timeline ``sim_time`` (``world/platform_<v>/box``), and per method seed 0's flown
    path (``world/<method>_<v>/flown``) and position (``.../vehicle``); ``paths``
    maps ``(method, speed)`` to the flown positions ``(K, 3)`` at the control period
    ``dt`` [s] (:func:`~ovs_jax.experiments.figures.moving_paths`); ``config``: the
    sweep's :class:`~ovs_jax.experiments.experiment.SweepConfig`."""
    import rerun as rr

    rec = rr.RecordingStream("ovs_jax_moving")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    colors = {"ovs": [30, 120, 255], "ovs_paper": [120, 60, 220], "pbvs": [255, 140, 0]}
    step = max(int(round(0.1 / dt)), 1)
    for speed in config.speeds:
        scenario = config.moving_scenario(speed)
        length, width, height = scenario.box
        times = np.arange(0.0, scenario.duration + 1e-9, 0.1)
        target = scenario.target_path(times)
        lift = np.array([0.0, 0.0, scenario.floor + height / 2])
        name = f"world/platform_{speed:g}"
        rec.log(f"{name}/path", rr.LineStrips3D([target], colors=[120, 120, 120]), static=True)
        for t, c in zip(times, target, strict=True):
            rec.set_time(TIMELINE, duration=float(t))
            yaw = float(scenario.yaw_rate) * float(t)
            rec.log(
                f"{name}/box",
                rr.Boxes3D(
                    centers=[c + lift],
                    half_sizes=[[length / 2, width / 2, height / 2]],
                    rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)],
                    colors=[200, 200, 200],
                ),
            )
        for (method, v), flown in paths.items():
            if v != speed:
                continue
            entity = f"world/{method}_{speed:g}"
            color = colors.get(method, [0, 160, 0])
            rec.log(f"{entity}/flown", rr.LineStrips3D([flown], colors=color), static=True)
            for k in range(0, flown.shape[0], step):
                rec.set_time(TIMELINE, duration=float(k * dt))
                rec.log(f"{entity}/vehicle", rr.Points3D([flown[k]], colors=color, radii=0.15))
    rec.flush()
    rec.disconnect()
