"""The moving-target sweep's files: the committed tables are those of their
results, and the Rerun recording holds the platform's and the vehicles' paths."""

import json
from pathlib import Path

import numpy as np
import pytest

from ovs_jax.experiments.experiment import SweepConfig
from ovs_jax.experiments.figures import moving_table
from ovs_jax.experiments.recording import recorded_entities, write_moving_recording
from ovs_jax.experiments.scenarios import MOVING_METHODS, moving_loop_options

DOCS = Path(__file__).resolve().parents[2] / "docs"


@pytest.mark.parametrize(
    ("folder", "yaw_rate", "fidelity", "seeds"),
    [
        ("sweep_moving", 0.0, "ideal", 32),
        ("sweep_moving_curve", 0.2, "ideal", 32),
        ("sweep_moving_rendered", 0.0, "rendered", 8),
    ],
)
def test_committed_tables_are_their_results(folder, yaw_rate, fidelity, seeds):
    """Each committed moving-sweep table is :func:`moving_table` of its results.json
    (every row and the fidelity; the provenance aside), and the results hold every
    seed per method and speed."""
    body = json.loads((DOCS / folder / "results.json").read_text())
    rows = body["trials"]
    config = SweepConfig(
        scenario="moving",
        methods=("ovs", "pbvs", "ibvs"),
        yaw_rate=yaw_rate,
        seeds=seeds,
        fidelity=fidelity,
    )
    want = [line for line in moving_table(rows, config).splitlines() if line.startswith("|")]
    got = [
        line
        for line in (DOCS / folder / "table.md").read_text().splitlines()
        if line.startswith("|")
    ]
    assert got == want
    note = (DOCS / folder / "table.md").read_text()
    assert f"{fidelity.capitalize()} fidelity" in note
    for method in MOVING_METHODS:
        for speed in config.speeds:
            cell = [r for r in rows if r["method"] == method and r["speed"] == speed]
            assert sorted(r["seed"] for r in cell) == list(range(seeds))


def test_recording_holds_the_paths(tmp_path):
    config = SweepConfig(
        scenario="moving",
        speeds=(1.0,),
        options=moving_loop_options(margin=0.5),
    )
    n = int(4.5 / 0.002) + 1
    line = np.stack([np.linspace(-7.6, 1.0, n), np.zeros(n), np.full(n, 1.3)], -1)
    paths = {("ovs", 1.0): line, ("pbvs", 1.0): line + 0.1}
    out = tmp_path / "moving.rrd"
    write_moving_recording(out, paths, config, 0.002)
    entities = recorded_entities(out)
    for name in ("/world/platform_1/path", "/world/ovs_1/flown", "/world/pbvs_1/flown"):
        assert name in entities and entities[name] == []  # static
    box = entities["/world/platform_1/box"]
    assert box[0] == 0.0 and box[-1] == pytest.approx(4.5)
    assert entities["/world/ovs_1/vehicle"][-1] == pytest.approx(4.5)
