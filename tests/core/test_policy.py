import numpy as np
import pytest

from tests.fakes import CentroidExecutor, ScriptedSelector, observation_from_boxes, square
from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.policy import NoScoreMapsError, softmax_score_maps
from unveiler.core.types import ExecutionPlan, PushGrasp, Selection, SelectionError


class FixedSelector:
    def __init__(self, probs):
        self.probs = np.asarray(probs, dtype=float)

    def select(self, obs):
        return Selection(probs=self.probs, index=int(np.argmax(self.probs)))


class OnePixelExecutor:
    """Object i's whole action mass on bin i, pixel (i, i)."""

    def plan(self, obs, index):
        maps = np.full((16, *obs.shape), -np.inf, dtype=np.float32)
        maps[index, index, index] = 0.0
        x, y = obs.workspace.pixel_to_world((index, index))
        return ExecutionPlan(PushGrasp((x, y), 0.0, 0.05), score_maps=maps)


def three_objects():
    return observation_from_boxes([square((20, 20)), square((50, 50)), square((80, 80))], target=1)


def test_act_returns_selection_plan_and_timings():
    policy = FactorisedPolicy(ScriptedSelector([2]), CentroidExecutor())
    decision = policy.act(three_objects())
    assert decision.selection.index == 2
    assert decision.grasp.pixel == (80, 80)
    assert decision.timings.selector_s >= 0 and decision.timings.executor_s >= 0
    assert decision.timings.total_s == decision.timings.selector_s + decision.timings.executor_s


def test_action_distribution_is_the_mixture_of_eq_1():
    policy = FactorisedPolicy(FixedSelector([0.2, 0.5, 0.3]), OnePixelExecutor())
    dist = policy.action_distribution(three_objects())
    assert dist.shape == (16, 100, 100) and np.isclose(dist.sum(), 1.0)
    assert np.isclose(dist[0, 0, 0], 0.2) and np.isclose(dist[1, 1, 1], 0.5) and np.isclose(dist[2, 2, 2], 0.3)


def test_action_distribution_renormalises_over_objects_with_actions():
    class RefuseFirst(OnePixelExecutor):
        def plan(self, obs, index):
            if index == 0:
                return ExecutionPlan.no_valid_action("boxed in", score_maps=np.full((16, *obs.shape), -np.inf))
            return super().plan(obs, index)

    dist = FactorisedPolicy(FixedSelector([0.5, 0.25, 0.25]), RefuseFirst()).action_distribution(three_objects())
    assert np.isclose(dist[1, 1, 1], 0.5) and np.isclose(dist[2, 2, 2], 0.5) and dist[0, 0, 0] == 0


def test_action_distribution_needs_score_maps():
    policy = FactorisedPolicy(FixedSelector([0.2, 0.5, 0.3]), CentroidExecutor())
    with pytest.raises(NoScoreMapsError, match="no score maps"):
        policy.action_distribution(three_objects())


def test_action_distribution_with_the_analytic_executor():
    obs = three_objects()
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    dist = policy.action_distribution(obs)
    assert np.isclose(dist.sum(), 1.0) and np.all(dist >= 0)
    # Its mode is a feasible push-grasp of an object the selector gave mass to.
    assert dist.max() > 0


def test_softmax_of_all_infeasible_maps_is_zero():
    assert softmax_score_maps(np.full((16, 2, 2), -np.inf)).sum() == 0
    p = softmax_score_maps(np.log(np.array([1.0, 3.0])).reshape(2, 1, 1).repeat(8, axis=0))
    assert np.isclose(p.sum(), 1.0)


def test_policy_checks_its_components():
    with pytest.raises(TypeError, match="select"):
        FactorisedPolicy(object(), CentroidExecutor())
    with pytest.raises(TypeError, match="plan"):
        FactorisedPolicy(ScriptedSelector([0]), object())

    class WrongLength:
        def select(self, obs):
            return Selection(probs=[1.0], index=0)

    with pytest.raises(SelectionError, match="1 probabilities for 3 objects"):
        FactorisedPolicy(WrongLength(), CentroidExecutor()).act(three_objects())


def test_fallback_executes_the_next_most_probable_object():
    obs = three_objects()
    plain = FactorisedPolicy(FixedSelector([0.2, 0.5, 0.3]), CentroidExecutor(refuse=[1]))
    assert not plain.act(obs).plan.is_valid
    policy = FactorisedPolicy(FixedSelector([0.2, 0.5, 0.3]), CentroidExecutor(refuse=[1]), fallback=True)
    decision = policy.act(obs)
    assert decision.plan.is_valid and decision.selection.index == 2
    assert decision.selection.info == {"selected": 1, "fallback": True, "decided": "sequential"}
    nothing = FactorisedPolicy(FixedSelector([0.0, 1.0, 0.0]), CentroidExecutor(refuse=[1]), fallback=True)
    assert not nothing.act(obs).plan.is_valid  # zero-probability objects are never tried
