"""The ``oracle`` selector: the environment's ground-truth answer (privileged).

It reads the oracle's ranked acceptable removals from the :class:`~unveiler.sim.env.ClutterEnv`
it is built with (``make_selector("oracle", env=env)``; it declares ``needs_env``), so it only
works on that environment's current observation. It measures the executor's error on its own
(eps_exec: the executor's failures given an acceptable object) and is the stronger
demonstration teacher. The ground truth itself is computed on the simulator's side
(:mod:`unveiler.sim.oracle`, run by the environment); this module only reads it through the
:class:`GroundTruth` methods, so importing it imports no simulator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Protocol

import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.types import Observation, Selection


class OracleAnswer(Protocol):
    """What the selector reads of the oracle's labels (:class:`unveiler.sim.oracle.OracleLabels`)."""

    @property
    def removals_needed(self) -> Mapping[int, int]: ...


class GroundTruth(Protocol):
    """The privileged view of a simulated scene that the oracle selector reads (a ClutterEnv)."""

    @property
    def current_observation(self) -> Observation | None: ...

    def acceptable_masks(self) -> list[int]: ...

    def mask_bodies(self) -> Sequence[tuple[int, ...]]: ...

    def oracle_labels(self) -> Any: ...


@register_selector("oracle")
class OracleSelector:
    """Removes the oracle's best-ranked acceptable object.

    ``probs`` spread over the acceptable masks in proportion to exp(-removals still needed),
    zero elsewhere; ``index`` is the best ranked. When no acceptable object is visible (the
    oracle's choice lies under a segmentation error) it falls back to the target when visible,
    else to the largest mask, and says so in ``info["rule"]``.
    """

    needs_env: ClassVar[bool] = True

    def __init__(self, env: GroundTruth) -> None:
        if not all(hasattr(env, a) for a in ("acceptable_masks", "mask_bodies", "current_observation")):
            raise TypeError(f"the oracle selector needs a ClutterEnv (with acceptable_masks()), got {type(env).__name__}")
        self.env = env

    def select(self, obs: Observation) -> Selection:
        current = self.env.current_observation
        if obs is not current and obs != current:
            raise ValueError("the oracle selector only answers for its environment's current observation")
        ranked = self.env.acceptable_masks()
        n = obs.n_objects
        if not ranked:
            index = obs.target_index if obs.target_index is not None else int(np.argmax(obs.masks.reshape(n, -1).sum(axis=1)))
            probs = np.zeros(n)
            probs[index] = 1.0
            return Selection(probs, index, info={"rule": "fallback_no_acceptable_visible", "privileged": True})
        labels: OracleAnswer = self.env.oracle_labels()
        groups = self.env.mask_bodies()
        needed = np.array([min(labels.removals_needed.get(b, 99) for b in groups[i]) for i in ranked], dtype=np.float64)
        weights = np.exp(-(needed - needed.min()))
        probs = np.zeros(n)
        probs[ranked] = weights / weights.sum()
        return Selection(probs, ranked[0], info={"rule": "oracle", "privileged": True, "acceptable": list(ranked)})
