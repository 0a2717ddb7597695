"""The worked example of docs/vehicles.md runs: a user-defined vehicle (a unicycle) in
under 100 lines, planned with and without the image term."""

import re
from pathlib import Path

import pytest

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


def _unicycle_module(tmp_path, monkeypatch, name="docs_unicycle"):
    """The docs' vehicle block as a module of its own, importable as ``name``."""
    definition = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)[0]
    (tmp_path / f"{name}.py").write_text(definition)
    monkeypatch.syspath_prepend(str(tmp_path))
    return f"{name}:Unicycle"


def test_the_docs_unicycle_runs_through_ovs_sweep_and_ovs_study(tmp_path, monkeypatch):
    """A user's vehicle, from its own module, through the command line: the ideal
    closed loop (OVS and PBVS re-planning at 10 Hz) reaches the goal with both methods,
    and a study runs it too."""
    import json

    from ovs_jax import cli

    spec = _unicycle_module(tmp_path, monkeypatch)
    out = tmp_path / "sweep"
    argv = ["sweep", "--vehicle", spec, "--fidelity", "ideal", "--tf", "6", "4"]
    assert cli.main([*argv, "--out", str(out), "--no-progress"]) == 0
    rows = json.loads((out / "results.json").read_text())["trials"]
    assert {(r["method"], r["t_f"]) for r in rows} == {
        (m, t) for m in ("ovs", "pbvs") for t in (6.0, 4.0)
    }
    for r in rows:
        assert not r["failed"], r
        assert r["final_position_error"] < (0.1 if r["method"] == "ovs" else 0.2), r
        assert r["rms_speed"] > 0 and r["rms_turn_rate"] is not None
    study = tmp_path / "study"
    argv = ["study", "noise", "--vehicle", spec, "--tf", "6", "--seeds", "1", "--levels", "0", "1"]
    assert cli.main([*argv, "--out", str(study), "--no-progress"]) == 0
    trials = json.loads((study / "results.json").read_text())["trials"]
    assert len(trials) == 4 and {t["method"] for t in trials} == {"ovs", "pbvs"}
    assert not any(t["failed"] for t in trials)


def test_a_vehicle_whose_tables_disagree_with_its_maps_is_refused(tmp_path, monkeypatch, capsys):
    """A wrong cost_structure entry is a one-line error naming it, before any solve."""
    from ovs_jax import cli

    spec = _unicycle_module(tmp_path, monkeypatch, "docs_unicycle_bad")
    source = (tmp_path / "docs_unicycle_bad.py").read_text()
    bad = source.replace(
        "dynamic_index=np.array([2, 3, 4, 5])", "dynamic_index=np.array([2, 3, 5])"
    )
    assert bad != source
    (tmp_path / "docs_unicycle_bad.py").write_text(bad)
    argv = ["sweep", "--vehicle", spec, "--fidelity", "ideal", "--tf", "4", "--no-progress"]
    assert cli.main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "Unicycle.cost_structure disagrees with jax.jacfwd" in err and "entry 4" in err


DESIGN = DOC.parent / "design.md"
PACKAGE = DOC.parents[1] / "ovs_jax"


def _layout_block() -> str:
    text = DESIGN.read_text(encoding="utf-8")
    section = text.split("## 8. Layout", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```\n(.*?)```", section, re.S)[0]


def test_the_design_notes_layout_lists_every_module_of_the_package():
    """Each module appears in the layout block, outside the parentheses (which hold
    descriptions), on the lines of its top package (or, for a top-level module, as the
    first word of a line)."""
    block = _layout_block()
    groups, current = {}, None
    for line in block.splitlines():
        if line and not line[0].isspace():
            current = line.split()[0]
            groups[current] = line
        elif current is not None:
            groups[current] += " " + line
    listed = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            continue
        if len(parts) == 1:
            ok = parts[0] in groups
        else:
            names = re.sub(r"\([^()]*\)", "", groups.get(parts[0] + "/", ""))
            words = set(re.findall(r"[A-Za-z_]+", names))
            ok = all(p in words for p in parts[1:])
        if not ok:
            listed.append("/".join(parts))
    assert not listed, f"docs/design.md §8 does not list: {listed}"


def test_the_design_notes_are_short_and_describe_the_design_not_runs():
    text = DESIGN.read_text(encoding="utf-8")
    assert len(text.encode("utf-8")) <= 30_000, len(text.encode("utf-8"))  # bytes
    dated = re.findall(r"20\d\d-\d\d-\d\d|\d\d:\d\d UTC|since the .* run|[Rr]uns of ", text)
    assert not dated, dated


BENCHMARKS = DOC.parents[1] / "benchmarks"


def test_benchmark_figures_are_written_by_their_scripts():
    """docs/benchmarks.md holds no table typed by hand: every table or fenced report
    lies inside a ``<!-- bench:NAME -->`` section, and each section has the script
    that writes it (``benchmarks/NAME.py``, run inside ``report("NAME")``)."""
    text = (DOC.parent / "benchmarks.md").read_text(encoding="utf-8")
    sections = re.findall(r"<!-- bench:(\w+) -->(.*?)<!-- /bench:\1 -->", text, re.S)
    names = [n for n, _ in sections]
    assert len(set(names)) == len(names) >= 10
    outside = re.sub(r"<!-- bench:(\w+) -->.*?<!-- /bench:\1 -->", "", text, flags=re.S)
    assert not re.findall(r"^\|.*\|$", outside, re.M), "a table typed outside a section"
    for name, body in sections:
        script = BENCHMARKS / f"{name}.py"
        assert script.is_file(), name
        assert f'report("{name}")' in script.read_text(), name
        if "```" in body:  # a written section carries its stamp
            assert f"Written by `python benchmarks/{name}.py" in body and "commit" in body
    scripts = {p.stem for p in BENCHMARKS.glob("*.py")} - {"report"}
    assert scripts <= set(names), scripts - set(names)


def test_a_benchmark_report_replaces_its_section_with_a_stamp(tmp_path):
    import sys

    sys.path.insert(0, str(BENCHMARKS))
    try:
        from report import publish
    finally:
        sys.path.remove(str(BENCHMARKS))
    doc = tmp_path / "b.md"
    doc.write_text("a\n<!-- bench:x -->\nold\n<!-- /bench:x -->\nb\n")
    publish("x", "| 1 | 2 |\n", "python benchmarks/x.py --rounds 2", doc)
    text = doc.read_text()
    assert "old" not in text and "| 1 | 2 |" in text and text.startswith("a\n")
    assert "Written by `python benchmarks/x.py --rounds 2` on " in text and "commit" in text
    import pytest

    with pytest.raises(ValueError, match="no section"):
        publish("y", "z", "cmd", doc)


def test_the_readme_stays_short():
    """The README speaks to users in at most 10,000 bytes; details live in docs/."""
    size = len((DOC.parents[1] / "README.md").read_bytes())
    assert size <= 10_000, size


def test_marked_result_tables_are_the_committed_tables(tmp_path):
    """Every ``<!-- table:SET -->`` section of a docs page is ``docs/SET/table.md``
    (``ovs regenerate`` rewrites them), the moving-target page has its three, and a
    section naming a set without a table is refused."""
    from ovs_jax.experiments.committed import page_with_tables

    docs = Path(__file__).resolve().parents[1] / "docs"
    marked = 0
    for page in sorted(docs.glob("*.md")):
        text = page.read_text(encoding="utf-8")
        marked += text.count("<!-- table:")
        assert page_with_tables(text, docs) == text, f"{page.name}: run ovs regenerate"
    assert marked >= 3
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "table.md").write_text("# title\n\n| x |\n|---|\n| 1 |\n")
    page = "intro\n<!-- table:a -->\nstale\n<!-- /table:a -->\nend\n"
    assert page_with_tables(page, tmp_path) == (
        "intro\n<!-- table:a -->\n| x |\n|---|\n| 1 |\n<!-- /table:a -->\nend\n"
    )
    with pytest.raises(ValueError, match="does not exist"):
        page_with_tables("<!-- table:b -->\n<!-- /table:b -->", tmp_path)
