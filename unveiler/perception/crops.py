"""Object and target crops: the per-object inputs of the selector (the paper's 144 x 144 views).

Two layouts, because they keep different information:

- ``"frame"`` (default): the object's heights alone (everything else zeroed) in the full
  heightmap, centred in a ``size`` x ``size`` square. It keeps where the object is, which is
  what spatial reasoning about boundaries and the target needs; with the default 100 x 100
  heightmap and size 144 this is the paper's padded 144 x 144 input.
- ``"centred"``: a ``window_px`` square of the heightmap around the object's centroid, object
  only, resized to ``size`` x ``size``. It keeps the object's shape at a fixed metric scale
  and drops its position.
"""

from __future__ import annotations

import cv2
import numpy as np

from unveiler.perception.camera import PerceptionError
from unveiler.perception.masks import mask_centroids
from unveiler.perception.rotation import pad_for_rotation

DEFAULT_CROP_SIZE = 144


def _frame(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W) full-frame images centred in ``size`` x ``size`` squares (shrunk to fit when
    the square is smaller than the heightmap) -> (N, size, size) float32."""
    if size >= max(images.shape[1:]):
        return pad_for_rotation(images, size=size)[0]
    # A square smaller than the heightmap: pad to a square (unless it is one), then shrink the
    # whole frame.
    side = max(images.shape[1:])
    square = images if images.shape[1:] == (side, side) else pad_for_rotation(images, size=side)[0]
    return np.stack([cv2.resize(m, (size, size), interpolation=cv2.INTER_AREA) for m in square]).reshape(-1, size, size)


def _check(heightmap: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    heightmap = np.asarray(heightmap, dtype=np.float32)
    masks = np.asarray(masks)
    if heightmap.ndim != 2:
        raise PerceptionError(f"heightmap must be (H, W), got {heightmap.shape}")
    if masks.ndim != 3 or masks.shape[1:] != heightmap.shape or masks.dtype != np.bool_:
        raise PerceptionError(f"masks must be bool (N, {heightmap.shape[0]}, {heightmap.shape[1]}), got {masks.shape} {masks.dtype}")
    return heightmap, masks


def object_crops(
    heightmap: np.ndarray,
    masks: np.ndarray,
    size: int = DEFAULT_CROP_SIZE,
    mode: str = "frame",
    window_px: int = 48,
) -> np.ndarray:
    """One depth view per object.

    Args:
        heightmap: (H, W) float heights in metres.
        masks: (N, H, W) bool.
        size: output side in pixels (a ``"frame"`` smaller than the heightmap is shrunk to fit).
        mode: ``"frame"`` or ``"centred"`` (see the module docstring).
        window_px: side of the centred window in heightmap pixels (``"centred"`` only;
            48 px = 0.24 m at 5 mm, larger than the objects on a 0.5 m table).
    Returns:
        (N, size, size) float32 heights in metres, zero outside the object.
    """
    heightmap, masks = _check(heightmap, masks)
    if size < 1:
        raise PerceptionError(f"crop size must be positive, got {size}")
    isolated = np.where(masks, heightmap[None], np.float32(0.0))
    if mode == "frame":
        return _frame(isolated, size)
    if mode == "centred":
        if window_px < 1:
            raise PerceptionError(f"window_px must be positive, got {window_px}")
        half = window_px // 2
        padded = np.pad(isolated, ((0, 0), (half, half + 1), (half, half + 1)))
        crops = []
        for i, (r, c) in enumerate(np.rint(mask_centroids(masks)).astype(int)):
            window = padded[i, r : r + window_px, c : c + window_px]
            crops.append(window if window_px == size else cv2.resize(window, (size, size), interpolation=cv2.INTER_NEAREST))
        return np.stack(crops).astype(np.float32) if crops else np.zeros((0, size, size), np.float32)
    raise PerceptionError(f"crop mode must be 'frame' or 'centred', got {mode!r}")


def target_crop(reference: np.ndarray, size: int = DEFAULT_CROP_SIZE) -> np.ndarray:
    """The target reference (a top-down depth crop of the target alone) centred in a
    ``size`` x ``size`` square at its own scale; a reference larger than the square is shrunk
    to fit, keeping its aspect ratio.

    Returns:
        (size, size) float32 heights in metres.
    """
    reference = np.asarray(reference, dtype=np.float32)
    if reference.ndim != 2 or reference.size == 0:
        raise PerceptionError(f"target reference must be a non-empty (h, w) depth crop, got {reference.shape}")
    h, w = reference.shape
    if max(h, w) > size:
        scale = size / max(h, w)
        reference = cv2.resize(reference, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return pad_for_rotation(reference, size=size)[0]


def placed_target(reference: np.ndarray, shape: tuple[int, int], centre_px: tuple[float, float], size: int = DEFAULT_CROP_SIZE) -> np.ndarray:
    """The target reference pasted into an empty heightmap-sized frame, centred at
    ``centre_px`` (the target's approximate location), then laid out as a ``"frame"`` object
    crop. Unlike :func:`target_crop` it says where the target is, in the same frame as the
    object crops, which a hidden target's blockers can only be told from.

    Args:
        reference: (h, w) top-down heights of the target alone, at the heightmap's pixel size.
        shape: (H, W) of the heightmap.
        centre_px: (row, col) in heightmap pixels; the part of the reference outside the frame
            is dropped.
        size: output side in pixels.
    Returns:
        (size, size) float32 heights in metres.
    """
    framed: np.ndarray = _frame(paste_reference(reference, shape, centre_px)[None], size)[0]
    return framed


def paste_reference(reference: np.ndarray, shape: tuple[int, int], centre_px: tuple[float, float]) -> np.ndarray:
    """The target reference ((h, w) heights in metres) pasted into an empty (H, W) = ``shape``
    heightmap frame centred at ``centre_px`` (row, col); what falls outside is dropped.
    Returns (H, W) float32 heights in metres."""
    reference = np.asarray(reference, dtype=np.float32)
    if reference.ndim != 2 or reference.size == 0:
        raise PerceptionError(f"target reference must be a non-empty (h, w) depth crop, got {reference.shape}")
    if len(shape) != 2 or min(shape) < 1:
        raise PerceptionError(f"heightmap shape must be (H, W), got {shape}")
    h, w = reference.shape
    top = int(round(float(centre_px[0]) - (h - 1) / 2))
    left = int(round(float(centre_px[1]) - (w - 1) / 2))
    frame = np.zeros(shape, dtype=np.float32)
    r0, c0 = max(0, top), max(0, left)
    r1, c1 = min(shape[0], top + h), min(shape[1], left + w)
    if r1 > r0 and c1 > c0:
        frame[r0:r1, c0:c1] = reference[r0 - top : r1 - top, c0 - left : c1 - left]
    return frame
