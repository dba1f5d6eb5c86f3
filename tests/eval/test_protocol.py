"""The evaluation protocol on hand-built records: metrics, Delta, the bound check, the report."""

import json

import numpy as np
import pytest

from tests.fakes import observation_from_boxes, square
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord, ObservationSummary, StepRecord
from unveiler.core.types import ExecutionPlan, Outcome, PushGrasp, Selection, Timings
from unveiler.eval.cases import shipped_cases
from unveiler.eval.conditions import Condition
from unveiler.eval.decomposition import check_bound, estimate_delta
from unveiler.eval.metrics import Rate, summarise
from unveiler.eval.protocol import EvalPlan, analyse, noisy_policy, oracle_policy

OBS = observation_from_boxes([square((20, 20)), square((50, 50)), square((70, 70))], target=0)
GRASP = PushGrasp((0.0, 0.0), 0.0, 0.05, pixel=(50, 50), rotation_bin=0)


def step(t, index, outcome, acceptable=(1,), selected=None, grasped=None, timings=(0.010, 0.020)):
    info = {} if selected is None else {"selected": selected}
    probs = np.zeros(3)
    probs[index] = 1.0
    plan = ExecutionPlan.no_valid_action("none") if outcome is Outcome.NO_VALID_ACTION else ExecutionPlan(GRASP)
    extra = {} if grasped is None else {"grasped_mask": grasped}
    return StepRecord(t, ObservationSummary.of(OBS), Selection(probs, index, info=info), acceptable, plan, outcome, Timings(*timings), extra)


def episode(steps, policy="p+e", condition="2-6-partial"):
    return EpisodeRecord(f"{policy}/{len(steps)}", None, 15, tuple(steps), info={"policy": policy, "condition": condition})


def test_metrics_on_hand_built_records():
    records = [
        # wrong pick (2 is not acceptable) that lifted it, then a correct pick that missed, then the target
        episode(
            [
                step(0, 2, Outcome.WRONG_OBJECT_REMOVED, grasped=2),
                step(1, 1, Outcome.GRASP_MISSED),
                step(2, 0, Outcome.TARGET_RETRIEVED, acceptable=(0,), grasped=0),
            ]
        ),
        # no valid action (not an attempt), then a fallback: the selector chose 2, the policy executed 1, lifting 2
        episode([step(0, 1, Outcome.NO_VALID_ACTION), step(1, 1, Outcome.WRONG_OBJECT_REMOVED, selected=2, grasped=2, timings=(0.030, 0.040))]),
    ]
    s = summarise(records)
    assert s.episodes == 2 and s.completion == 0.5 and s.mean_steps == 2.5 and s.mean_steps_success == 3.0
    # First executed attempts: episode 1 lifted the object it planned for, episode 2 lifted another.
    assert (s.first_attempt.k, s.first_attempt.n) == (1, 2)
    # Attempts: 4 executed, 2 lifted what they planned for (the wrong pick and the target).
    assert (s.grasp_success.k, s.grasp_success.n) == (2, 4)
    # eps_sel over the selector's own picks: 2 (wrong), 1, 0, 1, and 2 (its choice before the fallback).
    assert (s.selection_error.k, s.selection_error.n) == (2, 5)
    assert s.selector_ms == pytest.approx(10.0) and s.executor_ms == pytest.approx(20.0)
    assert s.outcomes == {"grasp_missed": 1, "no_valid_action": 1, "target_retrieved": 1, "wrong_object_removed": 2}


def _oracle_runs(rate_successes, picks_per_episode, n=40):
    """Synthetic noisy-oracle runs: at each rate, n episodes with the given wrong picks and
    successes (wrong picks are steps choosing object 2, outside the acceptable set)."""
    runs = {}
    for rate, successes in rate_successes.items():
        records = []
        for k in range(n):
            steps = [step(t, 2, Outcome.WRONG_OBJECT_REMOVED, grasped=2) for t in range(picks_per_episode[rate])]
            last = Outcome.TARGET_RETRIEVED if k < successes else Outcome.COLLISION
            steps.append(step(len(steps), 0, last, acceptable=(0,), grasped=0 if k < successes else None))
            records.append(episode(steps))
        runs[rate] = records
    return runs


def test_delta_is_the_completion_lost_per_wrong_pick():
    # Completion falls by 10 points per wrong pick: 0 picks 36/40, 1 pick 32/40, 2 picks 28/40.
    runs = _oracle_runs({0.0: 36, 0.25: 32, 0.5: 28}, {0.0: 0, 0.25: 1, 0.5: 2})
    delta = estimate_delta(runs)
    assert delta.value == pytest.approx(0.1)
    assert delta.ci[0] < 0.1 < delta.ci[1]
    assert [p[2] for p in delta.points] == [0.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="two or more"):
        estimate_delta({0.0: runs[0.0]})


def _summary(successes, n, wrong_steps, labelled_steps, steps_each=2):
    """A Summary with the given completion and selection error."""
    records = []
    wrong_left = wrong_steps
    for k in range(n):
        steps = []
        for t in range(steps_each):
            wrong = wrong_left > 0 and len([s for r in records for s in r.steps]) + t < labelled_steps
            wrong_left -= int(wrong)
            steps.append(step(t, 2 if wrong else 1, Outcome.OBSTACLE_REMOVED, grasped=1))
        steps[-1] = step(steps_each - 1, 0, Outcome.TARGET_RETRIEVED if k < successes else Outcome.COLLISION, acceptable=(0,), grasped=0)
        records.append(episode(steps))
    return summarise(records)


def test_bound_verdicts():
    delta = estimate_delta(_oracle_runs({0.0: 400, 0.5: 360}, {0.0: 0, 0.5: 1}, n=400))  # Delta = 0.1
    # Nothing lost while the executor alone loses 10 %: holds, with a margin of about 10 points.
    holds = check_bound(_summary(400, 400, 0, 800), _summary(360, 400, 0, 800), delta, 15)
    assert holds.verdict == "holds" and holds.margin == pytest.approx(0.1)
    oracle = _summary(400, 400, 0, 800)  # eps_exec = 0
    # 50 % of episodes lost with almost no selection error and a perfect executor: violated.
    violated = check_bound(_summary(200, 400, 4, 800), oracle, delta, 15)
    assert violated.verdict == "violated" and violated.margin < 0
    assert violated.gap == pytest.approx(0.5) and violated.eps_exec == 0.0
    # A small sample leaves it open.
    small_oracle = _summary(9, 10, 0, 20)
    open_case = check_bound(_summary(8, 10, 2, 20), small_oracle, delta, 15)
    assert open_case.verdict == "inconclusive"
    assert open_case.bound == pytest.approx(open_case.horizon * 0.1 * open_case.eps_sel.value + 0.1)
    assert open_case.bound_at_cap == pytest.approx(15 * 0.1 * open_case.eps_sel.value + 0.1)


def test_plan_adds_the_decomposition_runs_once_per_executor():
    policies = tuple(PolicySpec.parse(p) for p in ("heuristic+analytic", "random+analytic", "sre+fcn"))
    plan = EvalPlan(policies, (Condition.parse("2-6-partial"),), 2, 15, shipped_cases(), delta_rates=(0.5,))
    labels = [p.label for p in plan.all_policies()]
    assert labels == [
        "heuristic+analytic",
        "random+analytic",
        "sre+fcn",
        "oracle+analytic",
        "noisy[base=oracle,rate=0.5,seed=0]+analytic",
        "oracle+fcn",
        "noisy[base=oracle,rate=0.5,seed=0]+fcn",
    ]
    jobs = plan.jobs(shipped_cases().parent / "unused")
    assert len(jobs) == 7 * 2 and jobs[0].store.parts[-2:] == ("episodes", "heuristic+analytic.jsonl.gz")
    assert (jobs[0].case.name, jobs[0].info["condition"]) == ("case-2000000000.json", "2-6-partial")
    assert len({j.store for j in jobs}) == 7 and len({j.key for j in jobs}) == 14  # one store per policy, every condition in it
    with pytest.raises(ValueError, match="fewer than"):
        EvalPlan(policies, (Condition.parse("2-6-partial"),), 10_000, 15, shipped_cases()).jobs(shipped_cases())
    with pytest.raises(ValueError, match="delta rates"):
        EvalPlan(policies, (Condition.parse("2-6-partial"),), 2, 15, shipped_cases(), delta_rates=(0.0,))


def test_report_from_hand_built_records(tmp_path):
    from unveiler.eval.efficiency import count_parameters
    from unveiler.eval.report import SCHEMA, write_report

    policy = PolicySpec.parse("heuristic+analytic")
    condition = Condition.parse("2-6-partial")
    plan = EvalPlan((policy,), (condition,), 40, 15, shipped_cases(), delta_rates=(0.5,))
    runs = _oracle_runs({0.0: 36, 0.5: 28}, {0.0: 0, 0.5: 2})
    records = [episode(list(r.steps), oracle_policy(policy, True).label) for r in runs[0.0]]
    records += [episode(list(r.steps), noisy_policy(policy, 0.5, True).label) for r in runs[0.5]]
    records += [
        episode([step(0, 2, Outcome.WRONG_OBJECT_REMOVED, grasped=2), step(1, 0, Outcome.TARGET_RETRIEVED, acceptable=(0,), grasped=0)], policy.label)
        for _ in range(40)
    ]
    result = analyse(plan, records)
    bound = result.bounds[(policy.label, condition.name)]
    assert bound.delta.value == pytest.approx(0.1) and bound.gap == 0.0 and bound.eps_exec == pytest.approx(0.1)
    report = write_report(result, tmp_path, "unveiler eval --test", "hand-built records", parameters=count_parameters(plan.policies)).read_text()
    for section in ("Table II", "Every metric", "Table III", "bound check", "Delta", "Table I", "## Scenes", "step cap (max steps) 15"):
        assert section in report, section
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["schema"] == SCHEMA and data["max_steps"] == 15 and data["bounds"][0]["verdict"] in ("holds", "inconclusive")
    assert {p.name for p in (tmp_path / "figures").iterdir()} == {"completion_vs_density.png", "error_decomposition.png", "bound_check.png"}
    assert data["efficiency"][0]["selector_parameters"] == 0


def test_rate_of_nothing():
    assert np.isnan(Rate.of(0, 0).value) and Rate.of(0, 0).ci == (0.0, 1.0)


def test_eval_names_policies_one_way_only():
    from unveiler.cli import build_parser
    from unveiler.cli.evaluate import eval_policies

    def policies(*argv):
        return [p.label for p in eval_policies(build_parser().parse_args(["eval", *argv]))]

    assert policies("--grid", "--selectors", "heuristic", "sre", "--executors", "analytic", "fcn[collision_check=false]") == [
        "heuristic+analytic",
        "heuristic+fcn[collision_check=false]",
        "sre+analytic",
        "sre+fcn[collision_check=false]",
    ]
    assert policies("--selector", "noisy[rate=0.2]", "--executor", "analytic") == ["noisy[rate=0.2]+analytic"]
    assert policies("--policies", "random+analytic", "oracle+fcn") == ["random+analytic", "oracle+fcn"]
    for bad in (
        ["--grid", "--selectors", "heuristic"],
        ["--selector", "heuristic"],
        ["--selector", "sre", "--executor", "fcn", "--policies", "random+analytic"],
        [],
    ):
        with pytest.raises(SystemExit):
            policies(*bad)


def test_components_are_checked_before_any_episode_runs(tmp_path, capsys):
    """An unknown name, an unimportable module:Class or an option a component does not take is
    one clear error up front, not an error record in every episode."""
    from unveiler.cli import main

    condition = (Condition.parse("2-6-partial"),)
    good = EvalPlan((PolicySpec.parse("heuristic+analytic[variant=sample]"), PolicySpec.parse("sre+fcn")), condition, 1, 6, shipped_cases())
    good.check_components()  # the support runs (oracle, noisy: they need an env) pass too
    for bad, message in (
        ("nosuch+analytic", "unknown selector 'nosuch'"),
        ("heuristic+analytic[wings=2]", "bad configuration"),
        ("no_such_module_anywhere:Selector+analytic", "no_such_module_anywhere"),
    ):
        with pytest.raises(ValueError, match=message):
            EvalPlan((PolicySpec.parse(bad),), condition, 1, 6, shipped_cases(), decomposition=False).check_components()
    assert main(["eval", "--policies", "nosuch+analytic", "--episodes", "1", "--conditions", "2-6-partial", "--no-decomposition", "--out", str(tmp_path)]) == 2
    assert "nosuch" in capsys.readouterr().err  # one line on stderr, exit status 2 (issue 17, finding 3)
    assert not (tmp_path / "episodes").exists()
