"""Plan once, then track: the paper's §IV experiment in simulation.

The trajectory is optimized once at the start (goal pose from the start image,
OVS or PBVS) and then tracked at 500 Hz, with the same force noise as the MPC
study, by the vehicle's tracking controller (``vehicle.tracking_control``; for the
quadrotor a velocity controller with position feedback around the plan and a
geometric attitude controller, :mod:`ovs_jax.vehicles.quadrotor.tracking`). It is a
controller of the one closed loop (:class:`~ovs_jax.simulation.controllers.TrackController`
in :mod:`.loop`): the image error is evaluated at every frame (10 Hz) along the flown
path (rendered: features + RANSAC as in the MPC study; ideal: landmark projections);
losing the features does not stop the vehicle here (nothing is re-planned), only the
loop's ground rule does (checked at every frame).
"""

from __future__ import annotations

from ..perception.landmarks import Landmarks
from ..validation import check_positive
from ..world.render import Renderer
from .ideal import records_from_ideal, run_ideal_trials
from .rendered import run_rendered_trial
from .types import MPCOptions, Scenario, TrialRecord

__all__ = ["run_tracking_trial"]


def run_tracking_trial(
    scenario: Scenario,
    renderer: Renderer,
    goal_features,
    landmarks: Landmarks,
    t_f: float,
    weights,
    seed: int,
    *,
    fidelity: str = "rendered",
    method: str = "ovs",
    options: MPCOptions | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
) -> TrialRecord:
    """One plan-once-and-track trial (paper §IV): see the module doc. Rendered: the
    plan uses every RANSAC inlier of the first frame; ideal: every landmark in view.

    Returns:
      :class:`~ovs_jax.simulation.TrialRecord` (``plan_positions`` holds the one plan).
    """
    options = MPCOptions.for_fidelity(fidelity) if options is None else options
    check_positive(t_f, "t_f")
    if fidelity == "rendered":
        return run_rendered_trial(
            scenario,
            renderer,
            goal_features,
            landmarks,
            t_f,
            weights,
            seed,
            method=method,
            options=options,
            detector=detector,
            max_features=max_features,
            controller="track",
        )
    if fidelity != "ideal":
        raise ValueError(f"fidelity must be 'rendered' or 'ideal', got {fidelity!r}")
    trace = run_ideal_trials(
        scenario, landmarks, [t_f], [weights], [seed], controller="track", options=options
    )
    return records_from_ideal(
        trace, [method], [t_f], [seed], scenario, options, controller="track"
    )[0]
