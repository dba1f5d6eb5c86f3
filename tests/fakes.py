"""Hand-built scenes, observations and a scripted environment for the tests."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.types import ExecutionPlan, Observation, Outcome, PushGrasp, Selection

WORKSPACE = Workspace()
H, W = WORKSPACE.shape


def rect_mask(r0: int, c0: int, r1: int, c1: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    """(H, W) bool with rows r0..r1-1 and columns c0..c1-1 set."""
    mask = np.zeros(shape, dtype=bool)
    mask[r0:r1, c0:c1] = True
    return mask


def square(center: tuple[int, int], half: int = 3) -> tuple[int, int, int, int]:
    r, c = center
    return (r - half, c - half, r + half + 1, c + half + 1)


def observation_from_boxes(
    boxes: Sequence[tuple[int, int, int, int]],
    target: int | None,
    heights: Sequence[float] | None = None,
    prior: tuple[float, float] | None = None,
) -> Observation:
    """An observation whose objects are axis-aligned pixel rectangles (r0, c0, r1, c1)."""
    heights = heights if heights is not None else [0.05] * len(boxes)
    heightmap = np.zeros((H, W), dtype=np.float32)
    masks = np.zeros((len(boxes), H, W), dtype=bool)
    for i, (box, height) in enumerate(zip(boxes, heights)):
        masks[i] = rect_mask(*box)
        heightmap[masks[i]] = height
    if prior is None:
        if target is None:
            raise ValueError("a hidden target needs a prior")
        r0, c0, r1, c1 = boxes[target]
        prior = ((r0 + r1 - 1) / 2, (c0 + c1 - 1) / 2)
    return Observation(
        heightmap=heightmap,
        masks=masks,
        target_reference=np.full((8, 8), 0.05, dtype=np.float32),
        target_prior_px=prior,
        target_index=target,
    )


def valid_kwargs() -> dict[str, Any]:
    """Constructor arguments of a small valid Observation (two objects, target 0)."""
    masks = np.zeros((2, H, W), dtype=bool)
    masks[0, 10:20, 10:20] = True
    masks[1, 40:50, 40:50] = True
    heightmap = np.where(masks.any(0), 0.05, 0.0).astype(np.float32)
    return dict(
        heightmap=heightmap,
        masks=masks,
        target_reference=np.full((12, 12), 0.05, dtype=np.float32),
        target_prior_px=(15.0, 15.0),
        target_index=0,
    )


class ScriptedSelector:
    """Picks the indices of ``script`` in turn (then repeats the last)."""

    def __init__(self, script: Sequence[int]) -> None:
        self.script, self.calls, self.resets = list(script), 0, 0

    def reset(self) -> None:
        self.resets += 1

    def select(self, obs: Observation) -> Selection:
        index = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        probs = np.zeros(obs.n_objects)
        probs[index] = 1.0
        return Selection(probs=probs, index=index)


class CentroidExecutor:
    """Push-grasp at the selected mask's centroid, angle 0; no valid action for indices in ``refuse``."""

    def __init__(self, refuse: Sequence[int] = ()) -> None:
        self.refuse = set(refuse)

    def plan(self, obs: Observation, index: int) -> ExecutionPlan:
        if index in self.refuse:
            return ExecutionPlan.no_valid_action("refused by the test")
        rows, cols = np.nonzero(obs.masks[index])
        r, c = int(rows.mean()), int(cols.mean())
        x, y = obs.workspace.pixel_to_world((r, c))
        return ExecutionPlan(PushGrasp((x, y), 0.0, 0.05, pixel=(r, c), rotation_bin=0))


class ScriptedEnv:
    """A gymnasium-shaped environment replaying scripted outcomes over a fixed observation.

    ``outcomes`` are returned by successive steps; an entry that is an Exception is raised
    instead. The observation loses the removed object when an outcome removes one.
    """

    def __init__(self, obs: Observation, outcomes: Sequence[Outcome | Exception], reset_error: Exception | None = None) -> None:
        self.initial, self.outcomes, self.reset_error = obs, list(outcomes), reset_error
        self.steps: list[PushGrasp] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self.reset_error is not None:
            raise self.reset_error
        self.obs, self.t = self.initial, 0
        return None, {"observation": self.obs, "acceptable": [0]}

    def step(self, action: PushGrasp):
        self.steps.append(action)
        outcome = self.outcomes[self.t]
        self.t += 1
        if isinstance(outcome, Exception):
            raise outcome
        done = outcome is Outcome.TARGET_RETRIEVED
        return None, 1.0 if done else 0.0, done, False, {"observation": self.obs, "outcome": outcome, "acceptable": [0], "moved": {"3": 0.01}}
