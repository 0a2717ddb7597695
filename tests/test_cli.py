import importlib.metadata

import cv2
import numpy as np
import pytest

from ovs_jax.cli import main


def test_ovs_render_writes_view_and_depth(tmp_path):
    out = tmp_path / "view.png"
    assert main(["render", "--position", "8", "2", "2", "--yaw", "0", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (480, 640, 3) and img.std() > 10
    assert (tmp_path / "view_depth.png").is_file()
    depth = np.load(tmp_path / "view_depth.npy")
    assert depth.shape == (480, 640) and np.isfinite(depth).mean() > 0.9


def test_ovs_demo_prints_both_plans(capsys):
    assert main(["demo", "--rows", "3"]) == 0
    out = capsys.readouterr().out
    assert "OVS: CONVERGED" in out and "PBVS: CONVERGED" in out
    assert main(["demo", "--tf", "-1"]) == 2


def test_ovs_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ovs {importlib.metadata.version('ovs_jax')}"
