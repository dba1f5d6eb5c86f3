"""The paper's obstacle-selection heuristic (Algorithm 1) as a full distribution.

What Algorithm 1 leaves out, made explicit here:

1. **Distances.** ``d_edge[i]`` is the distance from object i's mask centroid to the nearest
   workspace boundary (the heightmap covers the workspace exactly, so the nearest heightmap
   edge). ``d_target[i]`` is the distance from centroid i to the target's centroid, or to
   ``obs.target_prior_px`` when the target is not visible. Both in pixels.
2. **Normalisation.** Each distance is min-max normalised over the candidates,
   ``(d - min) / (max - min)``; when all candidates have the same distance it is 0 for all.
3. **Score and order.** ``s[i] = d_edge_n[i] + d_target_n[i]`` for every candidate; the lowest
   score is removed first (peripheral and close to the target). Candidates are all objects
   but the target (all objects when the target is hidden).
4. **Grasp the target directly** when it is visible and any of:
   (a) ``N <= 3`` (Algorithm 1's line 1);
   (b) the target is the object nearest the workspace boundary (its ``d_edge`` is no larger than
       any other object's), the authors' code's rule: nothing lies between it and the edge;
   (c) the target is isolated: no other mask comes within ``clearance_px`` of it, so the
       gripper's fingers fit around it.
   The selection's ``info["rule"]`` says which rule fired.
5. **Distribution.** ``probs = softmax(-s / temperature)`` over the candidates, 0 for
   non-candidates; when the target is grasped directly the distribution is one-hot on it.
   Its argmax is Algorithm 1's first choice. Temperature 0.1 (scores lie in [0, 2]) makes a
   0.1 score gap a factor e in probability.
6. **Ties.** Equal scores are broken by the raw target distance, then the raw edge distance,
   then the object's index (the last only when two objects coincide).
"""

from __future__ import annotations

import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import integer, positive_number
from unveiler.perception.masks import boundary_distance, mask_centroids
from unveiler.selectors.common import one_hot, softmin, target_isolated


def min_max(values: np.ndarray) -> np.ndarray:
    """Values rescaled to [0, 1] over the vector; all zeros when they are all equal."""
    values = np.asarray(values, dtype=np.float64)
    span = values.max() - values.min() if values.size else 0.0
    return np.zeros_like(values) if span <= 1e-12 else (values - values.min()) / span


@register_selector("heuristic")
class HeuristicSelector:
    """Algorithm 1: remove peripheral objects close to the target first (rules in the module docstring).

    Args:
        temperature: softmax temperature over negative scores (> 0).
        direct_grasp_max_objects: rule (a)'s N threshold (the paper's 3).
        clearance_px: rule (c)'s free margin around the target in pixels (6 px = 3 cm at 5 mm,
            a finger's thickness plus slack); 0 disables rule (c).
    """

    def __init__(self, temperature: float = 0.1, direct_grasp_max_objects: int = 3, clearance_px: int = 6) -> None:
        self.temperature = positive_number("temperature", temperature)
        self.direct_grasp_max_objects = integer("direct_grasp_max_objects", direct_grasp_max_objects, minimum=1)
        self.clearance_px = integer("clearance_px", clearance_px, minimum=0)

    def _direct_rule(self, obs: Observation, d_edge: np.ndarray) -> str | None:
        t = obs.target_index
        if t is None:
            return None
        if obs.n_objects <= self.direct_grasp_max_objects:
            return "few_objects"
        others = np.delete(d_edge, t)
        if d_edge[t] <= others.min():
            return "target_nearest_edge"
        if self.clearance_px > 0 and target_isolated(obs, self.clearance_px):
            return "target_isolated"
        return None

    def select(self, obs: Observation) -> Selection:
        n = obs.n_objects
        centroids = mask_centroids(obs.masks)
        d_edge = boundary_distance(centroids, obs.shape)
        t = obs.target_index
        rule = self._direct_rule(obs, d_edge)
        if rule is not None and t is not None:  # a direct rule applies only to a visible target
            probs = one_hot(n, t)
            scores = np.full(n, np.inf)
            scores[t] = 0.0
            return Selection(probs=probs, index=t, scores=scores, info={"rule": rule})

        anchor = centroids[t] if t is not None else np.asarray(obs.target_prior_px, dtype=np.float64)
        d_target = np.linalg.norm(centroids - anchor, axis=1)
        candidates = np.array([i for i in range(n) if i != t])
        scores = np.full(n, np.inf)
        scores[candidates] = min_max(d_edge[candidates]) + min_max(d_target[candidates])
        probs = softmin(scores, candidates, self.temperature)
        # lexsort sorts by its last key first: score, then target distance, then edge distance, then index.
        order = candidates[np.lexsort((candidates, d_edge[candidates], d_target[candidates], scores[candidates]))]
        rule = "score" if t is not None else "score_hidden_target"
        return Selection(probs=probs, index=int(order[0]), scores=scores, info={"rule": rule, "order": order.tolist()})
