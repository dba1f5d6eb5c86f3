"""The ``proximity`` selector: remove the obstacle nearest the target (the classic baseline the
paper contrasts itself with: it ignores which objects are accessible)."""

from __future__ import annotations

import cv2
import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import integer, positive_number
from unveiler.perception.masks import mask_centroids
from unveiler.selectors.common import one_hot, softmin, target_isolated


@register_selector("proximity")
class ProximitySelector:
    """Nearest obstacle to the target first.

    Rules: a visible target is grasped directly when it is the only object or no other mask
    comes within ``clearance_px`` of it. Otherwise each other object's cost is the smallest
    pixel distance from its mask to the target's mask (to ``target_prior_px`` when the target is
    hidden), ties broken by centroid distance, then index; ``probs = softmax(-cost / temperature)``
    with the temperature in pixels.
    """

    def __init__(self, temperature: float = 2.0, clearance_px: int = 6) -> None:
        self.temperature = positive_number("temperature", temperature)
        self.clearance_px = integer("clearance_px", clearance_px, minimum=0)

    def select(self, obs: Observation) -> Selection:
        n, t = obs.n_objects, obs.target_index
        if t is not None and target_isolated(obs, self.clearance_px):
            return Selection(probs=one_hot(n, t), index=t, info={"rule": "target_isolated"})
        if t is not None:
            anchor_mask = obs.masks[t]
            anchor = mask_centroids(obs.masks[t])[0]
        else:
            anchor_mask = np.zeros(obs.shape, dtype=bool)
            anchor_mask[int(obs.target_prior_px[0]), int(obs.target_prior_px[1])] = True
            anchor = np.asarray(obs.target_prior_px)
        # Distance of every pixel to the anchor region (exact Euclidean, via OpenCV's transform).
        field = cv2.distanceTransform((~anchor_mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        costs = np.array([field[m].min() for m in obs.masks], dtype=np.float64)
        candidates = np.array([i for i in range(n) if i != t])
        centroid_distance = np.linalg.norm(mask_centroids(obs.masks) - anchor, axis=1)
        order = candidates[np.lexsort((candidates, centroid_distance[candidates], costs[candidates]))]
        if t is not None:
            costs[t] = np.inf  # the target is not an obstacle
        return Selection(
            probs=softmin(costs, candidates, self.temperature),
            index=int(order[0]),
            scores=costs,
            info={"rule": "nearest_to_target" if t is not None else "nearest_to_prior"},
        )
