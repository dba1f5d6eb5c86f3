"""From the simulated world to an :class:`~unveiler.core.types.Observation`.

Cameras render, :mod:`unveiler.perception` fuses the views into the heightmap (the code a
real camera uses), the simulator's segmentation gives the masks in the heightmap frame.
:func:`degrade_masks` models the paper's segmentation mismatch; :func:`segmented_observation`
replaces the simulator's masks and target index by a segmenter's and a target matcher's, as on
a real robot (perception in the loop).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.types import Observation
from unveiler.perception import FusedHeightmap, dilate_mask, fuse_views, masks_from_labels
from unveiler.perception.segmentation import segment_fused, segmentation_input
from unveiler.perception.target_matching import resolve_target
from unveiler.sim.cameras import SimCamera
from unveiler.sim.world import World

if TYPE_CHECKING:
    from unveiler.perception.segmentation import Segmenter
    from unveiler.perception.target_matching import TargetMatcher

MIN_MASK_AREA = 4
"""Cells a visible object needs to get a mask (a sliver is not a graspable object)."""


@dataclass(frozen=True)
class MaskDegradation:
    """Probabilities, per step, of segmentation errors (all 0 = the simulator's true masks).

    Attributes:
        merge: for each pair of touching masks, the chance they come out as one.
        split: for each mask, the chance it comes out as two halves (cut across its long axis).
        drop: for each mask, the chance it is missing.
    """

    merge: float = 0.0
    split: float = 0.0
    drop: float = 0.0

    def __post_init__(self) -> None:
        for name in ("merge", "split", "drop"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"MaskDegradation.{name} must be a probability in [0, 1], got {getattr(self, name)}")

    @property
    def active(self) -> bool:
        return self.merge > 0 or self.split > 0 or self.drop > 0


def degrade_masks(masks: np.ndarray, bodies: Sequence[int], degradation: MaskDegradation, rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Seeded merges, splits and drops of (N, H, W) masks.

    Returns the new masks and, for each, the tuple of bodies it covers (a merge covers two; a
    split half covers its one body). Drops come first, then merges, then splits.
    """
    groups: list[tuple[int, ...]] = [(b,) for b in bodies]
    current = [m for m in masks]
    keep = [i for i in range(len(current)) if rng.random() >= degradation.drop]
    if not keep and current:  # never drop everything: an empty scene is not a segmentation error
        keep = [int(rng.integers(len(current)))]
    current, groups = [current[i] for i in keep], [groups[i] for i in keep]
    i = 0
    while i < len(current):
        grown = dilate_mask(current[i], 1)
        for j in range(i + 1, len(current)):
            if np.any(grown & current[j]) and rng.random() < degradation.merge:
                current[i] = current[i] | current[j]
                groups[i] = groups[i] + groups[j]
                del current[j], groups[j]
                break
        else:
            i += 1
    result, result_groups = [], []
    for mask, group in zip(current, groups):
        if mask.sum() >= 2 * MIN_MASK_AREA and rng.random() < degradation.split:
            rows, cols = np.nonzero(mask)
            pts = np.stack([rows, cols], 1).astype(np.float64)
            centred = pts - pts.mean(0)
            axis = np.linalg.svd(centred, full_matrices=False)[2][0]  # long axis; cut across it
            side = centred @ axis > 0
            for half in (side, ~side):
                part = np.zeros_like(mask)
                part[rows[half], cols[half]] = True
                result.append(part)
                result_groups.append(group)
        else:
            result.append(mask)
            result_groups.append(group)
    return np.array(result, dtype=bool).reshape(-1, *masks.shape[1:]), result_groups


def render_heightmap(world: World, cameras: Sequence[SimCamera], workspace: Workspace) -> FusedHeightmap:
    """Fuse every camera's view (labels = body ids of objects, -1 elsewhere)."""
    bodies = set(world.objects)
    return fuse_views([camera.view(world, bodies) for camera in cameras], workspace)


def _observation(
    fused: FusedHeightmap, masks: np.ndarray, target_index: int | None, target_reference: np.ndarray, target_prior_px: tuple[float, float], workspace: Workspace
) -> Observation:
    """The Observation of a fused heightmap with these masks and target (both mask sources)."""
    return Observation(
        heightmap=fused.heightmap,
        masks=masks,
        target_reference=target_reference,
        target_prior_px=target_prior_px,
        target_index=target_index,
        color=fused.color,
        pixel_size=workspace.pixel_size,
        bounds=workspace.bounds,
    )


def observation_from_world(
    fused: FusedHeightmap,
    target_body: int,
    target_reference: np.ndarray,
    target_prior_px: tuple[float, float],
    workspace: Workspace,
    degradation: MaskDegradation | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[Observation | None, list[tuple[int, ...]]]:
    """The observation of a fused heightmap, and for each mask the bodies it covers.

    The target index is the mask that covers the target body (the largest such mask after a
    split). Returns (None, []) when no object is visible at all.
    """
    masks, labels = masks_from_labels(fused.labels, min_area=MIN_MASK_AREA)
    groups: list[tuple[int, ...]] = [(int(b),) for b in labels]
    if degradation is not None and degradation.active:
        if rng is None:
            raise ValueError("degraded masks need an rng")
        masks, groups = degrade_masks(masks, [int(b) for b in labels], degradation, rng)
    if len(masks) == 0:
        return None, []
    candidates = [i for i, g in enumerate(groups) if target_body in g]
    target_index = max(candidates, key=lambda i: int(masks[i].sum())) if candidates else None
    return _observation(fused, masks, target_index, target_reference, target_prior_px, workspace), groups


GROUP_SHARE = 0.5
"""A body belongs to a segmented mask when at least this share of the body's visible cells, or
of the mask's cells, is the other's (:func:`mask_groups`)."""


def mask_groups(masks: np.ndarray, body_labels: np.ndarray) -> list[tuple[int, ...]]:
    """For each of the (N, H, W) masks, the simulator bodies it covers: those with at least
    :data:`GROUP_SHARE` of their visible cells inside it (a merged mask covers both objects),
    or making up at least that share of it (a piece of a split object covers that object).
    ``body_labels`` is the (H, W) body id of each cell (negative: no object). A mask over no
    object (a false detection) covers none: ``()``."""
    bodies, areas = np.unique(body_labels[body_labels >= 0], return_counts=True)
    groups = []
    for mask in masks:
        inside = body_labels[mask]
        hit, counts = np.unique(inside[inside >= 0], return_counts=True)
        size = max(int(mask.sum()), 1)
        chosen = [int(b) for b, n in zip(hit, counts) if n >= GROUP_SHARE * areas[np.searchsorted(bodies, b)] or n >= GROUP_SHARE * size]
        groups.append(tuple(chosen))
    return groups


def segmented_observation(
    fused: FusedHeightmap,
    target_reference: np.ndarray,
    target_prior_px: tuple[float, float],
    workspace: Workspace,
    segmenter: Segmenter,
    matcher: TargetMatcher,
) -> tuple[Observation | None, list[tuple[int, ...]]]:
    """The observation a robot's own perception makes of a fused heightmap: the segmenter's
    masks (:func:`~unveiler.perception.segmentation.segment_fused`: from the heightmap and
    colour; cells no camera saw are left out) and the target from
    the reference and the prior, matched so that a split, merged or unsegmented target comes
    out as one mask (:func:`~unveiler.perception.target_matching.resolve_target`), with, for each mask, the bodies it covers
    (:func:`mask_groups`, for the oracle's labels and the outcomes). (None, []) when the
    segmenter finds nothing."""
    masks = segment_fused(segmenter, fused)
    if len(masks) == 0:
        return None, []
    heights, _ = segmentation_input(fused.heightmap, fused.observed)  # what the segmenter read, as on the robot
    masks, target_index = resolve_target(matcher, heights, masks, target_reference, target_prior_px)
    return _observation(fused, masks, target_index, target_reference, target_prior_px, workspace), mask_groups(masks, fused.labels)


def instance_labels(fused: FusedHeightmap) -> np.ndarray:
    """(H, W) int16: 0 where no object is seen, 1..K for the visible instances of at least
    :data:`MIN_MASK_AREA` cells (in body-id order), -1 for object cells of smaller ones."""
    body_map = fused.labels
    out = np.zeros(body_map.shape, np.int16)
    out[body_map >= 0] = -1
    values, counts = np.unique(body_map[body_map >= 0], return_counts=True)
    for k, body in enumerate(values[counts >= MIN_MASK_AREA]):
        out[body_map == body] = k + 1
    return out
