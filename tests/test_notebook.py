"""notebooks/tour.ipynb executes top to bottom (issue 7): goal pose → trajectory →
closed loop → plots, on the default scene."""

import time
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "tour.ipynb"


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_tour_notebook_executes(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    t0 = time.time()
    client.execute()
    elapsed = time.time() - t0
    text = "\n".join(
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )
    assert "OK" in text and "inliers" in text  # goal pose found
    assert "reached the goal" in text
    assert (
        sum(o.get("output_type") == "display_data" for c in nb.cells for o in c.get("outputs", []))
        >= 3
    )
    print(f"tour.ipynb executed in {elapsed:.0f} s")
