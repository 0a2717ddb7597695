"""Monte Carlo studies beyond the paper (an edge module: file I/O, progress, figures).

A study runs the speed sweep (:func:`~ovs_jax.experiments.sweep.run_sweep`) once per
*level* of one error source, for OVS, PBVS and IBVS at the paper's seven speeds:

* ``noise``: pixel noise on the measured features, σ ∈ {0, 0.5, 1, 2, 4} px;
* ``depth``: relative depth noise on the back-projected points, {0, 2, 5, 10} %;
* ``calibration``: the controller's camera wrong against the true one — focal lengths
  by ±{2, 5, 10} % and the principal point by ±{5, 10} px (one at a time, with the
  exact camera as the common zero level);
* ``tradeoff``: OVS's image weight H over three decades (H = 0 is PBVS), for the
  effort–visibility trade-off.

The error model is :mod:`ovs_jax.simulation.sensing` (ideal fidelity) or the noise
applied to the rendered front end (rendered fidelity). Each level is a sweep of its
own under ``levels/<key>/`` (so a study is resumable level by level and trial by
trial); the study's ``results.json`` (``format``, ``settings``, ``seconds``: each
level's wall time in the last run, ``trials``: every trial with its level; derived
from the levels' files and rewritten at the end), ``table.md`` and
figures are written from them at the end: ``success_rate.png`` (success rate against
speed per method, one curve per level), ``image_error.png`` (mean ± std of the
average and maximum ground-truth image error) and, for ``tradeoff``,
``pareto_thrust.png`` and ``pareto_torque.png`` (image error against effort per
speed, the paper's H marked).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

from ..simulation.sensing import SensorErrors
from .figures import (
    format_table,
    pixel_error_definition,
    success_rate,
    write_study_figures,
)
from .folders import claim_result_folder
from .provenance import provenance, provenance_line
from .results import TrialsRaised, write_json_atomic
from .scenarios import default_final_times
from .sweep import SweepConfig, run_sweep, sweep_settings

__all__ = [
    "STUDIES",
    "STUDY_FORMAT",
    "StudyLevel",
    "StudyPlan",
    "plan_study",
    "run_study",
    "run_study_plan",
    "study_levels",
    "study_methods",
]

STUDIES = {
    "noise": "pixel noise on the measured features (σ, px)",
    "depth": "relative depth noise on the back-projected points (%)",
    "calibration": "camera calibration error: focal length (%) or principal point (px)",
    "tradeoff": "OVS's image weight H (effort against visibility)",
}
"""The studies :func:`run_study` knows, with what each varies."""
STUDY_FORMAT = "ovs_jax.study-results/1"
"""The ``"format"`` of a study's ``results.json``."""
DEFAULT_VALUES = {
    "noise": (0.0, 0.5, 1.0, 2.0, 4.0),
    "depth": (0.0, 2.0, 5.0, 10.0),
    "tradeoff": (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1),
}
DEFAULT_FOCAL_ERRORS = (0.0, 2.0, 5.0, 10.0)
"""Calibration study: focal-length errors [%], each applied with both signs."""
DEFAULT_PRINCIPAL_ERRORS = (0.0, 5.0, 10.0)
"""Calibration study: principal-point errors [px], each applied with both signs."""


@dataclasses.dataclass(frozen=True)
class StudyLevel:
    """One level of a study: what its trials change.

    Attributes:
      key: its folder name under ``levels/`` (and its id in ``results.json``).
      label: how tables and figures name it.
      value: the swept number (σ px, %, %, px or H).
      errors: the trials' :class:`~ovs_jax.simulation.SensorErrors`.
      image_weight: OVS's H (None: the vehicle's default).
    """

    key: str
    label: str
    value: float
    errors: SensorErrors
    image_weight: float | None = None


def _number(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{what} must be finite, got {x}")
    return x


def _signed(values, what: str) -> list[float]:
    """Each non-zero value with both signs (sorted by magnitude), after one zero."""
    out = []
    for v in values:
        x = abs(_number(v, what))
        out += [x, -x] if x > 0 else []
    return sorted(set(out), key=lambda x: (abs(x), x < 0))


def study_levels(
    name: str, values=None, *, focal_errors=None, principal_errors=None
) -> list[StudyLevel]:
    """The levels of study ``name`` (module doc), all checked before any trial runs.

    Args:
      name: one of :data:`STUDIES`.
      values: the swept values (None: the study's defaults): σ [px] for ``noise``,
        percent for ``depth``, H for ``tradeoff``; not used by ``calibration``.
      focal_errors: ``calibration``: focal-length errors [%] (each with both signs).
      principal_errors: ``calibration``: principal-point errors [px] (both signs).

    Raises:
      ValueError: an unknown study; a negative, NaN or infinite noise level or
        weight; a focal error that makes the believed focal length ≤ 0.
    """
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; the studies are {sorted(STUDIES)}")
    if name == "calibration":
        if values is not None:
            raise ValueError(
                "levels (--levels): the calibration study takes --focal-errors and "
                "--principal-errors"
            )
        focal = _signed(DEFAULT_FOCAL_ERRORS if focal_errors is None else focal_errors, "focal")
        principal = _signed(
            DEFAULT_PRINCIPAL_ERRORS if principal_errors is None else principal_errors,
            "principal-point error",
        )
        levels = [StudyLevel("exact", "exact camera", 0.0, SensorErrors())]
        for f in focal:
            if f <= -100.0:
                raise ValueError(
                    f"a focal-length error of {f:g} % makes the believed focal length "
                    "<= 0: the camera would be invalid"
                )
            levels.append(
                StudyLevel(f"focal_{f:+g}", f"f {f:+g} %", f, SensorErrors(focal_error=f / 100))
            )
        for c in principal:
            levels.append(
                StudyLevel(f"principal_{c:+g}", f"c {c:+g} px", c, SensorErrors(principal_error=c))
            )
        return levels
    if focal_errors is not None or principal_errors is not None:
        raise ValueError("--focal-errors and --principal-errors belong to the calibration study")
    raw = DEFAULT_VALUES[name] if values is None else values
    if len(raw) == 0:
        raise ValueError(f"the {name} study needs at least one level")
    levels = []
    for v in raw:
        x = _number(v, f"a {name} level")
        if x < 0:
            raise ValueError(f"a {name} level must be >= 0, got {x:g}")
        if name == "noise":
            levels.append(
                StudyLevel(f"sigma_{x:g}", f"σ = {x:g} px", x, SensorErrors(pixel_noise=x))
            )
        elif name == "depth":
            levels.append(
                StudyLevel(f"depth_{x:g}", f"σ_Z = {x:g} %", x, SensorErrors(depth_noise=x / 100))
            )
        else:
            levels.append(StudyLevel(f"H_{x:g}", f"H = {x:g}", x, SensorErrors(), image_weight=x))
    keys = [lv.key for lv in levels]
    if len(set(keys)) != len(keys):
        raise ValueError(f"the {name} levels repeat a value: {list(raw)}")
    return levels


def study_methods(name: str, methods=None, vehicle: str = "quadrotor") -> tuple[str, ...]:
    """The methods study ``name`` flies: ``methods`` checked, or by default OVS, PBVS
    and IBVS (IBVS for the quadrotor only; ``tradeoff``: OVS only, its H = 0 level
    being PBVS)."""
    if methods is None:
        if name == "tradeoff":
            return ("ovs",)
        return ("ovs", "pbvs", "ibvs") if vehicle == "quadrotor" else ("ovs", "pbvs")
    methods = tuple(methods)
    if name == "tradeoff" and methods != ("ovs",):
        raise ValueError("the tradeoff study flies OVS only (its H = 0 level is PBVS)")
    return methods


def run_study(
    name: str,
    out_dir,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    **study,
) -> list[dict]:
    """Run study ``name`` into ``out_dir`` (module doc): :func:`plan_study` with
    ``study`` (the arguments below but the folder's and the progress bar's), then
    :func:`run_study_plan`.

    Args:
      name: ``"noise"``, ``"depth"``, ``"calibration"`` or ``"tradeoff"``.
      out_dir: output folder (``results.json``, ``table.md``, figures, ``levels/``).
      seeds: seeds per cell (the issue of a Monte Carlo: ≥ 32 for the documented runs).
      final_times: t_f [s] (default the vehicle's: the paper's seven for the quadrotor).
      fidelity: ``"ideal"`` (default) or ``"rendered"`` (for spot checks).
      methods: subset of ``("ovs", "pbvs", "ibvs")`` (default all three for the
        quadrotor, OVS and PBVS for other vehicles; ``tradeoff``: OVS only).
      vehicle: ``"quadrotor"``, ``"car"`` or ``"package.module:ClassName"``
        (:class:`~ovs_jax.experiments.sweep.SweepConfig`).
      values: the swept values of ``noise``, ``depth`` or ``tradeoff``
        (:func:`study_levels`; None: the defaults).
      focal_errors: ``calibration``'s focal-length errors [%] (None: the defaults).
      principal_errors: ``calibration``'s principal-point errors [px] (None: the defaults).
      resume: continue an interrupted study (each level's sweep resumes).
      overwrite: run it again from scratch.
      progress: a progress bar per level on stderr.
      **sweep_options: further :class:`~ovs_jax.experiments.sweep.SweepConfig` fields
        (``options``, ``batch_size``, ``workers``, ``devices``, ``num_landmarks``, ...).

    Returns:
      The study's trial dicts (each with its ``level``, ``level_value`` and the
      sweep's fields).

    The output folder is claimed before any trial
    (:func:`~ovs_jax.experiments.folders.claim_result_folder`): a folder that holds a
    result set is written into only with ``overwrite`` or, with ``resume``, when it
    holds this same study (name, levels, seeds, speeds, methods, loop settings).
    ``results.json`` says ``"complete": false`` until the last level has run.

    Raises:
      ValueError: bad levels or options (before any trial runs); the folder holds a
        result set without ``resume`` or ``overwrite``, or ``resume`` of another
        experiment (the differing settings named).
      TrialsRaised: some trials raised (after every level ran; the others are kept
        and written).
    """
    plan = plan_study(name, **study)
    return run_study_plan(plan, out_dir, resume=resume, overwrite=overwrite, progress=progress)


@dataclasses.dataclass(frozen=True)
class StudyPlan:
    """A validated study (:func:`plan_study`): its ``name``, ``levels``
    (:class:`StudyLevel`), ``methods``, one :class:`~ovs_jax.experiments.SweepConfig`
    per level (``configs``) and the ``settings`` its ``results.json`` records."""

    name: str
    levels: tuple
    methods: tuple
    configs: tuple
    settings: dict


def plan_study(
    name: str,
    *,
    seeds: int = 32,
    final_times=None,
    fidelity: str = "ideal",
    methods=None,
    vehicle: str = "quadrotor",
    values=None,
    focal_errors=None,
    principal_errors=None,
    **sweep_options,
) -> StudyPlan:
    """Validate study ``name`` (the arguments of :func:`run_study`) and build its
    :class:`StudyPlan`, running nothing: every level's sweep configuration is built
    (and so checked) here.

    Raises:
      ValueError: bad levels, methods or sweep options (named).
    """
    levels = study_levels(
        name, values, focal_errors=focal_errors, principal_errors=principal_errors
    )
    methods = study_methods(name, methods, vehicle)
    final_times = default_final_times(vehicle) if final_times is None else final_times
    configs = [
        SweepConfig(
            vehicle=vehicle,
            fidelity=fidelity,
            final_times=tuple(final_times),
            methods=methods,
            seeds=seeds,
            errors=lv.errors,
            image_weight=lv.image_weight,
            **sweep_options,
        )
        for lv in levels
    ]
    settings = {
        "study": name,
        "vehicle": vehicle,
        "fidelity": fidelity,
        "seeds": int(seeds),
        "final_times": [float(t) for t in final_times],
        "methods": list(methods),
        "levels": [
            {"key": lv.key, "label": lv.label, "value": lv.value, **lv.errors.as_dict()}
            for lv in levels
        ],
        "sweep": sweep_settings(configs[0]) | {"errors": None, "image_weight": None},
    }
    return StudyPlan(name, tuple(levels), tuple(methods), tuple(configs), settings)


def run_study_plan(
    study: StudyPlan,
    out_dir,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    execution: dict | None = None,
) -> list[dict]:
    """Run a :class:`StudyPlan` into ``out_dir`` (:func:`run_study`; ``execution`` is
    recorded in ``results.json``)."""
    name, levels, methods, configs = study.name, study.levels, study.methods, study.configs
    settings = study.settings
    claim = claim_result_folder(out_dir, "study", settings, resume=resume, overwrite=overwrite)
    out = claim.out

    def document(rows, errors, seconds, complete):
        return {
            "format": STUDY_FORMAT,
            "kind": "study",
            "complete": complete,
            "settings": settings,
            "provenance": provenance(),
            "seconds": seconds,  # wall time of each level in this run (the first compiles)
            **({} if execution is None else {"execution": execution}),
            "trials": rows,
            "errors": errors,
        }

    if not claim.resumed:  # marked incomplete until the last level has run
        write_json_atomic(out / "results.json", document([], [], {}, False))
    rows, errors, seconds = [], [], {}
    for i, (lv, config) in enumerate(zip(levels, configs, strict=True)):
        started = time.perf_counter()
        if progress:
            sys.stderr.write(f"{name} study, level {i + 1}/{len(levels)}: {lv.label}\n")
        level_dir = out / "levels" / lv.key
        again = resume and (level_dir / "results.json").exists()
        try:
            level_rows = run_sweep(
                config, level_dir, resume=again, progress=progress, execution=execution
            )
        except TrialsRaised as exc:
            level_rows = exc.rows
            errors += [{**e, "level": lv.key} for e in exc.errors]
        seconds[lv.key] = round(time.perf_counter() - started, 1)
        for row in level_rows:
            rows.append(
                {
                    **row,
                    "level": lv.key,
                    "level_label": lv.label,
                    "level_value": lv.value,
                    **lv.errors.as_dict(),
                    "image_weight": lv.image_weight,
                }
            )
    write_json_atomic(out / "results.json", document(rows, errors, seconds, True))
    if rows:  # a study whose trials all raised writes no table and no figures
        (out / "table.md").write_text(format_study_table(name, rows, levels, methods, configs[0]))
        write_study_figures(out, name, rows, levels, methods)
    if errors:
        raise TrialsRaised(rows, errors, out / "results.json")
    return rows


def format_study_table(name, rows, levels, methods, config) -> str:
    """``table.md`` of a study: success rates (level × speed, per method), then each
    level's sweep table (mean ± std over the seeds that did not fail)."""
    tfs = sorted({r["t_f"] for r in rows}, reverse=True)
    lines = [
        f"# {name} study: {STUDIES[name]}",
        "",
        f"{config.fidelity} fidelity, {config.seeds} seed(s) per cell, methods "
        + ", ".join(m.upper() for m in methods)
        + f". Pixel error: {pixel_error_definition(config.fidelity)}; GT pixel error: "
        "goal-image landmarks projected into the true camera; failure: fewer than "
        f"{config.options.min_features} "
        + ("RANSAC inliers" if config.fidelity == "rendered" else "landmarks in view")
        + ", or a ground hit.",
        "",
        provenance_line(),
        "",
    ]
    for m in methods:
        lines.append(f"## Success rate, {m.upper()}")
        lines.append("")
        head = ["level"] + [
            f"{t:g} s ({next(r['s_nom'] for r in rows if r['t_f'] == t):.2f} m/s)" for t in tfs
        ]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for lv in levels:
            cells = [lv.label]
            for t in tfs:
                sel = [
                    r for r in rows if r["level"] == lv.key and r["method"] == m and r["t_f"] == t
                ]
                cells.append(f"{100 * success_rate(sel):.0f} %" if sel else "–")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    for lv in levels:
        sel = [r for r in rows if r["level"] == lv.key]
        lines += [f"## {lv.label}", "", format_table(sel, "mpc")]
    return "\n".join(lines)
