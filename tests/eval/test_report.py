"""The report's pieces: the one number formatter and table helper, the efficiency inputs, the
figures and overlays drawn from what they are handed, and a report written without a model or
a simulator."""

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.eval.test_protocol import episode, step
from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.types import Outcome
from unveiler.eval.cases import shipped_cases
from unveiler.eval.conditions import Condition
from unveiler.eval.efficiency import ParameterCount, count_parameters, efficiency_rows
from unveiler.eval.figures import DecisionSample, overlay_name, write_overlays
from unveiler.eval.protocol import EvalPlan, analyse
from unveiler.eval.report import efficiency_table, main_table, write_report
from unveiler.eval.tables import count, fmt, interval, markdown_table, outcome_counts, pct, pct_interval
from unveiler.synthetic import observe, random_scene


def test_fmt_writes_missing_values_as_a_dash_and_never_minus_zero():
    assert fmt(None) == "-" and fmt(float("nan"), 3) == "-"
    assert fmt(2.25, 2) == "2.25" and fmt(1 / 3) == "0.3" and fmt(7) == "7.0"
    assert fmt(-0.0004, 3) == "0.000" and fmt(-0.0006, 3) == "-0.001"
    assert pct(0.5) == "50.0" and pct(0.96667) == "96.7" and pct(None) == "-"
    assert pct_interval((0.1, 0.25)) == "10.0-25.0" and interval((-0.116, 0.061), 3, sep=" to ") == "-0.116 to 0.061"
    assert count(2050962) == "2,050,962" and count(None) == "-"
    assert outcome_counts({"grasp_missed": 3, "target_retrieved": 30, "other": 1}) == "miss 3, ret 30, other 1"


def test_markdown_table_lays_out_rows_and_checks_their_width():
    table = markdown_table(["a", "b"], [[1, "x"], ["2", fmt(0.5, 2)]])
    assert table == "| a | b |\n|---|---|\n| 1 | x |\n| 2 | 0.50 |\n"
    assert markdown_table(["n", "name"], [], align=["right", "left"]) == "| n | name |\n|---:|:---|\n"
    with pytest.raises(ValueError, match="row 0 has 1 cells for 2 columns"):
        markdown_table(["a", "b"], [["only"]])
    with pytest.raises(ValueError, match="unknown alignment"):
        markdown_table(["a"], [], align=["middle"])


def _result():
    policy = PolicySpec.parse("heuristic+analytic")
    plan = EvalPlan((policy,), (Condition.parse("2-6-partial"),), 2, 15, shipped_cases(), decomposition=False)
    records = [
        episode(
            [step(0, 1, Outcome.OBSTACLE_REMOVED, grasped=1), step(1, 0, Outcome.TARGET_RETRIEVED, acceptable=(0,), grasped=0)], policy.label, "2-6-partial"
        )
    ] * 2
    return analyse(plan, records)


def test_efficiency_rows_take_the_counts_they_are_given():
    result = _result()
    counted = efficiency_rows(result, {"heuristic+analytic": ParameterCount(0, 1_500_000)})
    assert counted == [
        {
            "policy": "heuristic+analytic",
            "selector_parameters": 0,
            "executor_parameters": 1_500_000,
            "median_decision_ms": pytest.approx(30.0),
            "steps_timed": 4,
            "privileged": False,
        }
    ]
    assert "| heuristic+analytic | 1.50 | 0 | 1,500,000 | 30.0 | 4 |" in efficiency_table(counted)
    uncounted = efficiency_rows(result, None)
    assert uncounted[0]["selector_parameters"] is None and "| heuristic+analytic | - | - | - | 30.0 | 4 |" in efficiency_table(uncounted)


def test_count_parameters_builds_the_deployable_components_only():
    counts = count_parameters([PolicySpec.parse("heuristic+analytic"), PolicySpec.parse("oracle+analytic"), PolicySpec.parse("sre+analytic")])
    assert counts["heuristic+analytic"] == ParameterCount(0, 0, False)
    assert counts["oracle+analytic"] == ParameterCount(0, 0, True)  # not built: the oracle needs a simulator
    assert counts["sre+analytic"].selector > 100_000 and counts["sre+analytic"].executor == 0


def _samples(n=2):
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    samples = []
    for seed in range(n):
        obs = observe(*random_scene(np.random.default_rng(seed), 5))
        samples.append(
            DecisionSample(overlay_name(PolicySpec.parse("heuristic+fcn[weights=runs/a/b.safetensors]"), "2-6-partial", f"case-{seed}"), obs, policy.act(obs))
        )
    return samples


def test_overlays_are_drawn_from_the_decisions_handed_in(tmp_path):
    samples = _samples()
    # A label with "/" is a slug and a hash of the label (issue 17, finding 2).
    assert samples[0].name == f"{PolicySpec.parse('heuristic+fcn[weights=runs/a/b.safetensors]').path_name}--2-6-partial--case-0"
    assert samples[0].name.startswith("heuristic+fcn[weights=runs_a_b.safetensors]-")
    paths = write_overlays(samples, tmp_path / "overlays")
    assert [p.name for p in paths] == [f"{s.name}.png" for s in samples]
    image = cv2.imread(str(paths[0]))
    assert image.shape == (6 * samples[0].observation.heightmap.shape[0], 6 * samples[0].observation.heightmap.shape[1], 3)
    assert not list((tmp_path / "overlays").glob(".*.tmp"))


def test_write_report_lists_the_overlays_it_is_handed_and_refuses_a_flag(tmp_path):
    result = _result()
    scenes = {"2-6-partial": {"cases": 2, "acceptance_rate": 0.5, "mean_objects": 4.0, "mean_visible_fraction": 0.75}}
    report = write_report(
        result, tmp_path, "unveiler eval --test", "hand-built records", _samples(1), parameters=count_parameters(result.plan.policies), scenes=scenes
    ).read_text()
    assert (
        "Selection probabilities" in report
        and f"](overlays/{PolicySpec.parse('heuristic+fcn[weights=runs/a/b.safetensors]').path_name}--2-6-partial--case-0.png)" in report
    )
    assert "| 2-6-partial | 2 | 0.50 | 4.0 | 0.75 |" in report and main_table(result) in report
    assert json.loads((tmp_path / "results.json").read_text())["scenes"] == scenes
    with pytest.raises(TypeError, match="first_decisions"):
        write_report(result, tmp_path, "unveiler eval --test", "hand-built records", True)


def test_a_report_is_written_without_torch_or_the_simulator(tmp_path):
    code = f"""
import sys
from tests.eval.test_report import _result
from unveiler.eval.efficiency import ParameterCount
from unveiler.eval.report import write_report
scenes = {{"2-6-partial": {{"cases": 2, "acceptance_rate": 0.5, "mean_objects": 4.0, "mean_visible_fraction": 0.75}}}}
write_report(_result(), {str(tmp_path)!r}, "unveiler eval --test", "hand-built records", parameters={{"heuristic+analytic": ParameterCount(0, 0)}}, scenes=scenes)
print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'torch')))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]" and (tmp_path / "report.md").exists() and (tmp_path / "figures" / "completion_vs_density.png").exists()


@pytest.mark.sim
def test_first_decisions_replay_the_first_case_of_each_condition():
    from unveiler.eval.replay import first_decisions

    policies = (PolicySpec.parse("heuristic+analytic"), PolicySpec.parse("oracle+analytic"))
    plan = EvalPlan(policies, (Condition.parse("2-6-full"), Condition.parse("9-12-full")), 1, 3, shipped_cases(), decomposition=False)
    samples = first_decisions(plan)
    assert [s.name for s in samples] == ["heuristic+analytic--9-12-full--case-2000050000", "oracle+analytic--9-12-full--case-2000050000"]
    for s in samples:
        assert s.decision.selection.probs.shape == (s.observation.n_objects,) and math.isclose(float(s.decision.selection.probs.sum()), 1.0, rel_tol=1e-5)
    assert [s.name.split("--")[1] for s in first_decisions(plan, conditions=("6-9-partial",))] == ["2-6-full", "2-6-full"]  # none listed: the first


def test_a_report_names_the_case_files_it_cannot_read_and_reports_the_rest(tmp_path):
    """issue 17, finding 5: one unreadable case file lost the whole report (write_report reloaded
    every case and raised)."""
    import shutil

    cases = tmp_path / "cases" / "2-6-partial"
    cases.mkdir(parents=True)
    good = sorted((shipped_cases() / "2-6-partial").glob("case-*.json"))[0]
    shutil.copy(good, cases / "case-1.json")
    (cases / "case-2.json").write_bytes(b"\xff\xfe not json")
    broken = json.loads(good.read_text())
    broken["objects"][0]["position"] = [float("nan"), 0.0, 0.02]
    (cases / "case-3.json").write_text(json.dumps(broken))
    result = _result()
    plan = EvalPlan(result.plan.policies, result.plan.conditions, 3, 15, tmp_path / "cases", decomposition=False)
    result = analyse(plan, [episode([step(0, 0, Outcome.TARGET_RETRIEVED, acceptable=(0,), grasped=0)], plan.policies[0].label, "2-6-partial")] * 3)
    report = write_report(result, tmp_path / "out", "unveiler eval --test", "hand-built records", parameters={}).read_text()
    assert "| 2-6-partial | 1 |" in report and "| 2 |\n" in report
    assert "case-2.json" in report and "case-3.json" in report and "position must be 3 finite" in report
    scenes = json.loads((tmp_path / "out" / "results.json").read_text())["scenes"]["2-6-partial"]
    assert scenes["cases"] == 1 and len(scenes["unreadable"]) == 2
