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
        padded = cv2.copyMakeBorder(binary.astype(np.uint8), m, m, m, m, cv2.BORDER_CONSTANT, value=0)
        # The integral image already cumulates down the rows: differencing two of its columns
        # gives the column-window sums cumulated down, for every anchor column at once.
        integral = cv2.integral(padded, sdepth=cv2.CV_32S)
        down = np.ascontiguousarray(integral[:, m + cols[1] + 1 : m + cols[1] + 1 + p] - integral[:, m + cols[0] : m + cols[0] + p])
        down.flags.writeable = False
        self._down = down.ravel()
        # Flat index of (anchor row + m, anchor column): a row offset d adds d * P.
        self._anchors = ((np.arange(p)[:, None] + m) * p + np.arange(p)[None, :]).astype(np.int32)
        self.size, self.margin = p, m

    def anchors(self, at: np.ndarray | None) -> np.ndarray:
        """Flat anchors of every start ((P, P)) or of the starts ``at`` (flat pixel indices)."""
        return self._anchors if at is None else at + np.int32(self.margin * self.size)

    def rows(self, first: np.ndarray | int, last: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Sums over rows r+first .. r+last (inclusive), offsets per anchor or shared (the
        caller keeps them within the margin: see :meth:`CollisionCheck.free`); (P, P), or one
        per start of ``at``."""
        p, anchors = self.size, self.anchors(at)
        return self._down.take(anchors + (last + 1) * p) - self._down.take(anchors + first * p)


class _WorkspaceRows:
    """For one rotation bin: whether the fingers stay on the workspace, for any aperture.

    ``full[r + m, c]``: row r is inside the workspace over the finger's columns both at the
    start (``pad_cols``) and at the end (``end_cols``) of a push from column c. The workspace
    turned into a bin's frame is convex, and so is its nearest-neighbour raster along every
    column, so the rows that pass form one run per column: both fingers (rows ``inner + 1 ..
    outer`` either side) are inside exactly when rows r - outer and r + outer are, two reads
    per start whatever the aperture.
    """

    def __init__(self, rotated_inside: np.ndarray, geometry: FingerGeometry) -> None:
        p, m = rotated_inside.shape[0], geometry.margin
        full = np.ones((p + 2 * m, p), dtype=bool)
        full[:m] = full[m + p :] = False
        for cols in (geometry.pad_cols, geometry.end_cols):
            width = cols[1] - cols[0] + 1
            sums = _RowWindowSums(rotated_inside, cols, m)
            full[m : m + p] &= sums.rows(0, 0) == width
        runs = np.diff(full.astype(np.int8), axis=0)
        if np.any((runs == 1).sum(axis=0) > 1):
            raise AssertionError("the rotated workspace is not row-convex; the two-read finger test does not apply")
        full.flags.writeable = False
        self._full = full.ravel()
        self._anchors = ((np.arange(p)[:, None] + m) * p + np.arange(p)[None, :]).astype(np.int32)
        self.size, self.margin = p, m

    def fingers_inside(self, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        anchors = self._anchors if at is None else at + np.int32(self.margin * self.size)
        shift = np.asarray(outer, dtype=np.int32) * self.size
        return self._full.take(anchors - shift) & self._full.take(anchors + shift)


@functools.lru_cache(maxsize=8)
def _workspace_rows(shape: tuple[int, int], geometry: FingerGeometry) -> tuple[_WorkspaceRows, ...]:
    """Per rotation bin, the finger-on-workspace test (it depends only on the heightmap's
    shape and the footprint: cached)."""
    inside, _ = pad_for_rotation(np.ones(shape, dtype=bool))
    return tuple(_WorkspaceRows(rotate_to_bin(inside, k), geometry) for k in range(N_ROTATIONS))


class CollisionCheck:
    """Which starts of one rotation bin let the fingers and palm descend and push freely.

    ``inner`` and ``outer`` (from :meth:`FingerGeometry.finger_rows`) are ints shared by every
    start, or (P, P) int arrays giving each start its own aperture. With ``at`` (1-D flat pixel
    indices) only those starts are tested, and ``inner``/``outer`` are per start of ``at``.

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
        self._workspace = _workspace_rows(tuple(shape), geometry)[rotation_bin]
        if self._workspace.size != rot_heights.shape[0]:
            raise ValueError(f"rot_heights {rot_heights.shape} is not padded from a heightmap of shape {tuple(shape)}")

    def _check_rows(self, inner: np.ndarray | int, outer: np.ndarray | int) -> None:
        low, high = int(np.min(inner)), int(np.max(outer)) + self.geometry.grow + 1
        if low < 0 or high > self.geometry.margin:
            raise ValueError(f"finger rows inner={low}..outer={high - 1} are outside 0..{self.geometry.margin - 1}: an aperture beyond the gripper's limits?")

    def descent_hits(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Cells the grown finger footprints and the palm would land on (int, (P, P) or per
        start of ``at``)."""
        self._check_rows(inner, outer)
        grow = self.geometry.grow
        hits = self._near.rows(-outer - grow, -inner - 1, at) + self._near.rows(inner + 1, outer + grow, at)
        if self._palm_hits is not None:
            hits = hits + (self._palm_hits if at is None else self._palm_hits.ravel().take(at))
        return hits

    def fingers_inside(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Whether both fingers lie inside the workspace at the start and the end."""
        self._check_rows(inner, outer)
        return self._workspace.fingers_inside(outer, at)

    def free(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """No descent contact, and the fingers stay on the workspace."""
        return (self.descent_hits(inner, outer, at) == 0) & self.fingers_inside(inner, outer, at)


def finger_sweep_hits(rot_cells: np.ndarray, geometry: FingerGeometry, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
    """Cells of ``rot_cells`` ((P, P) bool in a bin's frame) that either finger passes over
    from the start of the push to its end (rows ``inner + 1 .. outer`` either side, columns
    ``swept_cols``); (P, P) int, or one per start of ``at``. ``inner``/``outer`` as in
    :class:`CollisionCheck`."""
    if int(np.min(inner)) < 0 or int(np.max(outer)) >= geometry.margin:
        raise ValueError(f"finger rows inner={int(np.min(inner))}..outer={int(np.max(outer))} are outside 0..{geometry.margin - 1}")
    sums = _RowWindowSums(rot_cells, geometry.swept_cols, geometry.margin)
    return sums.rows(-outer, -inner - 1, at) + sums.rows(inner + 1, outer, at)
