"""Episode memory of the starts an executor already tried on a scene that has not changed since.

A deterministic executor that picks a push-grasp which collides (the primitive aborts) or
misses without moving anything sees the same heightmap next step and picks the same action
again, until the step cap: measured in simulation, that loop was every failed episode of the
learned decoder on 6-9 and 9-12-object scenes. The executor knows nothing of outcomes, but
it can see that the scene is the one it last planned on: then its last choice evidently did
not work, and the starts near it (same rotation bin, within ``radius_px``) are vetoed until
the scene changes. The veto does not depend on the object: the same start and rotation are
the same gripper motion whichever object it was meant for.
"""

from __future__ import annotations

import numpy as np

from unveiler.core.types import Observation, PushGrasp


class TriedStarts:
    """Starts tried on the current, unchanged scene.

    Args:
        radius_px: pixels (L-inf) around a tried start that are vetoed in its bin.
        height_tolerance: metres a cell may change and still count as unchanged (simulation
            settling, sensor noise).
        changed_fraction: fraction of cells allowed beyond the tolerance for the scene to
            still count as unchanged (an aborted descent may nudge an edge). A different
            number of objects is always a changed scene.
    """

    def __init__(self, radius_px: int = 2, height_tolerance: float = 0.005, changed_fraction: float = 0.01) -> None:
        if radius_px < 0:
            raise ValueError(f"radius_px must be >= 0, got {radius_px}")
        if not height_tolerance > 0:
            raise ValueError(f"height_tolerance must be positive metres, got {height_tolerance}")
        if not 0 <= changed_fraction < 1:
            raise ValueError(f"changed_fraction must lie in [0, 1), got {changed_fraction}")
        self.radius_px = int(radius_px)
        self.height_tolerance = float(height_tolerance)
        self.changed_fraction = float(changed_fraction)
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self._last_obs: Observation | None = None
        self._last_start: tuple[int, int, int] | None = None
        self._tried: list[tuple[int, int, int]] = []

    def _unchanged(self, obs: Observation) -> bool:
        last = self._last_obs
        if last is None or last.shape != obs.shape or last.n_objects != obs.n_objects:
            return False
        changed = np.abs(obs.heightmap - last.heightmap) > self.height_tolerance
        return float(changed.mean()) <= self.changed_fraction

    def veto(self, obs: Observation, score_maps: np.ndarray) -> tuple[np.ndarray, int]:
        """(16, H, W) score maps with the tried starts' neighbourhoods at -inf, and how many
        tried starts there are.

        A new observation object starts a new step: if its scene is the one the last choice
        was made on, that choice joins the tried starts; if the scene changed, they are
        forgotten. Several calls with the same observation object (a policy's fallback over
        objects, or the action distribution) are one step, and the last choice made counts.
        """
        if obs is not self._last_obs:
            if self._unchanged(obs):
                if self._last_start is not None:
                    self._tried.append(self._last_start)
            else:
                self._tried = []
            self._last_obs, self._last_start = obs, None
        if not self._tried:
            return score_maps, 0
        maps = score_maps.copy()
        r = self.radius_px
        for k, row, col in self._tried:
            maps[k, max(0, row - r) : row + r + 1, max(0, col - r) : col + r + 1] = -np.inf
        return maps, len(self._tried)

    def remember(self, obs: Observation, grasp: PushGrasp | None) -> None:
        """The executor chose ``grasp`` (None: no valid action) on ``obs``, after :meth:`veto`."""
        if obs is not self._last_obs:
            raise ValueError("remember() must follow veto() on the same observation")
        if grasp is not None and grasp.pixel is not None and grasp.rotation_bin is not None:
            self._last_start = (int(grasp.rotation_bin), int(grasp.pixel[0]), int(grasp.pixel[1]))
