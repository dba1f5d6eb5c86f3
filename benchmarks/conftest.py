"""Shared benchmark helpers."""

import dataclasses
from collections.abc import Callable
from typing import Any

import pytest

from unveiler import Decision, FactorisedPolicy, Observation


@pytest.fixture
def time_fresh_decisions(benchmark: Any) -> Callable[[FactorisedPolicy, Observation, int], Decision]:
    """Time ``policy.act`` on a fresh copy of the observation each round, after ``policy.reset()``.

    A decision keeps what it derives from an observation with it (the rotated scene, the
    collision checks: ``unveiler.perception.rotation.rotated_scene``), and an executor remembers
    the starts it tried on an unchanged scene; timing the same object again would time those
    caches and that memory, not a decision on a new frame as a robot makes it.
    """

    def run(policy: FactorisedPolicy, obs: Observation, rounds: int = 30) -> Decision:
        def setup() -> tuple[tuple[Observation], dict[str, Any]]:
            policy.reset()
            return (dataclasses.replace(obs),), {}

        return benchmark.pedantic(policy.act, setup=setup, rounds=rounds, iterations=1, warmup_rounds=1)

    return run
