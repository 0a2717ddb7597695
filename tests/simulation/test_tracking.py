"""Plan once, then track (ovs_jax.simulation.tracking), through `ovs sweep --mode track`."""

import json

from ovs_jax.cli import main


def test_tracking_mode_reaches_the_goal(tmp_path):
    """`--mode track` (plan once, velocity controller with position feedback)."""
    assert (
        main(
            [
                "sweep",
                "--mode",
                "track",
                "--fidelity",
                "ideal",
                "--tf",
                "4.0",
                "--methods",
                "ovs",
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )
        == 0
    )
    (row,) = json.loads((tmp_path / "results.json").read_text())["trials"]
    assert row["mode"] == "track" and not row["failed"]
    assert row["final_position_error"] < 0.3
    assert row["avg_gt_pixel_error"] < 150.0
