"""The worked example of docs/vehicles.md runs: a user-defined vehicle (a unicycle) in
under 100 lines, planned with and without the image term."""

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "vehicles.md"


def test_the_unicycle_of_the_docs_is_under_100_lines_and_plans():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 2
    definition, usage = blocks
    assert len(definition.splitlines()) < 100
    namespace = {}
    exec(compile(definition, f"{DOC}:vehicle", "exec"), namespace)  # noqa: S102
    exec(compile(usage, f"{DOC}:usage", "exec"), namespace)  # noqa: S102
    # The usage block asserts convergence, the goal reached and OVS's lower image error.
    assert namespace["ovs_error"].shape == (2,)
