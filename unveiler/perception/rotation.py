"""Padding and rotation of heightmaps by rotation bin, and the inverse for score maps.

Convention (DESIGN section 3): bin k means a push direction theta_k = k * pi / 8,
counter-clockwise about +z from +x. :func:`rotate_to_bin` turns an image so that theta_k points
along +col (world +x) in the result; a network or planner that scores pushes along +col in that
frame scores pushes along theta_k, and :func:`rotate_from_bin` maps its scores back. Rows grow
toward -y, so counter-clockwise on screen is counter-clockwise about +z: rotating the image
content by -theta_k brings theta_k onto +x.

We use OpenCV's warpAffine rather than writing resampling by hand: it is fast on a CPU and
rotates about the exact array centre, so multiples of 90 degrees are exact permutations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from unveiler.core.geometry import N_ROTATIONS, bin_angle
from unveiler.perception.camera import PerceptionError

_INTERPOLATION = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR}


def padded_size(shape: tuple[int, int], multiple: int = 16) -> int:
    """Side of the square that holds an (H, W) map under any rotation: the diagonal, rounded
    up to ``multiple`` (144 for the default 100 x 100 heightmap, the paper's input size)."""
    h, w = shape
    side = max(math.ceil(math.hypot(h, w)), h, w)
    return int(math.ceil(side / multiple) * multiple)


@dataclass(frozen=True)
class Padding:
    """Where the original (H, W) map sits inside the padded (P, P) square."""

    top: int
    left: int
    shape: tuple[int, int]
    size: int

    def crop(self, padded: np.ndarray) -> np.ndarray:
        """(..., H, W) view of the original region of (..., P, P) arrays."""
        if padded.shape[-2:] != (self.size, self.size):
            raise PerceptionError(f"expected (..., {self.size}, {self.size}) arrays, got {padded.shape}")
        h, w = self.shape
        return padded[..., self.top : self.top + h, self.left : self.left + w]


def pad_for_rotation(image: np.ndarray, size: int | None = None, fill: float = 0.0) -> tuple[np.ndarray, Padding]:
    """Centre (..., H, W) arrays in a (..., P, P) square filled with ``fill``.

    Args:
        image: (..., H, W) array (heights in metres, masks, scores).
        size: side P; default :func:`padded_size` of (H, W). Must be >= H and W.
    Returns:
        the padded array (same dtype) and the :class:`Padding` that undoes it.
    """
    image = np.asarray(image)
    if image.ndim < 2:
        raise PerceptionError(f"image must have at least two axes (..., H, W), got shape {image.shape}")
    h, w = image.shape[-2:]
    size = padded_size((h, w)) if size is None else int(size)
    if size < h or size < w:
        raise PerceptionError(f"padded size {size} is smaller than the image {h} x {w}")
    top, left = (size - h) // 2, (size - w) // 2
    padded = np.full((*image.shape[:-2], size, size), fill, dtype=image.dtype)
    padded[..., top : top + h, left : left + w] = image
    return padded, Padding(top, left, (h, w), size)


def _warp(image: np.ndarray, angle_deg: float, interpolation: str, fill: float) -> np.ndarray:
    if interpolation not in _INTERPOLATION:
        raise PerceptionError(f"interpolation must be one of {sorted(_INTERPOLATION)}, got {interpolation!r}")
    image = np.asarray(image)
    if image.ndim != 2 or image.shape[0] != image.shape[1]:
        raise PerceptionError(f"rotation needs a square (P, P) image (pad it first), got {image.shape}")
    dtype = image.dtype
    work = image.astype(np.uint8) if dtype == np.bool_ else image
    if work.dtype == np.float64:
        work = work.astype(np.float32)
    p = image.shape[0]
    centre = ((p - 1) / 2.0, (p - 1) / 2.0)
    matrix = cv2.getRotationMatrix2D(centre, angle_deg, 1.0)
    out = cv2.warpAffine(work, matrix, (p, p), flags=_INTERPOLATION[interpolation], borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))
    return out.astype(dtype) if dtype != out.dtype else out


def rotate_to_bin(image: np.ndarray, rotation_bin: int, interpolation: str = "nearest", fill: float = 0.0) -> np.ndarray:
    """A (P, P) image turned so that push direction theta_k points along +col."""
    return _warp(image, -math.degrees(bin_angle(rotation_bin)), interpolation, fill)


def rotate_from_bin(image: np.ndarray, rotation_bin: int, interpolation: str = "nearest", fill: float = 0.0) -> np.ndarray:
    """The inverse of :func:`rotate_to_bin`: a (P, P) map from bin k's frame back to the heightmap frame."""
    return _warp(image, math.degrees(bin_angle(rotation_bin)), interpolation, fill)


def rotate_all_bins(image: np.ndarray, interpolation: str = "nearest", fill: float = 0.0) -> np.ndarray:
    """(16, P, P): a (P, P) image in the frame of every rotation bin (batch input for 16 rotations)."""
    return np.stack([rotate_to_bin(image, k, interpolation, fill) for k in range(N_ROTATIONS)])


def unrotate_score_maps(maps: np.ndarray, interpolation: str = "nearest", fill: float = 0.0) -> np.ndarray:
    """(16, P, P) score maps, map k in bin k's frame, back to the heightmap frame.

    Nearest-neighbour by default so that each output value is one the planner computed (and
    -inf for infeasible stays -inf); ``fill`` is the value of pixels rotated in from outside.
    """
    maps = np.asarray(maps)
    if maps.ndim != 3 or maps.shape[0] != N_ROTATIONS:
        raise PerceptionError(f"score maps must have shape ({N_ROTATIONS}, P, P), got {maps.shape}")
    return np.stack([rotate_from_bin(maps[k], k, interpolation, fill) for k in range(N_ROTATIONS)])
