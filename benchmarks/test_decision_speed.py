"""Decision-time benchmarks (`make bench`). DESIGN section 9's budget: one decision with 12
objects on a 100 x 100 heightmap over 16 rotations, CPU, <= 50 ms median."""

import dataclasses

import numpy as np
import pytest

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.seeding import make_rng
from unveiler.synthetic import observe, random_scene


@pytest.fixture(scope="module")
def scene12():
    objects, target = random_scene(make_rng(2026), n_objects=12)
    return observe(objects, target)


@pytest.fixture(scope="module")
def hidden12():
    objects, target = random_scene(make_rng(2027), n_objects=12, hidden_target=True)
    return observe(objects, target)


def test_decision_heuristic_analytic_12_objects(time_fresh_decisions, scene12):
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    decision = time_fresh_decisions(policy, scene12)
    assert decision.plan.is_valid


def test_decision_heuristic_analytic_hidden_target(time_fresh_decisions, hidden12):
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    decision = time_fresh_decisions(policy, hidden12)
    assert not hidden12.target_visible
    assert decision.plan.is_valid and decision.selection.index in range(hidden12.n_objects)


def test_selector_heuristic(benchmark, scene12):
    selection = benchmark(make_selector("heuristic").select, scene12)
    assert selection.probs.shape == (scene12.n_objects,) and np.isclose(selection.probs.sum(), 1.0)


def test_selector_proximity(benchmark, scene12):
    selection = benchmark(make_selector("proximity").select, scene12)
    assert selection.probs.shape == (scene12.n_objects,) and np.isclose(selection.probs.sum(), 1.0)


def test_executor_analytic_sample(benchmark, scene12):
    plan = benchmark(make_executor("analytic", variant="sample").plan, scene12, 0)
    assert plan.is_valid


def test_action_distribution_12_objects(benchmark, scene12):
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))

    def fresh_frame():  # the rotated scene is kept with an observation: time a new frame
        policy.reset()
        return (dataclasses.replace(scene12),), {}

    dist = benchmark.pedantic(policy.action_distribution, setup=fresh_frame, rounds=5, iterations=1)
    assert np.isclose(dist.sum(), 1.0)
