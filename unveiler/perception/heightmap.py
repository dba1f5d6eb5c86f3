"""Point clouds to heightmaps (highest point per cell) and heightmap normalisation for networks.

The same functions serve a real RGB-D camera and the simulator's cameras: several views are
back-projected with :func:`~unveiler.perception.camera.depth_to_points` and fused here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, depth_to_points

NO_LABEL = -1
"""Label-map value of a cell no labelled point fell into."""

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class FusedHeightmap:
    """The result of fusing point clouds over a workspace.

    Attributes:
        heightmap: (H, W) float32 height above the table (z - zmin, at least 0) in metres; 0
            where no point fell.
        color: (H, W, 3) uint8 colour of the highest point per cell; 0 where none.
        labels: (H, W) int32 label of the highest point per cell; ``NO_LABEL`` where none.
        observed: (H, W) bool, True where at least one point fell into the cell.
    """

    heightmap: np.ndarray
    color: np.ndarray
    labels: np.ndarray
    observed: np.ndarray


@dataclass(frozen=True)
class CameraView:
    """One RGB-D frame: depth (H, W) metres, optional colour (H, W, 3) uint8 and per-pixel
    labels (H, W) int (e.g. a simulator's segmentation), with the camera that took it."""

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    pose: np.ndarray
    color: np.ndarray | None = None
    labels: np.ndarray | None = None


def heightmap_from_points(
    points: np.ndarray,
    workspace: Workspace,
    colors: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    below_table_tolerance: float = 0.01,
) -> FusedHeightmap:
    """Project world points into the workspace grid, keeping the highest point per cell.

    Args:
        points: (M, 3) world (x, y, z) in metres. Points outside the workspace box (x, y or z
            out of bounds) are ignored.
        workspace: bounds and pixel size of the grid (DESIGN section 3 layout).
        colors: optional (M, 3) uint8 colour per point.
        labels: optional (M,) integer label per point (>= 0).
        below_table_tolerance: points up to this many metres below zmin still count (as
            height 0): depth noise puts half of the table's points just below its plane.
    Returns:
        A :class:`FusedHeightmap`; ties in height keep the point that comes last in ``points``.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PerceptionError(f"points must have shape (M, 3), got {points.shape}")
    m = points.shape[0]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (m, 3) or colors.dtype != np.uint8:
            raise PerceptionError(f"colors must be ({m}, 3) uint8, got {colors.shape} {colors.dtype}")
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != (m,) or labels.dtype.kind not in "iu":
            raise PerceptionError(f"labels must be ({m},) integers, got {labels.shape} {labels.dtype}")

    h, w = workspace.shape
    b = workspace.bounds
    pts = points.astype(np.float64)
    inside = (
        np.all(np.isfinite(pts), axis=1)
        & (pts[:, 0] >= b[0, 0])
        & (pts[:, 0] < b[0, 1])
        & (pts[:, 1] > b[1, 0])
        & (pts[:, 1] <= b[1, 1])
        & (pts[:, 2] >= b[2, 0] - below_table_tolerance)
        & (pts[:, 2] <= b[2, 1])
    )
    keep = np.flatnonzero(inside)
    pixel = workspace.world_to_pixel(pts[keep, :2])
    # Floating-point rounding at the max edges can give index H or W; clip those into the grid.
    rows = np.clip(pixel[:, 0], 0, h - 1)
    cols = np.clip(pixel[:, 1], 0, w - 1)
    cell = rows * w + cols
    z = pts[keep, 2]
    # Highest point per cell without relying on numpy's unspecified order of duplicate writes:
    # sort by (cell, z, input order) and keep the last entry of each cell's run. One stable
    # argsort of cell + z-fraction in [0, 1) does it (float64 keeps ~1e-12 m of z resolution).
    z_low = b[2, 0] - below_table_tolerance
    order = np.argsort(cell + (z - z_low) / (b[2, 1] - z_low + 1e-6), kind="stable")
    sorted_cell = cell[order]
    last = order[np.r_[sorted_cell[1:] != sorted_cell[:-1], True]] if keep.size else order
    winners = keep[last]
    winner_cells = cell[last]

    heightmap = np.zeros(h * w, dtype=np.float32)
    heightmap[winner_cells] = np.maximum(pts[winners, 2] - b[2, 0], 0.0).astype(np.float32)
    observed = np.zeros(h * w, dtype=bool)
    observed[winner_cells] = True
    color = np.zeros((h * w, 3), dtype=np.uint8)
    if colors is not None:
        color[winner_cells] = colors[winners]
    label_map = np.full(h * w, NO_LABEL, dtype=np.int32)
    if labels is not None:
        label_map[winner_cells] = labels[winners]
    return FusedHeightmap(heightmap.reshape(h, w), color.reshape(h, w, 3), label_map.reshape(h, w), observed.reshape(h, w))


def fuse_views(views: Sequence[CameraView], workspace: Workspace) -> FusedHeightmap:
    """Back-project every view and fuse all points into one heightmap (highest point per cell)."""
    if len(views) == 0:
        raise PerceptionError("fuse_views needs at least one CameraView")
    all_points, all_colors, all_labels = [], [], []
    with_color = all(v.color is not None for v in views)
    with_labels = all(v.labels is not None for v in views)
    for i, view in enumerate(views):
        points, valid = depth_to_points(view.depth, view.intrinsics, view.pose)
        all_points.append(points[valid])
        if with_color:
            color = np.asarray(view.color)
            if color.shape != (*view.depth.shape, 3) or color.dtype != np.uint8:
                raise PerceptionError(f"views[{i}].color must be {(*view.depth.shape, 3)} uint8, got {color.shape} {color.dtype}")
            all_colors.append(color[valid])
        if with_labels:
            labels = np.asarray(view.labels)
            if labels.shape != view.depth.shape or labels.dtype.kind not in "iu":
                raise PerceptionError(f"views[{i}].labels must be {view.depth.shape} integers, got {labels.shape} {labels.dtype}")
            all_labels.append(labels[valid])
    return heightmap_from_points(
        np.concatenate(all_points),
        workspace,
        colors=np.concatenate(all_colors) if with_color else None,
        labels=np.concatenate(all_labels) if with_labels else None,
    )


_NEIGHBOURS = np.ones((3, 3), np.uint8)


def _tallest_neighbour(heights: np.ndarray) -> np.ndarray:
    """(H, W) float32: the largest of each cell's 3 x 3 neighbourhood, -inf outside the map."""
    grown: np.ndarray = cv2.dilate(heights, _NEIGHBOURS, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    return grown


def unseen_regions(observed: np.ndarray, close_radius: int = 1) -> np.ndarray:
    """(H, W) bool: the cells without a point (``~observed``, (H, W) bool) that a morphological
    closing of the observed cells by a (2 r + 1)-cell square (r = ``close_radius``) leaves
    open. The closing fills the gaps at most 2 r cells wide between observed cells: a sampling
    gap (a camera whose pixels land further apart than a cell leaves rows and columns of cells
    without a point) or a dropped pixel, too narrow to hide an object; an occlusion shadow or a
    part of the workspace out of view stays. 0: every cell without a point."""
    observed = np.asarray(observed, dtype=bool)
    if close_radius <= 0 or observed.all():
        return ~observed
    kernel = np.ones((2 * close_radius + 1, 2 * close_radius + 1), np.uint8)
    # OpenCV pads a dilation with 0 and an erosion with 1: beyond the map edge nothing is
    # added, and nothing removed.
    closed = np.asarray(cv2.erode(cv2.dilate(observed.astype(np.uint8), kernel), kernel), dtype=bool)
    unknown: np.ndarray = ~(observed | closed)
    return unknown


def fill_unseen(heightmap: np.ndarray, observed: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """Heights for the cells without a point.

    A gap (a cell without a point that is not ``unknown``, see :func:`unseen_regions`) takes
    the tallest of the observed cells nearest to it: the surface it lies in. Each 8-connected
    region of ``unknown`` cells takes the tallest cell bordering it (8-neighbours, gaps
    filled): an occlusion shadow borders the object that casts it, so it reads as tall as that
    object, an upper bound of what it can hide (nothing in it rises above the ray that grazed
    the occluder's top). A region with nothing around it (nothing observed) reads 0.

    Args:
        heightmap: (H, W) heights in metres; the values of cells without a point are ignored.
        observed: (H, W) bool, True where the cell has a point.
        unknown: (H, W) bool, cells without a point that no camera saw (a subset of ~observed).
    Returns:
        (H, W) float32 metres, ``heightmap`` where observed.
    """
    heights = np.asarray(heightmap, dtype=np.float32)
    observed, unknown = np.asarray(observed, dtype=bool), np.asarray(unknown, dtype=bool)
    if heights.ndim != 2 or observed.shape != heights.shape or unknown.shape != heights.shape:
        raise PerceptionError(f"heightmap (H, W), observed and unknown of one shape expected, got {heights.shape}, {observed.shape} and {unknown.shape}")
    if np.any(unknown & observed):
        raise PerceptionError("unknown cells must be cells without a point (unknown & observed is not empty)")
    work = np.where(observed, heights, -np.inf).astype(np.float32)
    gaps = ~observed & ~unknown
    # Gaps: grown from the observed cells one ring at a time (the nearest ones, the tallest of
    # those); a gap cut off from every observed cell by unknown ones joins the regions.
    while gaps.any():
        grown = _tallest_neighbour(work)
        reached = gaps & np.isfinite(grown)
        if not reached.any():
            break
        work[reached] = grown[reached]
        gaps &= ~reached
    regions = unknown | gaps
    if regions.any():
        count, labels = cv2.connectedComponents(regions.astype(np.uint8), connectivity=8)
        border = _tallest_neighbour(work)  # regions' cells are -inf in work: only their surroundings count
        tallest = np.full(count, -np.inf, dtype=np.float32)
        np.maximum.at(tallest, labels[regions], border[regions])
        tallest[~np.isfinite(tallest)] = 0.0
        work[regions] = tallest[labels[regions]]
    result: np.ndarray = np.where(observed, heights, work).astype(np.float32)
    return result


def normalise_heightmap(heightmap: np.ndarray, max_height: float = 0.30) -> np.ndarray:
    """Heights scaled to [0, 1] by ``max_height`` metres (the workspace's z range) and clipped.

    Args:
        heightmap: (..., H, W) float heights in metres.
    Returns:
        (..., H, W) float32 in [0, 1].
    """
    if not max_height > 0:
        raise PerceptionError(f"max_height must be positive, got {max_height}")
    normalised: np.ndarray = np.clip(np.asarray(heightmap, dtype=np.float32) / np.float32(max_height), 0.0, 1.0)
    return normalised


def to_network_input(heightmap: np.ndarray, max_height: float = 0.30) -> np.ndarray:
    """A heightmap as an ImageNet-normalised 3-channel image, as the paper feeds its ResNet-18.

    The normalised height is replicated to three channels, then each channel is standardised
    with the ImageNet mean and std, so pretrained weights see inputs on the scale they expect.

    Args:
        heightmap: (..., H, W) heights in metres.
    Returns:
        (..., 3, H, W) float32.
    """
    unit = normalise_heightmap(heightmap, max_height)[..., None, :, :]
    mean = IMAGENET_MEAN.reshape(3, 1, 1)
    std = IMAGENET_STD.reshape(3, 1, 1)
    return ((unit - mean) / std).astype(np.float32)
