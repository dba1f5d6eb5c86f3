"""The joint decision of FactorisedPolicy (issue 19): the top-K objects planned in one call, the
pair maximising pi_sel ** w * P(success) (or the expected progress toward the target) executed,
and its spelling in a policy label."""

import itertools

import numpy as np
import pytest

from tests.fakes import CentroidExecutor, observation_from_boxes, square
from unveiler import FactorisedPolicy
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.types import ExecutionPlan, Selection

CENTRES = [(15, 15), (15, 50), (15, 85), (50, 15), (50, 50), (50, 85), (85, 15), (85, 50)]


def scene(n=5, target=0):
    prior = None if target is not None else CENTRES[0]
    return observation_from_boxes([square(c) for c in CENTRES[:n]], target=target, prior=prior)


class FixedSelector:
    """Answers ``probs`` with its argmax (or ``index``) chosen."""

    def __init__(self, probs, index=None):
        self.probs = np.asarray(probs, dtype=float)
        self.index = int(np.argmax(self.probs)) if index is None else index
        self.calls = 0

    def select(self, obs):
        self.calls += 1
        return Selection(probs=self.probs, index=self.index, info={"rule": "fixed"})


class SuccessExecutor:
    """Centroid push-grasps whose predicted success is ``success[i]``; no valid action for the
    indices in ``refuse``. Records every call."""

    def __init__(self, success, refuse=(), report=True):
        self.success, self.refuse, self.report = list(success), set(refuse), report
        self.centroid = CentroidExecutor(refuse)
        self.batches, self.noted, self.single = [], [], []

    def _one(self, obs, index):
        plan = self.centroid.plan(obs, index)
        if not plan.is_valid or not self.report:
            return plan
        return ExecutionPlan(plan.grasp, info={"success_probability": self.success[index], "index": index})

    def plan(self, obs, index):
        self.single.append(index)
        return self._one(obs, index)

    def plan_objects(self, obs, indices):
        self.batches.append(list(indices))
        return [self._one(obs, i) for i in indices]

    def note_executed(self, obs, plan):
        self.noted.append(plan)


def joint(probs, success, refuse=(), index=None, **options):
    executor = SuccessExecutor(success, refuse)
    return FactorisedPolicy(FixedSelector(probs, index), executor, decide="joint", **options), executor


def test_the_pair_with_the_best_weighted_success_is_executed():
    probs, success = [0.6, 0.3, 0.1, 0.0, 0.0], [0.5, 0.9, 1.0, 1.0, 1.0]
    policy, executor = joint(probs, success)  # scores 0.30, 0.27, 0.10
    decision = policy.act(scene())
    assert decision.selection.index == 0 and executor.batches == [[0, 1, 2]]
    assert decision.plan.info["index"] == 0 and decision.grasp.pixel == CENTRES[0]
    policy, _ = joint(probs, [0.4, 0.9, 1.0, 1.0, 1.0])  # 0.24 against 0.27
    assert policy.act(scene()).selection.index == 1
    policy, _ = joint(probs, success, selector_weight=0.0)  # success alone, among the top 3
    assert policy.act(scene()).selection.index == 2
    policy, _ = joint(probs, success, selector_weight=2.0)  # 0.18, 0.081, 0.01
    assert policy.act(scene()).selection.index == 0


@pytest.mark.parametrize("seed", range(6))
def test_the_choice_maximises_the_score_over_the_top_k(seed):
    rng = np.random.default_rng(seed)
    n = 6
    probs = rng.dirichlet(np.ones(n))
    success = rng.random(n).tolist()
    weight = float(rng.choice([0.0, 0.5, 1.0, 2.0]))
    refuse = {int(rng.integers(n))}
    policy, executor = joint(probs, success, refuse=refuse, top_k=4, selector_weight=weight)
    decision = policy.act(scene(n))
    top = [int(i) for i in np.argsort(-probs, kind="stable")][:4]
    valid = [i for i in top if i not in refuse]
    expected = max(valid, key=lambda i: probs[i] ** weight * success[i])
    assert executor.batches == [top]
    assert decision.selection.index == expected and decision.plan.is_valid
    candidates = decision.selection.info["candidates"]
    assert [c["index"] for c in candidates] == top
    for c in candidates:
        i = c["index"]
        assert c["valid"] == (i not in refuse) and c["prob"] == pytest.approx(probs[i])
        assert c["score"] == pytest.approx(probs[i] ** weight * success[i] if c["valid"] else 0.0)
        assert c["success"] == pytest.approx(success[i] if c["valid"] else 0.0)


def test_invalid_plans_are_skipped_even_when_they_would_score_best():
    policy, executor = joint([0.7, 0.2, 0.1], [1.0, 0.1, 0.1], refuse={0})
    decision = policy.act(scene(3))
    assert decision.selection.index == 1 and decision.plan.is_valid
    assert [c["valid"] for c in decision.selection.info["candidates"]] == [False, True, True]
    # A valid plan that predicts certain failure still beats no plan at all.
    policy, _ = joint([0.7, 0.2, 0.1], [1.0, 0.0, 0.0], refuse={0})
    assert policy.act(scene(3)).selection.index == 1


def test_the_selection_records_the_selectors_pick_the_mode_and_the_candidates():
    policy, executor = joint([0.5, 0.3, 0.2, 0.0], [0.1, 0.9, 0.5, 1.0], top_k=3)
    decision = policy.act(scene(4))
    info = decision.selection.info
    assert decision.selection.index == 1
    assert info["selected"] == 0 and info["decided"] == "joint" and info["rule"] == "fixed"  # the selector's info is kept
    assert len(info["candidates"]) == 3 and set(info["candidates"][0]) == {"index", "prob", "success", "value", "score", "valid", "planned"}
    assert np.array_equal(decision.selection.probs, [0.5, 0.3, 0.2, 0.0])
    assert executor.single == []  # one batched call, no single plans


def test_note_executed_is_called_once_with_the_chosen_plan():
    policy, executor = joint([0.5, 0.3, 0.2], [0.1, 0.9, 0.5])
    decision = policy.act(scene(3))
    assert len(executor.noted) == 1 and executor.noted[0] is decision.plan
    policy.act(scene(3))
    assert len(executor.noted) == 2


def test_an_executor_without_note_executed_is_fine():
    class Forgetful(SuccessExecutor):
        note_executed = None

    policy = FactorisedPolicy(FixedSelector([0.5, 0.5]), Forgetful([0.2, 0.8]), decide="joint")
    assert policy.act(scene(2)).selection.index == 1


@pytest.mark.parametrize("top_k,expected", [(0, [2, 0, 4, 1]), (1, [2]), (2, [2, 0]), (10, [2, 0, 4, 1])])
def test_top_k_bounds_the_candidates_and_zero_takes_every_possible_object(top_k, expected):
    probs = [0.25, 0.1, 0.4, 0.0, 0.25]  # object 3 is impossible; 0 and 4 tie (stable order)
    policy, executor = joint(probs, [0.5] * 5, top_k=top_k)
    decision = policy.act(scene())
    assert executor.batches == [expected] and [c["index"] for c in decision.selection.info["candidates"]] == expected


def test_the_selectors_index_is_always_a_candidate():
    # A selector whose index is not its argmax (e.g. sampling): its pick replaces the last of the top-K.
    policy, executor = joint([0.5, 0.3, 0.15, 0.05], [0.9, 0.9, 0.9, 0.9], index=3, top_k=2)
    decision = policy.act(scene(4))
    assert executor.batches == [[3, 0]] and decision.selection.info["selected"] == 3
    assert decision.selection.index == 0


def test_a_selectors_pick_outside_a_short_top_k_is_added_without_dropping_a_candidate():
    # Two possible objects and room for three: the zero-probability pick joins them (it replaces
    # a candidate only when the top-K is full).
    policy, executor = joint([0.6, 0.4, 0.0, 0.0], [0.9, 0.9, 0.9, 0.9], index=2, top_k=3)
    policy.act(scene(4))
    assert sorted(executor.batches[0]) == [0, 1, 2]
    # top_k=0 is every possible object: none of them is dropped for the pick either.
    policy, executor = joint([0.6, 0.4, 0.0, 0.0], [0.9, 0.9, 0.9, 0.9], index=2, top_k=0)
    policy.act(scene(4))
    assert sorted(executor.batches[0]) == [0, 1, 2]


def test_with_no_valid_plan_the_selectors_pick_is_returned_and_the_fallback_goes_on():
    policy, executor = joint([0.5, 0.3, 0.2], [0.9, 0.9, 0.9], refuse={0, 1, 2}, top_k=2)
    decision = policy.act(scene(3))
    assert decision.selection.index == 0 and not decision.plan.is_valid and decision.selection.info["decided"] == "joint"
    assert len(executor.noted) == 1 and executor.noted[0] is decision.plan
    policy, executor = joint([0.5, 0.3, 0.2], [0.9, 0.9, 0.9], refuse={0, 1}, top_k=2, fallback=True)
    decision = policy.act(scene(3))
    assert decision.selection.index == 2 and decision.plan.is_valid and executor.single == [1, 2]
    assert decision.selection.info["selected"] == 0 and decision.selection.info["fallback"] is True


def test_an_executor_that_cannot_batch_is_refused_at_construction():
    with pytest.raises(TypeError, match="plan_objects"):
        FactorisedPolicy(FixedSelector([0.5, 0.5]), CentroidExecutor(), decide="joint")
    FactorisedPolicy(FixedSelector([0.5, 0.5]), CentroidExecutor())  # sequential needs only plan()


def test_a_valid_plan_without_a_predicted_success_is_a_type_error():
    executor = SuccessExecutor([0.5, 0.5])
    executor.report = False
    policy = FactorisedPolicy(FixedSelector([0.6, 0.4]), executor, decide="joint")
    with pytest.raises(TypeError, match="success_probability"):
        policy.act(scene(2))


def test_plan_objects_must_answer_one_plan_per_object():
    class Short(SuccessExecutor):
        def plan_objects(self, obs, indices):
            return super().plan_objects(obs, indices)[:-1]

    policy = FactorisedPolicy(FixedSelector([0.6, 0.4]), Short([0.5, 0.5]), decide="joint")
    with pytest.raises(TypeError, match="one ExecutionPlan per object"):
        policy.act(scene(2))


# -- the progress objective ------------------------------------------------------------------


def test_progress_adds_the_visible_target_to_the_candidates_and_takes_it_when_it_can_be_lifted():
    # The target (0) ranks last; the selector's pick (1) is an obstacle.
    probs, index = [0.05, 0.5, 0.3, 0.15], 1
    policy, executor = joint(probs, [0.6, 0.9, 0.9, 0.9], index=index, top_k=2, objective="progress", obstacle_value=0.5)
    decision = policy.act(scene(4, target=0))
    # The target first, alone: at 0.6 > 0.5 no obstacle can beat it, so nothing else is planned.
    assert executor.batches == [[0]]
    assert decision.selection.index == 0 and decision.selection.info["selected"] == 1
    candidates = decision.selection.info["candidates"]
    assert [(c["index"], c["planned"]) for c in candidates] == [(1, False), (2, False), (0, True)]
    assert {c["index"]: c["value"] for c in candidates} == pytest.approx({1: 0.5, 2: 0.5 * 0.3 / 0.5, 0: 1.0})
    assert candidates[0]["score"] is None and candidates[2]["score"] == pytest.approx(0.6)
    # 0.4 for the target against 0.45 for the selector's pick: the others are planned, in one batch.
    policy, executor = joint(probs, [0.4, 0.9, 0.9, 0.9], index=index, top_k=2, objective="progress", obstacle_value=0.5)
    decision = policy.act(scene(4, target=0))
    assert decision.selection.index == 1 and executor.batches == [[0], [1, 2]]
    assert all(c["planned"] for c in decision.selection.info["candidates"])


@pytest.mark.parametrize("seed", range(12))
def test_progress_maximises_value_times_success(seed):
    rng = np.random.default_rng(100 + seed)
    n = 6
    probs = rng.dirichlet(np.ones(n))
    success = rng.random(n).tolist()
    weight, obstacle_value = float(rng.choice([0.0, 0.5, 1.0])), float(rng.uniform(0.2, 1.0))
    target = None if seed % 3 == 0 else int(rng.integers(n))
    policy, executor = joint(probs, success, top_k=3, selector_weight=weight, objective="progress", obstacle_value=obstacle_value)
    decision = policy.act(scene(n, target=target))
    top = [int(i) for i in np.argsort(-probs, kind="stable")][:3]
    expected_candidates = top + ([target] if target is not None and target not in top else [])
    if target is None:
        assert executor.batches == [expected_candidates]
    elif success[target] > obstacle_value:
        assert executor.batches == [[target]]
    else:
        assert executor.batches == [[target], [i for i in expected_candidates if i != target]]

    def value(i):
        return 1.0 if i == target else obstacle_value * (probs[i] / probs.max()) ** weight

    # The choice is the one planning every candidate gives.
    assert decision.selection.index == max(expected_candidates, key=lambda i: value(i) * success[i])
    candidates = decision.selection.info["candidates"]
    assert [c["index"] for c in candidates] == expected_candidates
    for c in candidates:
        assert c["value"] == pytest.approx(value(c["index"]))
        assert c["score"] is None if not c["planned"] else c["score"] == pytest.approx(c["value"] * c["success"])


def test_a_success_probability_outside_zero_one_is_refused():
    # The progress objective's early choice (target above obstacle_value) relies on P <= 1.
    policy, _ = joint([0.05, 0.5, 0.3, 0.15], [0.4, 1.5, 0.1, 0.1], index=1, top_k=2, objective="progress")
    with pytest.raises(ValueError, match="not a probability"):
        policy.act(scene(4, target=0))


def test_the_product_objective_never_adds_the_target():
    policy, executor = joint([0.05, 0.5, 0.3, 0.15], [1.0, 0.1, 0.1, 0.1], index=1, top_k=2)
    assert policy.act(scene(4, target=0)).selection.index in (1, 2) and executor.batches == [[1, 2]]


@pytest.mark.parametrize(
    "options,message",
    [
        ({"decide": "greedy"}, "decide must be one of"),
        ({"decide": "joint", "objective": "greedy"}, "objective must be one of"),
        ({"decide": "joint", "objective": "progress", "obstacle_value": 0.0}, "obstacle_value must be a number in"),
        ({"decide": "joint", "objective": "progress", "obstacle_value": 1.5}, "obstacle_value must be a number in"),
        ({"decide": "joint", "objective": "progress", "obstacle_value": True}, "obstacle_value must be a number in"),
        ({"decide": "joint", "top_k": -1}, "top_k must be an integer"),
        ({"decide": "joint", "top_k": 1.5}, "top_k must be an integer"),
        ({"decide": "joint", "top_k": True}, "top_k must be an integer"),
        ({"decide": "joint", "selector_weight": -0.1}, "selector_weight must be a number"),
        ({"decide": "joint", "selector_weight": float("nan")}, "selector_weight must be a number"),
    ],
)
def test_bad_decision_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        FactorisedPolicy(FixedSelector([0.5, 0.5]), SuccessExecutor([0.5, 0.5]), **options)


def test_sequential_decisions_are_unchanged():
    executor = SuccessExecutor([0.1, 0.9])
    decision = FactorisedPolicy(FixedSelector([0.6, 0.4]), executor).act(scene(2))
    assert decision.selection.index == 0 and executor.single == [0] and executor.batches == []
    assert decision.selection.info["decided"] == "sequential" and "candidates" not in decision.selection.info


# -- the policy label --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,config",
    [
        ("sre+fcn+joint", {}),
        ("sre+fcn+joint[top_k=2]", {"top_k": 2}),
        ("sre+fcn[collision_check=false]+joint[selector_weight=0.5,top_k=0]", {"top_k": 0, "selector_weight": 0.5}),
        ("sre+fcn+joint[objective=progress,obstacle_value=0.5]", {"objective": "progress", "obstacle_value": 0.5}),
    ],
)
def test_a_joint_policy_label_round_trips(text, config):
    spec = PolicySpec.parse(text)
    assert spec.decision == "joint" and spec.decision_config == config
    assert spec.label == text and PolicySpec.parse(spec.label) == spec


def test_a_two_part_name_is_sequential_and_keeps_its_label():
    spec = PolicySpec.parse("sre+fcn[collision_check=false]")
    assert spec.decision == "sequential" and spec.decision_config == {}
    assert spec.label == "sre+fcn[collision_check=false]" and PolicySpec.parse(spec.label) == spec
    assert PolicySpec.parse("sre+fcn+sequential").label == "sre+fcn"


@pytest.mark.parametrize(
    "text,message",
    [
        ("sre+fcn+greedy", "decision must be one of"),
        ("sre+fcn+joint[k=2]", "unknown decision option"),
        ("sre+fcn+joint[top_k=2,temperature=1]", "unknown decision option"),
        ("sre+fcn+joint+more", "selector\\+executor\\+decision"),
        ("sre+fcn+", "selector\\+executor\\+decision"),
        ("sre", "selector\\+executor"),
    ],
)
def test_bad_decisions_in_a_label_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        PolicySpec.parse(text)


def test_a_joint_spec_builds_a_joint_policy_and_refuses_an_executor_that_cannot_batch():
    policy = PolicySpec.parse("random+fcn[weights=fcn-compact-outcomes.safetensors]+joint[top_k=2,selector_weight=0.5]").build()
    assert (policy.decide, policy.top_k, policy.selector_weight) == ("joint", 2, 0.5)
    with pytest.raises(TypeError, match="plan_objects"):
        PolicySpec.parse("heuristic+analytic+joint").build()
    assert PolicySpec.parse("heuristic+analytic").build().decide == "sequential"


def test_a_joint_fcn_policy_without_a_success_head_is_refused_when_built():
    with pytest.raises(TypeError, match="no success head"):
        PolicySpec.parse("random+fcn+joint").build()
    assert PolicySpec.parse("random+fcn[weights=fcn-compact-outcomes.safetensors]+joint").build().decide == "joint"


def test_every_pair_of_specs_with_a_distinct_decision_has_a_distinct_label():
    texts = [
        "sre+fcn",
        "sre+fcn+joint",
        "sre+fcn+joint[top_k=2]",
        "sre+fcn+joint[top_k=3]",
        "sre+fcn+joint[selector_weight=0]",
        "sre+fcn+joint[objective=progress]",
        "sre+fcn+joint[objective=progress,obstacle_value=0.8]",
    ]
    for a, b in itertools.combinations(texts, 2):
        assert PolicySpec.parse(a).label != PolicySpec.parse(b).label
