"""The ``noisy`` selector: another selector whose pick is replaced by a wrong one at a known rate.

It estimates Delta, the cost in task completion of one wrong pick (DESIGN.md section 7): run
``noisy[base=oracle,rate=p]`` in front of an executor for a few rates p, and the drop in
completion per injected wrong pick is Delta. A wrong pick is an object outside the oracle's
acceptable set (privileged: it reads the :class:`~unveiler.sim.env.ClutterEnv` and declares
``needs_env``), drawn uniformly; on a step where every visible object is acceptable there is
nothing wrong to pick and the base choice stands. Draws depend only on (seed, observation), so
a replay injects the same picks.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

import numpy as np

from unveiler.core.options import parse_component
from unveiler.core.protocols import reset_component
from unveiler.core.registry import make_selector, register_selector
from unveiler.core.seeding import observation_rng
from unveiler.core.types import Observation, Selection


class AcceptableRemovals(Protocol):
    """What the noisy selector reads of the environment: the oracle's acceptable masks."""

    def acceptable_masks(self) -> list[int]: ...


@register_selector("noisy")
class NoisySelector:
    """``base``'s selection, replaced with probability ``rate`` by a uniformly drawn object
    outside the oracle's acceptable set.

    Args:
        env: the :class:`~unveiler.sim.env.ClutterEnv` whose oracle says what is acceptable.
        base: the wrapped selector's name or spec (one that needs the environment gets ``env`` too).
        rate: probability in [0, 1] of a wrong pick on a step that has a wrong object.
        seed: seed of the draws.
        **base_config: the wrapped selector's options.
    """

    needs_env: ClassVar[bool] = True

    def __init__(self, env: AcceptableRemovals, base: str = "oracle", rate: float = 0.0, seed: int = 0, **base_config: Any) -> None:
        if not callable(getattr(env, "acceptable_masks", None)):
            raise TypeError(f"the noisy selector needs a ClutterEnv (with acceptable_masks()), got {type(env).__name__}")
        if not (isinstance(rate, (int, float)) and 0.0 <= rate <= 1.0):
            raise ValueError(f"noisy selector rate must be a probability in [0, 1], got {rate!r}")
        if parse_component(base)[0] == "noisy":
            raise ValueError("the noisy selector cannot wrap itself")
        self.env = env
        self.rate = float(rate)
        self.seed = int(seed)
        self.base = make_selector(base, env=env, **base_config)

    def reset(self) -> None:
        reset_component(self.base)

    def select(self, obs: Observation) -> Selection:
        selection = self.base.select(obs)
        acceptable = set(self.env.acceptable_masks())
        wrong = [i for i in range(obs.n_objects) if i not in acceptable]
        rng = observation_rng(self.seed, obs)
        if not wrong or rng.random() >= self.rate:
            return Selection(selection.probs, selection.index, selection.scores, {**selection.info, "injected": False})
        index = wrong[int(rng.integers(len(wrong)))]
        probs = np.zeros(obs.n_objects)
        probs[index] = 1.0
        return Selection(probs, index, info={**selection.info, "injected": True, "base_index": selection.index})
