"""Padding and rotation of heightmaps by rotation bin, and the inverse for score maps.

Convention (DESIGN section 3): bin k means a push direction theta_k = k * pi / 8,
counter-clockwise about +z from +x. :func:`rotate_to_bin` turns an image so that theta_k points
along +col (world +x) in the result; a network or planner that scores pushes along +col in that
frame scores pushes along theta_k, and :func:`rotate_from_bin` maps its scores back. Rows grow
toward -y, so counter-clockwise on screen is counter-clockwise about +z: rotating the image
content by -theta_k brings theta_k onto +x.

We use OpenCV's warpAffine rather than writing resampling by hand: it is fast on a CPU and
rotates about the exact array centre, so multiples of 90 degrees are exact permutations.

:class:`RotatedScene` holds one observation's heightmap padded and turned to every bin, built
once per observation (:func:`rotated_scene` keeps it with the observation) and shared by the
analytic planner, the decoder, the collision check and training.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import cv2
import numpy as np

from unveiler.core.geometry import N_ROTATIONS, bin_angle
from unveiler.perception.camera import PerceptionError
from unveiler.perception.heightmap import normalise_heightmap

if TYPE_CHECKING:
    from unveiler.core.types import Observation

_T = TypeVar("_T")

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


def to_bin_frame(image: np.ndarray, rotation_bin: int, fill: float = 0.0) -> np.ndarray:
    """An (H, W) map (heights, a mask) padded with ``fill`` and turned to bin ``rotation_bin``'s
    frame, nearest neighbour: (P, P), ``rotate_to_bin(pad_for_rotation(image, fill=fill)[0],
    rotation_bin, "nearest", fill)``."""
    padded, _ = pad_for_rotation(image, fill=fill)
    return rotate_to_bin(padded, rotation_bin, "nearest", fill)


def to_bin_frames(image: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """(16, P, P): :func:`to_bin_frame` of an (H, W) map for every rotation bin, map k in bin
    k's frame (padded once), e.g. an object's cells for the decoder's checks of every bin."""
    image = np.asarray(image)
    if image.dtype == np.bool_ and fill in (0.0, 1.0):
        # A mask turns as uint8 (what _warp does with it); converted once, not once per bin.
        padded, _ = pad_for_rotation(image.view(np.uint8), fill=fill)
        return np.stack([rotate_to_bin(padded, k, "nearest", fill) for k in range(N_ROTATIONS)]).view(np.bool_)
    padded, _ = pad_for_rotation(image, fill=fill)
    return np.stack([rotate_to_bin(padded, k, "nearest", fill) for k in range(N_ROTATIONS)])


# -- one observation's heightmap in every bin's frame --------------------------------------------


class RotatedScene:
    """A heightmap padded for rotation and turned to the frame of every rotation bin, each
    rotation computed once and kept: what the analytic planner, the decoder, the collision
    check and training read. Get an observation's with :func:`rotated_scene`.

    Args:
        heightmap: (H, W) heights in metres (copied as float32, read-only).

    Attributes:
        shape: (H, W).
        padding: where the heightmap sits in the (P, P) square.
        padded: (P, P) float32 metres, the heightmap padded with 0 (the table).
    """

    def __init__(self, heightmap: np.ndarray) -> None:
        heightmap = np.asarray(heightmap, dtype=np.float32)
        if heightmap.ndim != 2:
            raise PerceptionError(f"RotatedScene needs an (H, W) heightmap, got shape {heightmap.shape}")
        padded, self.padding = pad_for_rotation(heightmap)
        padded.flags.writeable = False
        self.padded = padded
        self.shape: tuple[int, int] = (int(heightmap.shape[0]), int(heightmap.shape[1]))
        self._nearest: np.ndarray | None = None
        self._linear: dict[tuple[float, int], np.ndarray] = {}
        self._memo: dict[Hashable, Any] = {}

    @property
    def nearest(self) -> np.ndarray:
        """(16, P, P) float32 metres, read-only: the heights in every bin's frame, nearest
        neighbour (``rotate_to_bin(padded, k)``), the heights the geometry tests read."""
        if self._nearest is None:
            nearest = rotate_all_bins(self.padded)
            nearest.flags.writeable = False
            self._nearest = nearest
        return self._nearest

    def normalised(self, rotation_bin: int, max_height: float) -> np.ndarray:
        """(P, P) float32 in [0, 1], read-only: the heights scaled by ``max_height`` metres
        (:func:`~unveiler.perception.heightmap.normalise_heightmap`) in bin ``rotation_bin``'s
        frame, linear interpolation (``rotate_to_bin(..., "linear")``): the decoder's scene input.
        Each bin is computed on first use (training asks for a few)."""
        key = (float(max_height), int(rotation_bin))
        if key not in self._linear:
            scaled = self.memo(("normalised", key[0]), lambda: normalise_heightmap(self.padded, key[0]))
            rotated = rotate_to_bin(scaled, key[1], "linear")
            rotated.flags.writeable = False
            self._linear[key] = rotated
        return self._linear[key]

    def memo(self, key: Hashable, build: Callable[[], _T]) -> _T:
        """``build()``, computed the first time ``key`` is asked for and kept with the scene: for
        structures that depend on the heights alone (e.g. a bin's collision sums for one gripper
        footprint), so that every plan on this observation shares them."""
        if key not in self._memo:
            self._memo[key] = build()
        value: _T = self._memo[key]
        return value


def rotated_scene(obs: Observation) -> RotatedScene:
    """The observation's :class:`RotatedScene`, built on the first call and kept with the
    observation (:meth:`~unveiler.core.types.Observation.memo`): every plan, the collision check
    and training on one observation rotate its heightmap once."""
    return obs.memo("perception.rotated_scene", lambda: RotatedScene(obs.heightmap))
