"""Sweep results on disk (ovs_jax.experiments.results): damaged files are refused with
the file named, and files are replaced whole."""

import json

import numpy as np
import pytest

from ovs_jax.experiments.results import (
    RESULT_FIELDS,
    load_results,
    results_document,
    save_track,
)


def _row(**changes):
    row = {field: 0.0 for field in RESULT_FIELDS}
    row.update(method="ovs", t_f=3.0, seed=0, fidelity="ideal", failed=False, failure_time=None)
    row.update(mode="mpc")
    row.update(changes)
    return row


@pytest.mark.parametrize(
    "content, match",
    [
        ('{"trials": [', "not a readable results file"),
        ("[]", "not a results file"),
        ('{"trials": {}}', "not a results file"),
        (json.dumps({"trials": []}), "not a results file of this version"),
        (json.dumps(results_document([{"method": "ovs"}])), "trial 0 is incomplete"),
        (json.dumps(results_document([_row(seed="zero")])), "trial 0 has a field of the wrong"),
        (json.dumps(results_document([_row(), _row()])), "trial 1 repeats"),
        (json.dumps(results_document([_row(), 5])), "trial 1 is incomplete"),
        (
            json.dumps({**results_document([_row()]), "checksum": "sha256:0"}),
            "changed since the sweep wrote it",
        ),
    ],
)
def test_damaged_results_are_refused_with_the_file_named(tmp_path, content, match):
    path = tmp_path / "results.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        load_results(path)
    assert str(path) in str(err.value)
    assert path.read_text() == content


def test_complete_results_load(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results_document([_row(), _row(seed=1)])))
    assert sorted(key[2] for key in load_results(path)) == [0, 1]


class _Record:
    replan_times = pixel_error = gt_pixel_error = times = np.zeros(3)
    num_inliers = num_visible = np.zeros(3, int)
    positions = np.zeros((3, 3))
    replan_status = replan_ok = None


def test_track_files_are_written_whole(tmp_path):
    path = tmp_path / "track.npz"
    save_track(path, _Record())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.npz"]
    with np.load(path) as data:
        assert data["positions"].shape == (3, 3)
        assert "replan_status" not in data.files  # a record without statuses
    rec = _Record()
    rec.replan_status, rec.replan_ok = np.array([0, 5]), np.array([True, False])
    save_track(path, rec)
    with np.load(path) as data:
        np.testing.assert_array_equal(data["replan_status"], [0, 5])
        np.testing.assert_array_equal(data["replan_ok"], [True, False])
