"""Small pieces the rule-based selectors share."""

from __future__ import annotations

import numpy as np

from unveiler.core.types import Observation
from unveiler.perception.masks import dilate_mask


def target_isolated(obs: Observation, clearance_px: int) -> bool:
    """True when the target is visible and no other mask comes within ``clearance_px`` pixels of it."""
    t = obs.target_index
    if t is None:
        return False
    if obs.n_objects == 1:
        return True
    near = dilate_mask(obs.masks[t], clearance_px)
    others = np.delete(obs.masks, t, axis=0).any(axis=0)
    return not bool(np.any(near & others))


def softmin(costs: np.ndarray, candidates: np.ndarray, temperature: float) -> np.ndarray:
    """(N,) probabilities proportional to exp(-cost / temperature) over ``candidates``, 0 elsewhere."""
    logits = -np.asarray(costs, dtype=np.float64)[candidates] / temperature
    weights = np.exp(logits - logits.max())
    probs = np.zeros(len(costs))
    probs[candidates] = weights / weights.sum()
    return probs


def one_hot(n: int, index: int) -> np.ndarray:
    probs = np.zeros(n)
    probs[index] = 1.0
    return probs
