"""Every option of ``ovs sweep``, ``ovs study`` and ``ovs tune --closed-loop``, on every
scenario × fidelity × vehicle, is either applied — and so recorded in the plan's
settings or execution, which ``results.json`` stores — or refused before any trial
with a one-line error naming it. There is no third outcome (an option silently
ignored). Validation only (:func:`ovs_jax.commands.plan`): no trial runs here.
"""

import json
import re
from pathlib import Path

import pytest

from ovs_jax.cli import build_parser
from ovs_jax.commands import plan

ROOT = Path(__file__).resolve().parents[1]
TUNED = str(ROOT / "docs" / "tuning" / "parameters.json")
SCENE = str(ROOT / "ovs_jax" / "scenes" / "default.json")
VEHICLE_DOC = ROOT / "docs" / "vehicles.md"

# A value other than the default for every option (the test fails for an option
# without one, so a new option must be classified here).
VALUES = {
    "--vehicle": None,  # the bases below
    "--fidelity": None,
    "--scenario": None,
    "--tf": ["3.0"],
    "--methods": ["ovs", "ibvs"],
    "--seeds": ["3"],
    "--tuned": [TUNED],
    "--clearance": ["0.5"],
    "--control-bounds": [],
    "--out": ["elsewhere"],
    "--workers": ["3"],
    "--devices": ["all"],
    "--batch-size": ["4"],
    "--no-progress": [],
    "--cores": ["1"],
    "--resume": [],
    "--overwrite": [],
    "--mode": ["track"],
    "--speeds": ["1.5"],
    "--yaw-rate": ["0.2"],
    "--cluster": ["local"],
    "--noise": ["0.5"],
    "--iterations": ["3"],
    "--detector": ["orb"],
    "--max-features": ["500"],
    "--rerun": ["x.rrd"],
    "--scene": [SCENE],
    "--allow-path": ["."],
    "--levels": ["0", "3"],
    "--focal-errors": ["0", "4"],
    "--principal-errors": ["0", "7"],
    "--lr": ["0.1"],
    "--budget": ["6.0"],
    "--steps": ["2"],
    "--thrust-weight": [],
    "--features": ["20"],
    "--control-points": ["12"],
    "--segments": ["32"],
    "--seed": ["3"],
    "--closed-loop": None,
    "--trials": ["32"],
    "--training-seeds": ["101"],
    "--minibatch": ["1"],
    "--tuner-trials": ["search=32"],
    "--frames": ["45"],
    "--held-out-seeds": ["4"],
    "--tuners": ["cma"],
    "--batching": ["map"],
    "--gradient": ["unrolled"],
}
NO_VALUE = {"--help", "--version", "--debug"}


@pytest.fixture(scope="module")
def unicycle(tmp_path_factory):
    """The docs' user-defined vehicle as an importable module."""
    folder = tmp_path_factory.mktemp("vehicle")
    definition = re.findall(r"```python\n(.*?)```", VEHICLE_DOC.read_text(), re.S)[0]
    (folder / "options_unicycle.py").write_text(definition)
    import sys

    sys.path.insert(0, str(folder))
    yield "options_unicycle:Unicycle"
    sys.path.remove(str(folder))


def _bases(unicycle):
    vehicles = {"quadrotor": [], "car": ["--vehicle", "car"], "user": ["--vehicle", unicycle]}
    out = {}
    for fidelity in ("rendered", "ideal"):
        for name, vehicle in vehicles.items():
            out[f"sweep-paper-{fidelity}-{name}"] = ["sweep", "--fidelity", fidelity, *vehicle]
            out[f"study-{fidelity}-{name}"] = ["study", "noise", "--fidelity", fidelity, *vehicle]
        out[f"sweep-moving-{fidelity}"] = ["sweep", "--scenario", "moving", "--fidelity", fidelity]
    out["study-calibration"] = ["study", "calibration"]
    out["tune-closed-loop"] = ["tune", "--closed-loop"]
    return out


def _options_of(command: str) -> list[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    return [
        a.option_strings[0] if a.option_strings else None
        for a in sub._actions
        if not (set(a.option_strings) & NO_VALUE)
    ]


def test_every_option_is_classified():
    for command in ("sweep", "study", "tune"):
        missing = [o for o in _options_of(command) if o is not None and o not in VALUES]
        assert not missing, f"give these {command} options a test value: {missing}"


def _outcome(argv):
    """``("applied", plan)`` or ``("refused", message)``."""
    args = build_parser().parse_args(argv)
    try:
        return "applied", plan(args)
    except (ValueError, TypeError) as exc:
        return "refused", str(exc)


def _recorded(p) -> dict:
    return json.loads(json.dumps({"out": p.out, **p.settings, "execution": p.execution}))


def test_every_option_on_every_scenario_is_applied_and_recorded_or_refused(unicycle):
    outcomes = {}
    for base_name, base in _bases(unicycle).items():
        kind, baseline = _outcome(base)
        assert kind == "applied", (base, baseline)
        command = base[0]
        for option in _options_of(command):
            if option is None or VALUES[option] is None:
                continue
            argv = [*base, option, *VALUES[option]]
            if option == "--tuned":
                argv += ["--fidelity", "ideal"] if "--fidelity" not in base else []
            kind, result = _outcome(argv)
            if kind == "refused":
                line = " ".join(result.split())
                assert "\n" not in result.strip(), (argv, result)
                names = {option, option.lstrip("-").replace("-", "_"), *VALUES[option]}
                assert any(n in line for n in names), (argv, line)
            else:
                assert _recorded(result) != _recorded(baseline), (
                    f"{' '.join(argv)}: {option} is neither refused nor recorded"
                )
            outcomes[(base_name, option)] = kind
    # the combinations of the defects this test guards against
    assert outcomes[("sweep-moving-ideal", "--clearance")] == "refused"
    assert outcomes[("sweep-moving-ideal", "--tf")] == "refused"
    assert outcomes[("sweep-moving-rendered", "--iterations")] == "applied"
    assert outcomes[("sweep-moving-rendered", "--detector")] == "applied"
    assert outcomes[("sweep-paper-ideal-car", "--clearance")] == "refused"
    assert outcomes[("sweep-paper-ideal-user", "--clearance")] == "refused"
    assert outcomes[("study-ideal-car", "--clearance")] == "refused"
    assert outcomes[("sweep-paper-ideal-quadrotor", "--clearance")] == "applied"
    assert outcomes[("sweep-paper-ideal-quadrotor", "--detector")] == "refused"
    assert outcomes[("sweep-paper-rendered-quadrotor", "--devices")] == "refused"
    assert outcomes[("tune-closed-loop", "--budget")] == "refused"


@pytest.mark.parametrize(
    "argv, match",
    [
        (["sweep", "--clearance", "100"], "MinAltitude is violated at the start"),
        (["sweep", "--vehicle", "car", "--clearance", "0.5"], "altitude flat output"),
        (["sweep", "--scenario", "moving", "--clearance", "0.5"], "--clearance"),
        (["sweep", "--scenario", "moving", "--tf", "3"], "--tf"),
        (["sweep", "--fidelity", "ideal", "--tuned", TUNED, "--methods", "ovs", "ibvs"], None),
        (["tune", "--methods", "ovs"], "--methods"),
        (["tune", "--clearance", "0.5"], "--clearance"),
        (["tune", "--closed-loop", "--clearance", "100"], "MinAltitude is violated at the start"),
        # hard constraints bind plans: with IBVS alone they would change nothing
        (["sweep", "--fidelity", "ideal", "--methods", "ibvs", "--clearance", "0.5"], "ibvs flies"),
        (["study", "noise", "--methods", "ibvs", "--clearance", "0.5"], "ibvs flies none"),
        (["tune", "--closed-loop", "--methods", "ibvs", "--clearance", "0.5"], "ibvs flies"),
    ],
)
def test_the_reported_combinations(argv, match):
    kind, result = _outcome(argv)
    if match is None:
        assert kind == "applied" and result.settings["tuned"] == TUNED
    else:
        assert kind == "refused" and match in result, result


def test_pbvs_with_a_hard_field_of_view_is_a_method_of_the_sweep_and_the_studies():
    from ovs_jax.experiments.experiment import FOV_CONSTRAINT, method_options

    kind, p = _outcome(["sweep", "--fidelity", "ideal", "--methods", "pbvs", "pbvs-fov"])
    assert kind == "applied"
    (recorded,) = p.settings["method_constraints"]["pbvs-fov"]
    assert recorded["type"] == "FieldOfView" and recorded["min_features"] == 16
    flown = method_options(p.config.options, "pbvs-fov")
    assert flown.constraints == (*p.config.options.constraints, FOV_CONSTRAINT)
    assert method_options(p.config.options, "pbvs") is p.config.options
    kind, p = _outcome(["study", "noise", "--methods", "ovs", "pbvs-fov"])
    assert kind == "applied" and "method_constraints" in p.settings["sweep"]
    kind, line = _outcome(["sweep", "--scenario", "moving", "--methods", "pbvs-fov"])
    assert kind == "refused" and "pbvs-fov" in line
