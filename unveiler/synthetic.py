"""Synthetic tabletop scenes rendered straight into the heightmap (no simulator).

Boxes and cylinders with a yaw, optionally resting on top of each other, rendered as a
heightmap (highest surface wins) with per-cell labels. The demo and the tests use them to get
observations whose right answers are known; the physics simulator lives in ``unveiler.sim``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.types import Observation
from unveiler.perception.heightmap import NO_LABEL
from unveiler.perception.masks import mask_bboxes, mask_centroids, masks_from_labels

KINDS = ("box", "cylinder")


@dataclass(frozen=True)
class SyntheticObject:
    """A box or an upright cylinder.

    Attributes:
        kind: ``"box"`` or ``"cylinder"``.
        center: (x, y) of the footprint centre in metres, world frame.
        size: (length along the yawed x axis, width along the yawed y axis) in metres; a
            cylinder uses ``size[0]`` as its diameter.
        height: vertical extent in metres.
        yaw: rotation about +z in radians.
        base: height of the bottom face above the table (non-zero when resting on another object).
    """

    kind: str
    center: tuple[float, float]
    size: tuple[float, float]
    height: float
    yaw: float = 0.0
    base: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if min(self.size) <= 0 or self.height <= 0 or self.base < 0:
            raise ValueError(f"size and height must be positive and base >= 0, got size {self.size}, height {self.height}, base {self.base}")

    @property
    def top(self) -> float:
        return self.base + self.height

    def footprint(self, workspace: Workspace) -> np.ndarray:
        """(H, W) bool: heightmap cells whose centre lies inside the object's footprint."""
        h, w = workspace.shape
        rows, cols = np.indices((h, w))
        xy = workspace.pixel_to_world(np.stack([rows, cols], axis=-1)) - np.asarray(self.center)
        cos, sin = math.cos(self.yaw), math.sin(self.yaw)
        u = cos * xy[..., 0] + sin * xy[..., 1]
        v = -sin * xy[..., 0] + cos * xy[..., 1]
        if self.kind == "cylinder":
            return u * u + v * v <= (self.size[0] / 2) ** 2
        return (np.abs(u) <= self.size[0] / 2) & (np.abs(v) <= self.size[1] / 2)


def render(objects: Sequence[SyntheticObject], workspace: Workspace) -> tuple[np.ndarray, np.ndarray]:
    """Top-down render: (H, W) float32 heights in metres and (H, W) int32 labels (object
    index, ``NO_LABEL`` for the table); where footprints overlap the highest top wins."""
    heightmap = np.zeros(workspace.shape, dtype=np.float32)
    labels = np.full(workspace.shape, NO_LABEL, dtype=np.int32)
    for i, obj in enumerate(objects):
        cover = obj.footprint(workspace) & (obj.top > heightmap)
        heightmap[cover] = obj.top
        labels[cover] = i
    return heightmap, labels


def reference_crop(obj: SyntheticObject, workspace: Workspace, margin_px: int = 2) -> np.ndarray:
    """(h, w) float32 top-down depth crop of ``obj`` alone, resting on the table."""
    alone = SyntheticObject(obj.kind, obj.center, obj.size, obj.height, obj.yaw, base=0.0)
    footprint = alone.footprint(workspace)
    if not footprint.any():
        raise ValueError(f"object at {obj.center} has no footprint inside the workspace")
    r0, c0, r1, c1 = mask_bboxes(footprint)[0]
    heights = np.where(footprint, np.float32(alone.height), np.float32(0.0))
    return np.pad(heights[r0:r1, c0:c1], margin_px).astype(np.float32)


def observe(
    objects: Sequence[SyntheticObject],
    target: int,
    workspace: Workspace | None = None,
    min_visible_px: int = 1,
) -> Observation:
    """The :class:`Observation` of a synthetic scene with ground-truth masks.

    Objects with fewer than ``min_visible_px`` visible cells are not visible; the target prior
    is the centre of the target's footprint (where it would be seen alone).
    """
    workspace = workspace or Workspace()
    if not 0 <= target < len(objects):
        raise ValueError(f"target must index one of the {len(objects)} objects, got {target}")
    heightmap, labels = render(objects, workspace)
    masks, ids = masks_from_labels(labels, min_area=min_visible_px)
    if len(ids) == 0:
        raise ValueError("no object is visible in this scene")
    visible = np.flatnonzero(ids == target)
    prior = mask_centroids(objects[target].footprint(workspace))[0]
    return Observation(
        heightmap=heightmap,
        masks=masks,
        target_reference=reference_crop(objects[target], workspace),
        target_prior_px=(float(prior[0]), float(prior[1])),
        target_index=int(visible[0]) if visible.size else None,
        pixel_size=workspace.pixel_size,
        bounds=workspace.bounds,
    )


def random_scene(
    rng: np.random.Generator,
    n_objects: int = 8,
    hidden_target: bool = False,
    spread: float = 0.05,
    workspace: Workspace | None = None,
    max_tries: int = 2000,
) -> tuple[list[SyntheticObject], int]:
    """A cluttered pile: ``n_objects`` boxes and cylinders packed around the table centre.

    Footprints do not overlap (a 4 mm gap between them, so masks stay separate). With
    ``hidden_target`` one more flat box is laid on top of the target, covering it entirely, so
    the target is not visible from above.

    Args:
        rng: the source of randomness.
        n_objects: objects on the table (the cover, when there is one, comes in addition).
        spread: standard deviation in metres of the objects' distance from the centre.
    Returns:
        the objects and the index of the target.
    """
    workspace = workspace or Workspace()
    if n_objects < 1:
        raise ValueError(f"n_objects must be >= 1, got {n_objects}")
    # Keep the pile well inside the table: centres within 0.15 m of the centre on a 0.5 m table.
    half = float(min(workspace.bounds[0, 1] - workspace.bounds[0, 0], workspace.bounds[1, 1] - workspace.bounds[1, 0])) * 0.3
    objects: list[SyntheticObject] = []
    occupied = np.zeros(workspace.shape, dtype=bool)
    gap = max(1, round(0.004 / workspace.pixel_size))
    for _ in range(max_tries):
        if len(objects) == n_objects:
            break
        kind = KINDS[int(rng.integers(2))]
        size = (float(rng.uniform(0.03, 0.07)), float(rng.uniform(0.03, 0.07)))
        if kind == "cylinder":
            size = (size[0], size[0])
        center = np.clip(rng.normal(0.0, spread, size=2), -half, half)
        candidate = SyntheticObject(kind, (float(center[0]), float(center[1])), size, float(rng.uniform(0.03, 0.08)), float(rng.uniform(0, math.pi)))
        footprint = candidate.footprint(workspace)
        grown = np.zeros_like(footprint)
        rows, cols = np.nonzero(footprint)
        if rows.size == 0:
            continue
        grown[max(0, rows.min() - gap) : rows.max() + gap + 1, max(0, cols.min() - gap) : cols.max() + gap + 1] = True
        if np.any(grown & occupied):
            continue
        objects.append(candidate)
        occupied |= footprint
    if len(objects) < n_objects:
        raise RuntimeError(f"could not place {n_objects} objects without overlap in {max_tries} tries; lower n_objects or raise spread")
    target = int(rng.integers(n_objects))
    if hidden_target:
        t = objects[target]
        extent = max(t.size) + 0.012  # covers the target's footprint and still fits the gripper
        objects.append(SyntheticObject("box", t.center, (extent, extent), 0.01, t.yaw, base=t.top))
    return objects, target
