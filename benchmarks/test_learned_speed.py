"""Learned-component benchmarks (`make bench`): one compact SRE + FCN decision with 12 objects
on 2 threads (budget 50 ms median), and the configuration choices the docstrings cite."""

import dataclasses

import numpy as np
import pytest
import torch

from unveiler import FactorisedPolicy
from unveiler.core.policy_spec import PolicySpec, default_planner
from unveiler.executors.fcn import FCNExecutor, fcn_config
from unveiler.executors.fcn import default_weights as fcn_weights
from unveiler.selectors.sre import SRESelector, sre_config
from unveiler.selectors.sre import default_weights as sre_weights
from unveiler.synthetic import observe, random_scene


@pytest.fixture(scope="module")
def scene12():
    torch.set_num_threads(2)
    return observe(*random_scene(np.random.default_rng(2026), 12))


def _sre(config):
    shipped = sre_weights()
    return SRESelector(
        weights=shipped if config.name == "compact" and shipped.exists() and config == sre_config("compact") else shipped.with_name("absent"),
        config=config,
        allow_random=True,
    )


def _fcn(config, collision_check=True):
    """The decoder with the shipped weights where they fit; without the collision check the
    edge guard is off too (the network alone)."""
    shipped = fcn_weights()
    weights = shipped if config == fcn_config("compact") and shipped.exists() else shipped.with_name("absent")
    # avoid_repeats off: every round must plan the same scene from scratch.
    guard = {} if collision_check else {"edge_margin": 0.0}
    return FCNExecutor(weights=weights, config=config, allow_random=True, collision_check=collision_check, avoid_repeats=False, **guard)


@pytest.mark.parametrize("collision_check", [True, False], ids=["collision-check", "network-alone"])
def test_decision_sre_fcn_compact_12_objects(time_fresh_decisions, scene12, collision_check):
    policy = FactorisedPolicy(_sre(sre_config("compact")), _fcn(fcn_config("compact"), collision_check))
    decision = time_fresh_decisions(policy, scene12, rounds=20)
    assert decision.plan.is_valid


@pytest.mark.parametrize("size,width", [(144, 16), (96, 16), (96, 8)])
def test_sre_input_size_and_width(benchmark, scene12, size, width):
    selection = benchmark(_sre(sre_config("compact", input_size=size, resnet_width=width)).select, scene12)
    assert selection.probs.shape == (scene12.n_objects,) and np.isclose(selection.probs.sum(), 1.0)


def _time_fresh_plans(benchmark, executor, obs, rounds=20):
    """``executor.plan(obs, 0)`` on a fresh copy of the observation each round: a plan keeps what
    it derives from an observation (the rotated scene, the scene stream's features), and timing
    the same object again would time those, not a plan on a new frame."""
    return benchmark.pedantic(executor.plan, setup=lambda: ((dataclasses.replace(obs), 0), {}), rounds=rounds, iterations=1, warmup_rounds=1)


@pytest.mark.parametrize("channels,stride", [((16, 32, 64), 2), ((16, 32, 64), 4), ((12, 24, 48), 4)])
def test_fcn_channels_and_stem(benchmark, scene12, channels, stride):
    """The network's sizes (the collision check off: it costs the same for every size)."""
    plan = _time_fresh_plans(benchmark, _fcn(fcn_config("compact", channels=channels, stem_stride=stride), collision_check=False), scene12)
    assert plan.is_valid and plan.score_maps.shape == (16, *scene12.shape)


@pytest.mark.parametrize("upsample", ["bicubic", "bilinear"])
def test_fcn_upsampling(benchmark, scene12, upsample):
    """Cubic against bilinear upsampling of the compact decoder's output maps (network alone)."""
    plan = _time_fresh_plans(benchmark, _fcn(fcn_config("compact", upsample=upsample), collision_check=False), scene12)
    assert plan.is_valid and plan.score_maps.shape == (16, *scene12.shape)


def test_decision_paper_configuration(time_fresh_decisions, scene12):
    """The paper's sizes on this CPU, for the efficiency comparison (not a budget)."""
    policy = FactorisedPolicy(_sre(sre_config("paper")), _fcn(fcn_config("paper")))
    decision = time_fresh_decisions(policy, scene12, rounds=3)
    assert decision.plan.is_valid


def _success_decoder():
    """The shipped execution-aware decoder (success head) where it exists, else the compact
    decoder with a random success head: the network's cost is the same."""
    shipped = fcn_weights().with_name("fcn-compact-outcomes.safetensors")
    if shipped.exists():
        return FCNExecutor(weights=shipped, avoid_repeats=False)
    return FCNExecutor(weights=shipped.with_name("absent"), config=fcn_config("compact", success_head=True), allow_random=True, avoid_repeats=False)


@pytest.mark.parametrize("top_k", [1, 2, 3, 5])
def test_decision_joint_12_objects(time_fresh_decisions, scene12, top_k):
    """The joint decision (``sre+fcn+joint[top_k=K]``): the selector's top K objects planned in
    one batched pass (scene stream once, object stream K x 16), against the sequential
    decision above; both with the collision check."""
    policy = FactorisedPolicy(_sre(sre_config("compact")), _success_decoder(), decide="joint", top_k=top_k)
    decision = time_fresh_decisions(policy, scene12, rounds=20)
    assert decision.plan.is_valid and len(decision.selection.info["candidates"]) == top_k


@pytest.mark.parametrize("seed,planned", [(2026, 1), (2030, 1), (2028, 2)], ids=["target-picked", "target-alone", "pick-and-target"])
def test_decision_default_planner_12_objects(time_fresh_decisions, scene12, seed, planned):
    """The default planner (``DEFAULT_PLANNERS["compact"]``: the progress decision, top 1). Seed
    2026's scene: the SRE picks the target, one object is planned. Seed 2030's: it picks an
    obstacle, and the visible target, planned first, is predicted to succeed above the
    obstacle value, so it alone is planned. Seed 2028's: the target's predicted success is
    below it, so the pick is planned too (a second batched call, which reuses the scene
    stream's features: only the object stream runs again)."""
    scene = scene12 if seed == 2026 else observe(*random_scene(np.random.default_rng(seed), 12))
    policy = PolicySpec.parse(default_planner()).build()
    decision = time_fresh_decisions(policy, scene, rounds=20)
    assert decision.plan.is_valid and sum(c["planned"] for c in decision.selection.info["candidates"]) == planned
