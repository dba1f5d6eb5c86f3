"""The ``target`` selector: the paper's "No SRE" ablation (Table III), the executor sent for the
target at every step, with no object selection in front of it."""

from __future__ import annotations

import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.types import Observation, Selection
from unveiler.selectors.common import one_hot


@register_selector("target")
class TargetSelector:
    """Always the target: its mask when it is visible; when it is hidden, the object on top of
    where it is (the mask under ``target_prior_px``, else the mask with the pixel nearest to it,
    ties to the lower index), since that is what a push-grasp aimed at the target would meet."""

    def select(self, obs: Observation) -> Selection:
        n, t = obs.n_objects, obs.target_index
        if t is not None:
            return Selection(probs=one_hot(n, t), index=t, info={"rule": "target"})
        r, c = (int(round(v)) for v in obs.target_prior_px)
        r, c = min(max(r, 0), obs.shape[0] - 1), min(max(c, 0), obs.shape[1] - 1)
        rows, cols = np.indices(obs.shape)
        squared = (rows - r) ** 2 + (cols - c) ** 2
        distance = np.array([squared[m].min() for m in obs.masks], dtype=np.float64)
        index = int(np.argmin(distance))
        return Selection(
            probs=one_hot(n, index), index=index, scores=distance, info={"rule": "over_hidden_target" if distance[index] == 0 else "nearest_to_hidden_target"}
        )
