"""Where the gripper's fingers and palm go, in a rotation bin's frame, and whether they collide.

Shared by the analytic planner (which searches every start for a feasible push-grasp) and the
learned decoder's collision check (which vetoes the starts its score map ranks high but whose
fingers would descend onto something). In the frame of bin k (push along +col, see
:mod:`unveiler.perception.rotation`) a push-grasp starting at pixel (r, c) with aperture a has
its fingers on rows ``inner + 1 .. outer`` either side of r and columns ``pad_cols`` around c,
and sweeps them to ``end_cols``; the palm spans ``palm_rows`` x ``palm_cols`` around (r, c).

Box sums over every start use one integral image per map (OpenCV's ``cv2.integral``), which
makes each box O(1) per pixel; no library offers "sum over a box at a fixed offset from every
pixel" directly.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from unveiler.core.geometry import N_ROTATIONS, GripperSpec
from unveiler.perception.rotation import pad_for_rotation, rotate_to_bin


class BoxSums:
    """Sums of a (P, P) binary map over a box at a fixed offset from every anchor pixel.

    ``box(rows, cols)`` gives, for each anchor (r, c), the sum over rows r+rows[0]..r+rows[1]
    and columns c+cols[0]..c+cols[1] (inclusive), zeros outside the map. Offsets must lie
    within ``margin``.
    """

    def __init__(self, binary: np.ndarray, margin: int) -> None:
        self.size, self.margin = binary.shape[0], margin
        padded = cv2.copyMakeBorder(binary.astype(np.uint8), margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=0)
        self.integral = cv2.integral(padded, sdepth=cv2.CV_32S)

    def box(self, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
        p, m, ii = self.size, self.margin, self.integral
        if min(rows[0], cols[0]) < -m or max(rows[1], cols[1]) > m:
            raise ValueError(f"box offsets rows={rows} cols={cols} exceed the margin {m}")
        r0, r1 = m + rows[0], m + rows[1] + 1
        c0, c1 = m + cols[0], m + cols[1] + 1
        return ii[r1 : r1 + p, c1 : c1 + p] - ii[r0 : r0 + p, c1 : c1 + p] - ii[r1 : r1 + p, c0 : c0 + p] + ii[r0 : r0 + p, c0 : c0 + p]


@dataclass(frozen=True)
class FingerGeometry:
    """The gripper's footprint in pixels of one heightmap resolution.

    Attributes:
        finger_px: finger extent along the push.
        push_px: push length.
        pad_cols: finger columns at the start, relative to the start column.
        end_cols: finger columns at the end of the push.
        swept_cols: columns the fingers sweep.
        palm_rows, palm_cols: half extents of the palm's footprint around the start.
        grow: the descent margin in pixels.
        margin: the largest offset any box uses (the integral images' border).
    """

    finger_px: int
    push_px: int
    pad_cols: tuple[int, int]
    end_cols: tuple[int, int]
    swept_cols: tuple[int, int]
    palm_rows: int
    palm_cols: int
    grow: int
    margin: int
    pixel_size: float
    finger_thickness: float

    @classmethod
    def of(cls, gripper: GripperSpec, pixel_size: float, descent_margin: float) -> FingerGeometry:
        s = float(pixel_size)
        finger_px = max(1, round(gripper.finger_width / s))
        push_px = max(1, round(gripper.push_distance / s))
        pad_cols = (-(finger_px // 2), finger_px - 1 - finger_px // 2)
        end_cols = (pad_cols[0] + push_px, pad_cols[1] + push_px)
        palm_rows = max(1, round(gripper.palm_width / (2 * s)))
        palm_cols = max(0, round(gripper.palm_depth / (2 * s)))
        grow = round(descent_margin / s)
        reach = math.ceil((gripper.aperture_max / 2 + gripper.finger_thickness + descent_margin) / s)
        margin = push_px + finger_px + max(palm_rows, reach) + 2
        return cls(finger_px, push_px, pad_cols, end_cols, (pad_cols[0], end_cols[1]), palm_rows, palm_cols, grow, margin, s, gripper.finger_thickness)

    def finger_rows(self, aperture: float | np.ndarray) -> tuple[Any, Any]:
        """(inner, outer): rows |d| <= inner lie strictly between the fingers, the fingers
        occupy inner < |d| <= outer, for an aperture in metres (ints for a number, int arrays
        of the same shape for an array)."""
        a = np.asarray(aperture, dtype=np.float64)  # float32 rounds differently at whole pixels
        inner = np.ceil(a / (2 * self.pixel_size)).astype(np.int32) - 1
        outer = np.maximum(inner + 1, np.floor((a / 2 + self.finger_thickness) / self.pixel_size).astype(np.int32))
        if a.ndim == 0:
            return int(inner), int(outer)
        return inner, outer


class _RowWindowSums:
    """Sums of a (P, P) binary map over rows r+a .. r+b and a fixed column window around each
    anchor (r, c), where a and b may differ per anchor (a finger's rows depend on the aperture
    predicted there): a column-window sum per row, cumulated down the rows, read with one
    flat gather per row bound. Offsets must lie within ``margin``."""

    def __init__(self, binary: np.ndarray, cols: tuple[int, int], margin: int) -> None:
        p, m = binary.shape[0], margin
        padded = np.pad(binary.astype(np.int32), m)
        across = np.zeros((p + 2 * m, p + 2 * m + 1), dtype=np.int32)
        np.cumsum(padded, axis=1, out=across[:, 1:])
        window = across[:, m + cols[1] + 1 : m + cols[1] + 1 + p] - across[:, m + cols[0] : m + cols[0] + p]
        down = np.zeros((p + 2 * m + 1, p), dtype=np.int32)
        np.cumsum(window, axis=0, out=down[1:])
        down.flags.writeable = False
        self._down = down.ravel()
        # Flat index of (anchor row + m, anchor column): a row offset d adds d * P.
        self._anchors = (np.arange(p)[:, None] + m) * p + np.arange(p)[None, :]
        self.size, self.margin = p, m

    def rows(self, first: np.ndarray | int, last: np.ndarray | int) -> np.ndarray:
        """(P, P) sums over rows r+first .. r+last (inclusive), offsets per anchor or shared
        (the caller keeps them within the margin: see :meth:`CollisionCheck.free`)."""
        p = self.size
        return self._down.take(self._anchors + (last + 1) * p) - self._down.take(self._anchors + first * p)


@functools.lru_cache(maxsize=8)
def _workspace_windows(shape: tuple[int, int], geometry: FingerGeometry) -> tuple[tuple[_RowWindowSums, _RowWindowSums], ...]:
    """Per rotation bin, the workspace's row-window sums over the finger columns at the start
    and at the end of the push (they depend only on the heightmap's shape: cached)."""
    inside, _ = pad_for_rotation(np.ones(shape, dtype=bool))
    windows = []
    for k in range(N_ROTATIONS):
        rotated = rotate_to_bin(inside, k)
        windows.append((_RowWindowSums(rotated, geometry.pad_cols, geometry.margin), _RowWindowSums(rotated, geometry.end_cols, geometry.margin)))
    return tuple(windows)


class CollisionCheck:
    """Which starts of one rotation bin let the fingers and palm descend and push freely.

    ``inner`` and ``outer`` (from :meth:`FingerGeometry.finger_rows`) are ints shared by every
    start, or (P, P) int arrays giving each start its own aperture.

    Args:
        rot_heights: (P, P) heights in metres in bin ``rotation_bin``'s frame, padded by
            :func:`~unveiler.perception.rotation.pad_for_rotation` from a heightmap of shape
            ``shape``.
        rotation_bin: the bin.
        shape: (H, W) of the heightmap (the workspace's extent in the padded frame).
        geometry: the footprint.
        gripper: heights that count as contact (grasp height, finger length).
        descent_margin: metres of clearance wanted below and around the fingers.
    """

    def __init__(self, rot_heights: np.ndarray, rotation_bin: int, shape: tuple[int, int], geometry: FingerGeometry, gripper: GripperSpec, descent_margin: float) -> None:
        g, m = geometry, geometry.margin
        self.geometry = geometry
        # Grown outward and along the push only: toward the object, the planner's side margin
        # keeps the fingers clear of it.
        self._near = _RowWindowSums(rot_heights > gripper.grasp_height - descent_margin, (g.pad_cols[0] - g.grow, g.pad_cols[1] + g.grow), m)
        under_palm = rot_heights > gripper.grasp_height + gripper.finger_length
        self._palm_hits = BoxSums(under_palm, m).box((-g.palm_rows, g.palm_rows), (-g.palm_cols, g.palm_cols)) if under_palm.any() else None
        self._inside_start, self._inside_end = _workspace_windows(tuple(shape), geometry)[rotation_bin]
        if self._inside_start.size != rot_heights.shape[0]:
            raise ValueError(f"rot_heights {rot_heights.shape} is not padded from a heightmap of shape {tuple(shape)}")

    def _check_rows(self, inner: np.ndarray | int, outer: np.ndarray | int) -> None:
        low, high = int(np.min(inner)), int(np.max(outer)) + self.geometry.grow + 1
        if low < 0 or high > self.geometry.margin:
            raise ValueError(f"finger rows inner={low}..outer={high - 1} are outside 0..{self.geometry.margin - 1}: an aperture beyond the gripper's limits?")

    def descent_hits(self, inner: np.ndarray | int, outer: np.ndarray | int) -> np.ndarray:
        """(P, P) int: cells the grown finger footprints and the palm would land on."""
        self._check_rows(inner, outer)
        grow = self.geometry.grow
        hits = self._near.rows(-outer - grow, -inner - 1) + self._near.rows(inner + 1, outer + grow)
        if self._palm_hits is not None:
            hits = hits + self._palm_hits
        return hits

    def fingers_inside(self, inner: np.ndarray | int, outer: np.ndarray | int) -> np.ndarray:
        """(P, P) bool: both fingers lie inside the workspace at the start and the end."""
        self._check_rows(inner, outer)
        area = 2 * (np.asarray(outer) - np.asarray(inner)) * self.geometry.finger_px
        start = self._inside_start.rows(-outer, -inner - 1) + self._inside_start.rows(inner + 1, outer)
        end = self._inside_end.rows(-outer, -inner - 1) + self._inside_end.rows(inner + 1, outer)
        return (start == area) & (end == area)

    def free(self, inner: np.ndarray | int, outer: np.ndarray | int) -> np.ndarray:
        """(P, P) bool: no descent contact and the fingers stay on the workspace."""
        return (self.descent_hits(inner, outer) == 0) & self.fingers_inside(inner, outer)
