"""Object masks in the heightmap frame and their geometry (centroid, area, box, edge distance).

Pixel coordinates are (row, col). A pixel (r, c) covers [r, r + 1) x [c, c + 1), so its centre
is at (r + 0.5, c + 0.5) in continuous pixel units; centroids and distances below are in those
continuous units (a centroid of (r, c) means the centre of pixel (r, c)).
"""

from __future__ import annotations

import cv2
import numpy as np

from unveiler.perception.camera import PerceptionError
from unveiler.perception.heightmap import NO_LABEL


def _check_masks(masks: np.ndarray) -> np.ndarray:
    masks = np.asarray(masks)
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3 or masks.dtype != np.bool_:
        raise PerceptionError(f"masks must be bool (N, H, W) (or one (H, W) mask), got {masks.shape} {masks.dtype}")
    return masks


def masks_from_labels(label_map: np.ndarray, min_area: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """One mask per label present in a label map.

    Args:
        label_map: (H, W) integer labels in the heightmap frame; ``NO_LABEL`` (-1) and other
            negative values are background.
        min_area: labels covering fewer pixels are dropped (a sliver at an occluder's edge is
            not a graspable object).
    Returns:
        masks: (N, H, W) bool, in increasing label order.
        labels: (N,) int64, the label of each mask.
    """
    label_map = np.asarray(label_map)
    if label_map.ndim != 2 or label_map.dtype.kind not in "iu":
        raise PerceptionError(f"label_map must be an (H, W) integer array, got {label_map.shape} {label_map.dtype}")
    values, counts = np.unique(label_map[label_map > NO_LABEL], return_counts=True)
    values = values[counts >= min_area].astype(np.int64)
    masks = label_map[None, :, :] == values[:, None, None]
    return masks, values


def mask_areas(masks: np.ndarray) -> np.ndarray:
    """(N,) int64 pixel count of each mask."""
    masks = _check_masks(masks)
    areas: np.ndarray = masks.reshape(masks.shape[0], -1).sum(axis=1)
    return areas


def mask_centroids(masks: np.ndarray) -> np.ndarray:
    """(N, 2) float64 centroid (row, col) of each mask in pixel-centre units; NaN for an empty mask."""
    masks = _check_masks(masks)
    n, h, w = masks.shape
    areas = mask_areas(masks).astype(np.float64)
    rows = masks.sum(axis=2) @ np.arange(h, dtype=np.float64)
    cols = masks.sum(axis=1) @ np.arange(w, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.stack([rows / areas, cols / areas], axis=1)


def mask_bboxes(masks: np.ndarray) -> np.ndarray:
    """(N, 4) int64 boxes (row_min, col_min, row_max, col_max), max exclusive; -1 for an empty mask."""
    masks = _check_masks(masks)
    boxes = np.full((masks.shape[0], 4), -1, dtype=np.int64)
    any_row = np.asarray(masks.any(axis=2))
    any_col = np.asarray(masks.any(axis=1))
    for i in range(masks.shape[0]):
        r = np.flatnonzero(any_row[i])
        c = np.flatnonzero(any_col[i])
        if r.size:
            boxes[i] = (r[0], c[0], r[-1] + 1, c[-1] + 1)
    return boxes


def boundary_distance(points_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Distance in pixels from (row, col) points (pixel-centre units) to the nearest heightmap
    edge, which is the workspace boundary since the heightmap covers the workspace exactly.

    Args:
        points_px: (..., 2) (row, col).
        shape: (H, W) of the heightmap.
    Returns:
        (...) float64; 0.5 for the centre of an edge pixel, negative outside the map.
    """
    p = np.asarray(points_px, dtype=np.float64)
    h, w = shape
    r, c = p[..., 0] + 0.5, p[..., 1] + 0.5
    return np.minimum(np.minimum(r, h - r), np.minimum(c, w - c))


def mask_contours(mask: np.ndarray) -> np.ndarray:
    """(K, 2) int64 (row, col) pixels on the outer boundary of one (H, W) bool mask."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise PerceptionError(f"mask must be an (H, W) bool array, got {mask.shape} {mask.dtype}")
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), dtype=np.int64)
    xy = np.concatenate([c.reshape(-1, 2) for c in contours])
    return np.unique(xy[:, ::-1].astype(np.int64), axis=0)


def dilate_mask(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """(H, W) bool: ``mask`` grown by a disc of ``radius_px`` pixels."""
    if radius_px <= 0:
        return np.asarray(mask, dtype=bool).copy()
    size = 2 * int(radius_px) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    return cv2.dilate(np.asarray(mask, dtype=np.uint8), kernel).astype(bool)
