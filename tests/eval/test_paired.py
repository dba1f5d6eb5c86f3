"""Paired statistics: the exact McNemar test, the paired bootstrap, pairing by case, verdicts,
and the marks and sections the reports draw from them."""

import json

import numpy as np
import pytest

from tests.eval.test_protocol import step
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.core.types import Outcome
from unveiler.eval.cases import shipped_cases
from unveiler.eval.conditions import Condition
from unveiler.eval.paired import (
    MARK,
    best_method,
    compare,
    comparisons_in_condition,
    mcnemar_exact,
    pair_records,
    paired_bootstrap,
    verdict,
)
from unveiler.eval.protocol import EvalPlan, analyse

CONDITION = "9-12-partial"


def record(policy: str, case: int, success: bool, n_steps: int, condition: str = CONDITION, max_steps: int = 15) -> EpisodeRecord:
    """A hand-built record of ``policy`` on case ``case``: ``n_steps`` steps, the last one
    retrieving the target when ``success``."""
    steps = [step(t, 1, Outcome.GRASP_MISSED) for t in range(n_steps - 1)]
    steps.append(step(n_steps - 1, 0, Outcome.TARGET_RETRIEVED if success else Outcome.GRASP_MISSED, acceptable=(0,), grasped=0 if success else None))
    return EpisodeRecord(
        f"{policy}/case-{case}", None, max_steps, tuple(steps), info={"policy": policy, "condition": condition, "case": f"case-{case}.json", "fallback": True}
    )


def test_mcnemar_exact_on_hand_computed_cases():
    # b = 0, c = 5: p = 2 * 0.5**5
    test = mcnemar_exact([False] * 5 + [True] * 3, [True] * 5 + [True] * 3)
    assert (test.b, test.c) == (0, 5) and test.p == pytest.approx(2 * 0.5**5) == pytest.approx(0.0625)
    # b = c: p = 1
    assert mcnemar_exact([True, True, False, False], [False, False, True, True]).p == pytest.approx(1.0)
    # every pair concordant: no discordant case, p = 1
    concordant = mcnemar_exact([True, False, True], [True, False, True])
    assert (concordant.b, concordant.c, concordant.p) == (0, 0, 1.0)
    # b = 1, c = 9: p = 2 * (C(10,0) + C(10,1)) / 2**10 = 22 / 1024
    assert mcnemar_exact([True] + [False] * 9, [False] + [True] * 9).p == pytest.approx(22 / 1024)
    with pytest.raises(ValueError, match="same length"):
        mcnemar_exact([True], [True, False])


def test_paired_bootstrap_is_seeded_and_finds_an_obvious_difference():
    rng = np.random.default_rng(3)
    differences = rng.normal(-1.0, 0.5, size=40)
    first, again = paired_bootstrap(differences, rng=7), paired_bootstrap(differences, rng=7)
    assert first == again and paired_bootstrap(differences, rng=np.random.default_rng(7)) == first
    assert first.mean == pytest.approx(differences.mean()) and first.ci[1] < 0 and first.p < 0.001
    assert first.ci[0] <= first.mean <= first.ci[1] and first.resamples == 10_000
    zero = paired_bootstrap(np.zeros(30))
    assert zero.mean == 0.0 and zero.ci == (0.0, 0.0) and zero.p == 1.0
    symmetric = paired_bootstrap(np.array([1.0, -1.0] * 20), resamples=2000)
    assert symmetric.ci[0] < 0 < symmetric.ci[1] and symmetric.p > 0.5
    empty = paired_bootstrap([])
    assert np.isnan(empty.mean) and np.isnan(empty.p)


def test_the_bootstrap_p_value_agrees_with_its_interval():
    rng = np.random.default_rng(0)
    for shift in np.linspace(0.0, 0.6, 13):
        result = paired_bootstrap(rng.normal(shift, 1.0, size=50), resamples=4000, rng=1)
        excludes_zero = result.ci[0] > 0 or result.ci[1] < 0
        if abs(result.p - 0.05) > 0.005:  # away from the boundary, where the two can differ by the +1
            assert (result.p < 0.05) == excludes_zero, (shift, result)


def test_records_pair_by_case_and_unpaired_cases_are_counted():
    a = [record("A", i, True, 2) for i in range(6)]
    b = [record("B", i, i % 2 == 0, 4) for i in range(3, 10)]
    pairs, only_a, only_b = pair_records(a, b)
    assert [(x.info["case"], y.info["case"]) for x, y in pairs] == [(f"case-{i}.json", f"case-{i}.json") for i in (3, 4, 5)]
    assert (only_a, only_b) == (3, 4)
    c = compare(a, b, "A", "B")
    assert c.n == 3 and (c.only_a, c.only_b) == (3, 4)
    assert (c.discordant_a, c.discordant_b) == (2, 0) and c.completion_diff == pytest.approx(2 / 3)
    assert c.steps_diff == -2.0 and c.steps_ci == (-2.0, -2.0) and c.steps_p < 0.001
    # the same case file name under another condition, or with another sha256, is another case
    other = [record("B", 3, True, 2, condition="9-12-full")]
    assert pair_records(a, other)[0] == []
    changed = EpisodeRecord("B/case-3", None, 15, b[0].steps, info={**b[0].info, "case_sha256": "0" * 64})
    assert compare([EpisodeRecord("A/case-3", None, 15, a[3].steps, info={**a[3].info, "case_sha256": "1" * 64})], [changed]).n == 0
    with pytest.raises(ValueError, match="two records of the same case"):
        pair_records(a + a[:1], b)


def test_significance_and_the_verdict_claim_only_what_the_test_says():
    winner = [record("A", i, True, 2) for i in range(12)]
    loser = [record("B", i, i < 2, 6) for i in range(12)]  # b = 10, c = 0: p = 2 / 1024
    c = compare(winner, loser, "Heur", "PPG")
    assert c.significant() == (True, True) and c.mcnemar_p == pytest.approx(2 / 1024)
    text = verdict(c)
    assert (
        text.startswith("Heur beats PPG on completion (McNemar p = 0.002, 12 paired cases)")
        and "Heur needs 4.00 fewer steps per episode than PPG (95 % CI 4.00 to 4.00" in text
    )
    assert verdict(compare(loser, winner, "PPG", "Heur")).startswith("Heur beats PPG on completion")
    close = [record("B", i, i != 0, 2) for i in range(12)]  # b = 1, c = 0: p = 1
    d = compare(winner, close, "Heur", "SRE")
    assert d.significant() == (False, False) and d.mcnemar_p == 1.0
    assert verdict(d).startswith("no significant difference in completion between Heur and SRE (McNemar p = 1.000")
    assert "beats" not in verdict(d) and "no significant difference in steps" in verdict(d)
    assert compare(winner, [], "A", "B").significant() == (False, False) and "share no case" in verdict(compare(winner, [], "A", "B"))


def test_the_best_method_has_the_highest_completion_then_the_fewest_steps():
    groups = {
        "a": [record("a", i, i < 8, 3) for i in range(10)],
        "b": [record("b", i, i < 9, 4) for i in range(10)],
        "c": [record("c", i, i < 9, 3) for i in range(10)],
    }
    assert best_method(groups) == "c"
    compared = comparisons_in_condition(groups, reference="a")
    assert compared.best == "c" and set(compared.against_best) == {"a", "b"} and set(compared.against_reference) == {"b", "c"}
    assert compared.marks()["c"] == (False, False)
    assert comparisons_in_condition(groups, reference="nobody").against_reference is None


def _two_method_result(extra_caps=()):
    """Two methods on 12 shared cases of one condition: A retrieves every target in 2 steps, B
    only in 8 steps on the first 10 cases (a success at cap 15, a failure at cap 6)."""
    a, b = PolicySpec.parse("heuristic+analytic"), PolicySpec.parse("proximity+analytic")
    plan = EvalPlan((a, b), (Condition.parse(CONDITION),), 12, 6, shipped_cases(), decomposition=False, extra_caps=extra_caps)
    records = [record(a.label, i, True, 2) for i in range(12)] + [record(b.label, i, i < 10, 8 if i < 10 else 15) for i in range(12)]
    return analyse(plan, records)


def test_the_report_marks_significant_cells_and_writes_the_paired_section(tmp_path):
    from unveiler.eval.report import main_table, write_report

    result = _two_method_result(extra_caps=(15,))
    a, b = (p.label for p in result.plan.policies)
    assert result.summaries[(b, CONDITION)].completion == 0.0 and result.summaries_at(15)[(b, CONDITION)].completion == pytest.approx(10 / 12)
    table = main_table(result)
    assert f"| {a} % | {a} steps | {a} % @15 | {b} % | {b} steps | {b} % @15 |" in table
    # cap 6: B completes nothing (p = 2 / 4096) in 6 steps against 2; cap 15: 10 of 12, b = 2, c = 0 (p = 0.5)
    assert f"| 9-12 | partial | 100.0 | 2.00 | 100.0 | 0.0{MARK} | 6.00{MARK} | 83.3 |" in table
    assert f"{MARK}: differs from the best method of its row at the 5 % level" in table
    report = write_report(result, tmp_path, "unveiler eval --test", "hand-built records", parameters={}, scenes={}).read_text()
    assert "## Paired comparisons at step cap 6" in report and "## Paired comparisons at step cap 15" in report
    assert f"### {CONDITION}: best {a}" in report and f"{a} beats {b} on completion (McNemar p < 0.001, 12 paired cases)" in report
    assert "completion is also given at step cap 15" in report.lower()
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["extra_caps"] == [15] and data["run_cap"] == 15
    assert {(r["max_steps"], r["policy"]) for r in data["rows_at_extra_caps"]} == {(15, a), (15, b)}
    paired = {(r["max_steps"], r["against"]): r for r in data["paired"]}
    assert paired[(6, "best")]["discordant_a"] == 0 and paired[(6, "best")]["discordant_b"] == 12
    assert paired[(15, "best")]["mcnemar_p"] == pytest.approx(0.5)


def test_a_single_method_report_has_no_marks_or_paired_section(tmp_path):
    from unveiler.eval.report import main_table, write_report

    policy = PolicySpec.parse("heuristic+analytic")
    plan = EvalPlan((policy,), (Condition.parse(CONDITION),), 3, 6, shipped_cases(), decomposition=False)
    result = analyse(plan, [record(policy.label, i, True, 2, max_steps=6) for i in range(3)])
    assert MARK not in main_table(result)
    report = write_report(result, tmp_path, "unveiler eval --test", "hand-built records", parameters={}, scenes={}).read_text()
    assert "Paired comparisons" not in report


def test_the_experiment_table_has_extra_cap_columns_marks_and_the_paired_section(tmp_path):
    from unveiler.eval.experiments import experiment_table, load_experiment, write_experiment_table
    from unveiler.eval.report import write_report

    spec = tmp_path / "spec.toml"
    spec.write_text(
        f"""[experiment]
name = "tiny"
table = "main"
episodes = 12
extra_caps = [15]
reference = "Prox"
conditions = ["{CONDITION}"]
out = "{tmp_path / "out"}"

[[methods]]
name = "Heur"
policy = "heuristic+analytic"

[[methods]]
name = "Prox"
policy = "proximity+analytic"
"""
    )
    experiment = load_experiment(spec)
    assert experiment.max_steps == 6 and experiment.extra_caps == (15,) and experiment.reference_label() == "proximity+analytic"
    result = _two_method_result(extra_caps=(15,))
    table = experiment_table(experiment, result)
    assert "| objects | occlusion | Heur % | Heur steps | Heur % @15 | Prox % | Prox steps | Prox % @15 |" in table
    assert f"| 9-12 | partial | 100.0 | 2.00 | 100.0 | 0.0{MARK} | 6.00{MARK} | 83.3 |" in table
    write_report(result, tmp_path / "out", "unveiler experiment spec.toml", "hand-built records", parameters={}, scenes={}, reference="proximity+analytic")
    text, path = write_experiment_table(experiment, result, tmp_path / "out", "unveiler experiment spec.toml", "hand-built records", 12, 6)
    written = path.read_text()
    assert "step cap 6 (completion also at cap 15, from the same episodes run at cap 15)" in written
    assert "## Paired comparisons at step cap 6" in written and "### 9-12-partial: best Heur" in written
    assert "| Prox | Heur | 12 | 0 | 12 | < 0.001 | -100.0 | 4.00 (4.00 to 4.00) | < 0.001 | Heur beats Prox on completion" in written
    assert text in written
