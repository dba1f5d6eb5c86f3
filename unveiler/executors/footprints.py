"""Where the gripper's fingers and palm go, in a rotation bin's frame, and whether they collide.

Shared by the analytic planner (which searches every start for a feasible push-grasp) and the
learned decoder's collision check (which vetoes the starts its score map ranks high but whose
fingers would descend onto something). In the frame of bin k (push along +col, see
:mod:`unveiler.perception.rotation`) a push-grasp starting at pixel (r, c) with aperture a has
its fingers on rows ``inner + 1 .. outer`` either side of r and columns ``pad_cols`` around c,
and sweeps them to ``end_cols``; the palm spans ``palm_rows`` x ``palm_cols`` around (r, c).

Unknown cells (:attr:`~unveiler.core.types.Observation.unknown`: no camera saw them) are
blocked for the fingers: :func:`unknown_in_bins` turns them to every bin's frame with the
rotation the heights get, and :class:`CollisionCheck` counts them as cells a finger would land
on, exactly as a cell taller than the grasp height (grown by the descent margin alike: what
hides in them is as unknown as a sloped side). The palm and every height-based term read the
heights the observation's maker filled them with. Without unknown cells nothing changes.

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
from unveiler.core.types import Observation
from unveiler.perception.rotation import RotatedScene, to_bin_frame


def _padded_rows(binary: np.ndarray, margin: int, anchor_rows: tuple[int, int] | None) -> tuple[np.ndarray, int, int]:
    """The rows of a (P, P) binary map that boxes within ``margin`` of the anchors on rows
    first .. stop - 1 (``anchor_rows``, all rows by default) reach, as uint8 with ``margin``
    zeros around: rows first - margin .. stop + margin - 1 of the map, zero outside it. Returns
    that image and (first, stop)."""
    p, m = binary.shape[0], margin
    first, stop = (0, p) if anchor_rows is None else anchor_rows
    if not 0 <= first <= stop <= p:
        raise ValueError(f"anchor_rows {anchor_rows} are not a range of rows of a {p}-row map")
    top, bottom = max(0, first - m), min(p, stop + m)
    padded = cv2.copyMakeBorder(binary[top:bottom].astype(np.uint8), top - (first - m), stop + m - bottom, m, m, cv2.BORDER_CONSTANT, value=0)
    return padded, first, stop


class BoxSums:
    """Sums of a (P, P) binary map over a box at a fixed offset from every anchor pixel.

    ``box(rows, cols)`` gives, for each anchor (r, c), the sum over rows r+rows[0]..r+rows[1]
    and columns c+cols[0]..c+cols[1] (inclusive), zeros outside the map. Offsets must lie
    within ``margin``. ``anchor_rows`` (first, stop) limits the anchors to rows first .. stop - 1
    (all rows by default), here for the integral image (it covers only the rows their boxes
    reach) and in ``box`` (a range inside the constructed one): ``box`` then gives
    (stop - first, P), the same sums as those rows of the whole map's.
    """

    def __init__(self, binary: np.ndarray, margin: int, anchor_rows: tuple[int, int] | None = None) -> None:
        padded, first, stop = _padded_rows(binary, margin, anchor_rows)
        self.integral = cv2.integral(padded, sdepth=cv2.CV_32S)
        self.size, self.margin, self.rows = binary.shape[0], margin, (first, stop)

    def box(self, rows: tuple[int, int], cols: tuple[int, int], anchor_rows: tuple[int, int] | None = None) -> np.ndarray:
        p, m, ii = self.size, self.margin, self.integral
        if min(rows[0], cols[0]) < -m or max(rows[1], cols[1]) > m:
            raise ValueError(f"box offsets rows={rows} cols={cols} exceed the margin {m}")
        first, stop = self.rows if anchor_rows is None else anchor_rows
        if not self.rows[0] <= first <= stop <= self.rows[1]:
            raise ValueError(f"anchor_rows {anchor_rows} lie outside the rows {self.rows} these sums cover")
        r0, r1 = m + rows[0] + first - self.rows[0], m + rows[1] + 1 + first - self.rows[0]
        c0, c1 = m + cols[0], m + cols[1] + 1
        n = stop - first
        return ii[r1 : r1 + n, c1 : c1 + p] - ii[r0 : r0 + n, c1 : c1 + p] - ii[r1 : r1 + n, c0 : c0 + p] + ii[r0 : r0 + n, c0 : c0 + p]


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


@functools.lru_cache(maxsize=32)
def _anchor_grid(rows: int, size: int, margin: int) -> np.ndarray:
    """(rows, P) int32, read-only: the flat index of (row + margin, column) in a map P wide,
    for the anchors of ``rows`` rows below ``margin`` rows of padding."""
    grid = ((np.arange(rows)[:, None] + margin) * size + np.arange(size)[None, :]).astype(np.int32)
    grid.flags.writeable = False
    return grid


class _RowWindowSums:
    """Sums of a (P, P) binary map over rows r+a .. r+b and a fixed column window around each
    anchor (r, c), where a and b may differ per anchor (a finger's rows depend on the aperture
    predicted there): a column-window sum per row, cumulated down the rows, read with one
    flat gather per row bound. Offsets must lie within ``margin``. ``anchor_rows`` (first,
    stop) keeps only the anchors of those rows, as in :class:`BoxSums`."""

    def __init__(self, binary: np.ndarray, cols: tuple[int, int], margin: int, anchor_rows: tuple[int, int] | None = None) -> None:
        p, m = binary.shape[0], margin
        padded, first, stop = _padded_rows(binary, m, anchor_rows)
        # The integral image already cumulates down the rows: differencing two of its columns
        # gives the column-window sums cumulated down, for every anchor column at once.
        integral = cv2.integral(padded, sdepth=cv2.CV_32S)
        down = np.ascontiguousarray(integral[:, m + cols[1] + 1 : m + cols[1] + 1 + p] - integral[:, m + cols[0] : m + cols[0] + p])
        down.flags.writeable = False
        self._down = down.ravel()
        # Flat index of (anchor row - first + m, anchor column): a row offset d adds d * P.
        self._anchors = _anchor_grid(stop - first, p, m)
        self.size, self.margin, self._offset = p, m, np.int32((m - first) * p)

    def anchors(self, at: np.ndarray | None) -> np.ndarray:
        """Flat anchors of every start ((stop - first, P)) or of the starts ``at`` (flat pixel
        indices of the map, on the anchor rows)."""
        return self._anchors if at is None else at + self._offset

    def rows(self, first: np.ndarray | int, last: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Sums over rows r+first .. r+last (inclusive), offsets per anchor or shared (the
        caller keeps them within the margin: see :meth:`CollisionCheck.free`); (P, P) (the
        anchor rows), or one per start of ``at``."""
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
        self._anchors = _anchor_grid(p, p, m)
        self.size, self.margin = p, m

    def fingers_inside(self, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        anchors = self._anchors if at is None else at + np.int32(self.margin * self.size)
        shift = np.asarray(outer, dtype=np.int32) * self.size
        return self._full.take(anchors - shift) & self._full.take(anchors + shift)


@functools.lru_cache(maxsize=8)
def _workspace_rows(shape: tuple[int, int], geometry: FingerGeometry) -> tuple[_WorkspaceRows, ...]:
    """Per rotation bin, the finger-on-workspace test (it depends only on the heightmap's
    shape and the footprint: cached)."""
    inside = np.ones(shape, dtype=bool)
    return tuple(_WorkspaceRows(to_bin_frame(inside, k), geometry) for k in range(N_ROTATIONS))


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
        anchor_rows: (first, stop): only the starts on rows first .. stop - 1 are tested (the
            analytic planner's band of rows that can capture the object): the sums cover just
            the rows those starts reach, results without ``at`` are (stop - first, P), and
            ``at`` must lie on those rows.
        unknown: optional (P, P) bool in the same bin's frame (one bin of
            :func:`unknown_in_bins`): cells no camera saw, where no finger may descend. None
            (the default): every cell was observed.
    """

    def __init__(
        self,
        rot_heights: np.ndarray,
        rotation_bin: int,
        shape: tuple[int, int],
        geometry: FingerGeometry,
        gripper: GripperSpec,
        descent_margin: float,
        anchor_rows: tuple[int, int] | None = None,
        unknown: np.ndarray | None = None,
    ) -> None:
        g, m = geometry, geometry.margin
        p = rot_heights.shape[0]
        self.geometry = geometry
        self._workspace = _workspace_rows(tuple(shape), geometry)[rotation_bin]
        if self._workspace.size != p:
            raise ValueError(f"rot_heights {rot_heights.shape} is not padded from a heightmap of shape {tuple(shape)}")
        blocked = rot_heights > gripper.grasp_height - descent_margin
        if unknown is not None:
            unknown = np.asarray(unknown)
            if unknown.shape != rot_heights.shape or unknown.dtype != np.bool_:
                raise ValueError(f"unknown must be a {rot_heights.shape} bool map in the bin's frame, got {unknown.shape} {unknown.dtype}")
            blocked = blocked | unknown
        # Grown outward and along the push only: toward the object, the planner's side margin
        # keeps the fingers clear of it.
        self._near = _RowWindowSums(blocked, (g.pad_cols[0] - g.grow, g.pad_cols[1] + g.grow), m, anchor_rows)
        under_palm = rot_heights > gripper.grasp_height + gripper.finger_length
        palm = (-g.palm_rows, g.palm_rows), (-g.palm_cols, g.palm_cols)
        self._palm_hits = BoxSums(under_palm, m, anchor_rows).box(*palm) if under_palm.any() else None
        first, stop = (0, p) if anchor_rows is None else anchor_rows
        # Flat pixel indices of every start the sums cover (the workspace test reads them).
        self._starts = None if anchor_rows is None else np.arange(first * p, stop * p)
        self._first, self._stop, self._size = first, stop, p

    def _check_rows(self, inner: np.ndarray | int, outer: np.ndarray | int) -> None:
        low, high = int(np.min(inner)), int(np.max(outer)) + self.geometry.grow + 1
        if low < 0 or high > self.geometry.margin:
            raise ValueError(f"finger rows inner={low}..outer={high - 1} are outside 0..{self.geometry.margin - 1}: an aperture beyond the gripper's limits?")

    def _check_starts(self, at: np.ndarray | None) -> None:
        if (
            at is not None
            and self._starts is not None
            and at.size
            and not (self._first * self._size <= int(at.min()) and int(at.max()) < self._stop * self._size)
        ):
            raise ValueError(f"starts at {int(at.min())}..{int(at.max())} lie outside the rows {self._first}..{self._stop - 1} this check covers")

    def descent_hits(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Cells the grown finger footprints and the palm would land on (int, (P, P) or per
        start of ``at``)."""
        self._check_rows(inner, outer)
        self._check_starts(at)
        grow = self.geometry.grow
        hits = self._near.rows(-outer - grow, -inner - 1, at) + self._near.rows(inner + 1, outer + grow, at)
        if self._palm_hits is not None:
            hits = hits + (self._palm_hits if at is None else self._palm_hits.ravel().take(at - self._first * self._size))
        return hits

    def fingers_inside(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """Whether both fingers lie inside the workspace at the start and the end."""
        self._check_rows(inner, outer)
        self._check_starts(at)
        if at is None and self._starts is not None:
            return self._workspace.fingers_inside(outer, self._starts).reshape(self._stop - self._first, self._size)
        return self._workspace.fingers_inside(outer, at)

    def free(self, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None) -> np.ndarray:
        """No descent contact, and the fingers stay on the workspace."""
        return (self.descent_hits(inner, outer, at) == 0) & self.fingers_inside(inner, outer, at)


def unknown_in_bins(obs: Observation) -> np.ndarray | None:
    """(16, P, P) bool, read-only: ``obs.unknown`` padded and turned to every rotation bin's frame
    (:func:`~unveiler.perception.rotation.to_bin_frame`, nearest neighbour, False outside the
    heightmap, where the workspace test already keeps the fingers off), the rotation
    :func:`~unveiler.perception.rotation.rotated_scene` gives the heights, so that bin k's map
    lines up cell for cell with ``rotated_scene(obs).nearest[k]``. None when every cell was
    observed. Built once and kept with the observation (:meth:`Observation.memo`)."""
    unknown = obs.unknown
    if unknown is None:
        return None

    def build() -> np.ndarray:
        stack = np.stack([to_bin_frame(unknown, k) for k in range(N_ROTATIONS)])
        stack.flags.writeable = False
        return stack

    return obs.memo("footprints.unknown_in_bins", build)


def collision_check(
    scene: RotatedScene, rotation_bin: int, geometry: FingerGeometry, gripper: GripperSpec, descent_margin: float, unknown: np.ndarray | None = None
) -> CollisionCheck:
    """The :class:`CollisionCheck` of bin ``rotation_bin`` of ``scene``'s heights for one
    footprint, built once and kept with the scene (it depends on the observation alone): every
    plan on an observation, the decoder's collision filter and training share it.

    ``unknown`` is the same observation's :func:`unknown_in_bins` (16, P, P), or None: the
    scene and the unknown cells come from one observation, so the kept check tells the two
    cases apart and nothing else."""
    key = ("footprints.collision_check", int(rotation_bin), geometry, gripper, float(descent_margin), unknown is not None)
    return scene.memo(
        key,
        lambda: CollisionCheck(
            scene.nearest[rotation_bin],
            rotation_bin,
            scene.shape,
            geometry,
            gripper,
            descent_margin,
            unknown=None if unknown is None else unknown[rotation_bin],
        ),
    )


def finger_descent_hits(
    rot_cells: np.ndarray, geometry: FingerGeometry, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None
) -> np.ndarray:
    """Cells of ``rot_cells`` ((P, P) bool in a bin's frame) under either finger where it
    descends, grown by the descent margin outward and along the push: the finger part of
    :meth:`CollisionCheck.descent_hits` for one map (e.g. the unknown cells alone); (P, P) int,
    or one per start of ``at``. ``inner``/``outer`` as in :class:`CollisionCheck`."""
    grow = geometry.grow
    if int(np.min(inner)) < 0 or int(np.max(outer)) + grow >= geometry.margin:
        raise ValueError(f"finger rows inner={int(np.min(inner))}..outer={int(np.max(outer)) + grow} are outside 0..{geometry.margin - 1}")
    sums = _RowWindowSums(rot_cells, (geometry.pad_cols[0] - grow, geometry.pad_cols[1] + grow), geometry.margin)
    return sums.rows(-outer - grow, -inner - 1, at) + sums.rows(inner + 1, outer + grow, at)


def finger_sweep_hits(
    rot_cells: np.ndarray, geometry: FingerGeometry, inner: np.ndarray | int, outer: np.ndarray | int, at: np.ndarray | None = None
) -> np.ndarray:
    """Cells of ``rot_cells`` ((P, P) bool in a bin's frame) that either finger passes over
    from the start of the push to its end (rows ``inner + 1 .. outer`` either side, columns
    ``swept_cols``); (P, P) int, or one per start of ``at``. ``inner``/``outer`` as in
    :class:`CollisionCheck`."""
    if int(np.min(inner)) < 0 or int(np.max(outer)) >= geometry.margin:
        raise ValueError(f"finger rows inner={int(np.min(inner))}..outer={int(np.max(outer))} are outside 0..{geometry.margin - 1}")
    sums = _RowWindowSums(rot_cells, geometry.swept_cols, geometry.margin)
    return sums.rows(-outer, -inner - 1, at) + sums.rows(inner + 1, outer, at)


def graspable_cells(heightmap: np.ndarray, mask: np.ndarray, gripper: GripperSpec) -> np.ndarray:
    """(H, W) bool: the cells of an object (``mask``, (H, W) bool) taller than the grasp height
    (``heightmap`` in metres): what fingers descending to the grasp height can close on."""
    return np.asarray(mask, dtype=bool) & (np.asarray(heightmap) > gripper.grasp_height)


def too_low_reason(heightmap: np.ndarray, mask: np.ndarray, index: int, gripper: GripperSpec) -> str | None:
    """Why object ``index`` cannot be push-grasped at all, or None: no cell of it is taller than
    the grasp height, so the fingers would pass over it (the rule every planner shares)."""
    if graspable_cells(heightmap, mask, gripper).any():
        return None
    return f"object {index} is no taller than the grasp height {gripper.grasp_height} m"


def capture_hits(
    rot_cells: np.ndarray,
    geometry: FingerGeometry,
    inner: np.ndarray | int,
    at: np.ndarray | None = None,
    anchor_rows: tuple[int, int] | None = None,
) -> np.ndarray:
    """The reach check: cells of ``rot_cells`` ((P, P) bool in a bin's frame, the selected
    object's :func:`graspable_cells` turned there) that lie between the finger pads at the end
    of the push from each start (rows ``-inner .. inner``, columns ``end_cols``), i.e. the part
    of the object the fingers would close on. 0: the push-grasp cannot touch the object.

    ``inner`` (from :meth:`FingerGeometry.finger_rows`) is one int for every start or one per
    start of ``at`` (flat pixel indices); ``anchor_rows`` as in :class:`CollisionCheck`. Returns
    int32 (P, P) (or (stop - first, P) with ``anchor_rows``), or one per start of ``at``. Shared
    by the analytic planner (its capture term) and the learned decoder's reach veto."""
    if int(np.min(inner)) < 0 or int(np.max(inner)) >= geometry.margin:
        raise ValueError(f"finger rows inner={int(np.min(inner))}..{int(np.max(inner))} are outside 0..{geometry.margin - 1}")
    return _RowWindowSums(rot_cells, geometry.end_cols, geometry.margin, anchor_rows).rows(-inner, inner, at)
