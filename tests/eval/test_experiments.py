"""Experiment specs: parsing, their errors, the shipped specs, and one run through the CLI."""

import json
from pathlib import Path

import pytest

from unveiler.cli import main
from unveiler.eval.experiments import ExperimentError, load_experiment

BASELINES = Path(__file__).resolve().parents[2] / "baselines"

SPEC = """
[experiment]
name = "tiny"
table = "{table}"
episodes = 1
max_steps = 2
conditions = ["2-6-partial"]
out = "{out}"

[[methods]]
name = "Heur"
policy = "heuristic+analytic"

[[methods]]
name = "No SRE"
policy = "target+analytic"
note = "the target at every step"
"""


def write(tmp_path, text, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("spec", sorted(BASELINES.glob("*.toml")), ids=lambda p: p.name)
def test_the_shipped_specs_load(spec):
    experiment = load_experiment(spec)
    assert experiment.methods and experiment.episodes >= 1 and str(experiment.out).startswith(("reports/baselines/", "reports/execution-aware/"))


@pytest.mark.parametrize("spec", ["main_results.toml", "ablations.toml", "efficiency.toml"])
def test_the_paper_table_specs_run_the_papers_protocol_with_cap_15_beside_it(spec):
    experiment = load_experiment(BASELINES / spec)
    assert experiment.max_steps == 6 and experiment.extra_caps == (15,) and experiment.tier == "compact"


def test_a_spec_defaults_to_the_papers_protocol(tmp_path):
    experiment = load_experiment(write(tmp_path, "[experiment]\nname='x'\ntable='main'\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n"))
    assert experiment.max_steps == 6 and experiment.extra_caps == () and experiment.tier == "compact" and experiment.reference is None


def test_the_main_table_has_every_method_the_paper_compares():
    names = [m.name for m in load_experiment(BASELINES / "main_results.toml").methods]
    assert names == ["Heur", "Proximity", "CLIP (tiny random)", "VLM (stub)", "PPG", "SRE IL", "SRE IL + PPO"]
    ablations = [m.name for m in load_experiment(BASELINES / "ablations.toml").methods]
    assert {"No SRE", "Multi-obstacle SRE", "Binary-mask SRE", "SRE w/o RL fine-tuning"} <= set(ablations)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[experiment]\nname='x'\ntable='main'\n", "missing key 'methods'"),
        ("[experiment]\nname='x'\ntable='pie'\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "table must be one of"),
        ("[experiment]\nname='x'\ntable='main'\n[[methods]]\nname='a'\npolicy='heuristic'\n", "selector\\+executor"),
        ("[experiment]\nname='x'\ntable='main'\nepisodes=0\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "episodes and max_steps"),
        ("[experiment]\nname='x'\ntable='main'\nconditions=['dense']\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "named like"),
        (
            "[experiment]\nname='x'\ntable='main'\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n[[methods]]\nname='a'\npolicy='proximity+analytic'\n",
            "distinct",
        ),
        ("[experiment]\nname='x'\ntable='main'\n[[method]]\n", "unknown section"),
        ("[experiment]\nname='x'\ntable='main'\nextra_caps=[0]\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "extra_caps must be"),
        ("[experiment]\nname='x'\ntable='main'\nextra_caps=[6]\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "other than max_steps \\(6\\)"),
        ("[experiment]\nname='x'\ntable='main'\nextra_caps=15\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "'extra_caps' must be list"),
        ("[experiment]\nname='x'\ntable='main'\ntier='giant'\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "tier must be one of"),
        ("[experiment]\nname='x'\ntable='main'\nreference='b'\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "reference 'b' is not the name"),
        ("[experiment]\nname='x'\ntable='main'\nextra_cap=[15]\n[[methods]]\nname='a'\npolicy='heuristic+analytic'\n", "unknown key\\(s\\) \\['extra_cap'\\]"),
        ("[experiment\n", "not valid TOML"),
    ],
)
def test_bad_specs_name_the_problem(tmp_path, text, message):
    with pytest.raises(ExperimentError, match=message):
        load_experiment(write(tmp_path, text))


def test_a_missing_requirement_says_how_to_make_it(tmp_path):
    spec = write(
        tmp_path,
        SPEC.format(table="main", out=tmp_path / "out")
        + f'\n[[requires]]\npath = "{tmp_path}/nothing"\ncommand = "unveiler tiny-clip --out {tmp_path}/nothing"\n',
    )
    with pytest.raises(SystemExit, match="is missing; make it with `unveiler tiny-clip"):
        main(["experiment", str(spec)])


@pytest.mark.sim
def test_an_experiment_runs_and_writes_its_table(tmp_path, capsys):
    out = tmp_path / "out"
    spec = write(tmp_path, SPEC.format(table="ablation", out=out))
    assert main(["experiment", str(spec)]) == 0
    table = (out / "table.md").read_text()
    assert "| Heur | 2-6 |" in table and "| No SRE | 2-6 |" in table
    assert "**No SRE**: `target+analytic`. the target at every step" in table
    results = json.loads((out / "results.json").read_text())
    assert results["policies"] == ["heuristic+analytic", "target+analytic"] and results["episodes_per_condition"] == 1
