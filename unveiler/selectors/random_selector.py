"""The ``random`` selector: a uniformly random visible object (the target included)."""

from __future__ import annotations

import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.seeding import observation_rng
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import integer


@register_selector("random")
class RandomSelector:
    """Uniform over the N visible objects.

    The draw is a function of ``seed`` and the observation (its heightmap and masks), not of
    how many draws came before, so an evaluation gives the same picks whatever order or process
    its episodes run in.
    """

    def __init__(self, seed: int = 0) -> None:
        self.seed = integer("seed", seed, minimum=0)

    def select(self, obs: Observation) -> Selection:
        rng = observation_rng(self.seed, obs)
        n = obs.n_objects
        return Selection(probs=np.full(n, 1.0 / n), index=int(rng.integers(n)), info={"rule": "uniform"})
