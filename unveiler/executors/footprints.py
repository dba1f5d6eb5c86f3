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

The learned decoder tests every start of every bin, each at its own aperture: the stacked
forms (:class:`StackedStarts`, :class:`StackedRowSums`, :class:`StackedCollisionCheck`,
:func:`stacked_capture_hits`) hold the same sums for the 16 bins in one array and read each
term with one gather for all the bins' starts, instead of one per bin.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np

from unveiler.core.geometry import N_ROTATIONS, GripperSpec
from unveiler.core.types import Observation
from unveiler.perception.rotation import RotatedScene, to_bin_frame, to_bin_frames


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
        a = np.asarray(aperture)
        if a.ndim == 0:
            a = a.astype(np.float64)  # float32 rounds differently at whole pixels
            inner = np.ceil(a / (2 * self.pixel_size)).astype(np.int32) - 1
            outer = np.maximum(inner + 1, np.floor((a / 2 + self.finger_thickness) / self.pixel_size).astype(np.int32))
            return int(inner), int(outer)
        # The same float64 arithmetic, in one scratch array (the decoder asks for ~150 k starts).
        scratch = np.divide(a, 2 * self.pixel_size, dtype=np.float64)
        inner_rows = np.ceil(scratch, out=scratch).astype(np.int32)
        inner_rows -= 1
        np.divide(a, 2, out=scratch, dtype=np.float64)
        scratch += self.finger_thickness
        scratch /= self.pixel_size
        outer_rows = np.floor(scratch, out=scratch).astype(np.int32)
        np.maximum(outer_rows, inner_rows + 1, out=outer_rows)
        return inner_rows, outer_rows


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


def _finger_blocked(rot_heights: np.ndarray, unknown: np.ndarray | None, limit: float, layout: str) -> np.ndarray:
    """Cells a descending finger may not enter: heights above ``limit`` (metres) or cells no
    camera saw (``unknown``, bool of ``rot_heights``' shape; ``layout`` names that shape in the
    error)."""
    blocked = rot_heights > limit
    if unknown is None:
        return blocked
    unknown = np.asarray(unknown)
    if unknown.shape != rot_heights.shape or unknown.dtype != np.bool_:
        raise ValueError(f"unknown must be a {rot_heights.shape} bool {layout}, got {unknown.shape} {unknown.dtype}")
    return blocked | unknown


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
        blocked = _finger_blocked(rot_heights, unknown, gripper.grasp_height - descent_margin, "map in the bin's frame")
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
        stack = to_bin_frames(unknown)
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


# -- every rotation bin at once ------------------------------------------------------------------


def layout_margin(geometry: FingerGeometry) -> int:
    """Rows above and below a start that the stacked checks read: the finger rows at the
    widest aperture grown by the descent margin, and the palm (``geometry.margin`` less the
    push and the finger's length along it, which only columns need)."""
    return geometry.margin - geometry.push_px - geometry.finger_px


class StackedStarts(NamedTuple):
    """Starts of every rotation bin at once, for the stacked checks. Build with :meth:`of`.

    Attributes:
        at: (S,) int64, ascending: flat indices into a (16, P, P) stack of maps (bin k's start
            (r, c) is ``(k * P + r) * P + c``).
        anchors: (S,) int64: the same starts in the (16, P + 2 * margin + 1, P) layout of
            :class:`StackedRowSums` (bin k's block starts ``margin`` rows in).
        bounds: (17,) int64: bin k's starts are ``at[bounds[k]:bounds[k + 1]]``.
        size, margin: P and the layout's margin (:func:`layout_margin`).
    """

    at: np.ndarray
    anchors: np.ndarray
    bounds: np.ndarray
    size: int
    margin: int

    @classmethod
    def of(cls, at: np.ndarray, size: int, margin: int) -> StackedStarts:
        at = np.asarray(at, dtype=np.int64)
        if at.ndim != 1:
            raise ValueError(f"starts must be 1-D flat indices into a (16, P, P) stack, got shape {at.shape}")
        if at.size and not (0 <= int(at[0]) and int(at[-1]) < N_ROTATIONS * size * size and np.all(np.diff(at) > 0)):
            raise ValueError(f"starts must be ascending flat indices into a ({N_ROTATIONS}, {size}, {size}) stack")
        bounds = np.searchsorted(at, np.arange(N_ROTATIONS + 1, dtype=np.int64) * size * size).astype(np.int64)
        anchors = at + (at // (size * size)) * ((2 * margin + 1) * size) + margin * size
        for array in (at, anchors, bounds):
            array.flags.writeable = False
        return cls(at, anchors, bounds, int(size), int(margin))


class StackedFingers:
    """Starts of :class:`StackedStarts` (or a subset) with each one's finger rows, and the rows
    the stacked checks read, as flat indices into the :class:`StackedRowSums` layout (offsets
    relative to each start, in its own bin), each computed on first use.

    Args:
        geometry: the footprint.
        starts: the layout (P, margin) and, by default, the starts.
        inner, outer: (n,) int32 finger rows (:meth:`FingerGeometry.finger_rows`), one per
            start; ``outer`` may be None for a subset that only reads between the pads.
        index: (n,) the starts' positions in ``starts`` (default: all of them in order).
    """

    def __init__(self, geometry: FingerGeometry, starts: StackedStarts, inner: np.ndarray, outer: np.ndarray | None, index: np.ndarray | None = None) -> None:
        self.inner = np.asarray(inner)
        self._outer = None if outer is None else np.asarray(outer)
        self._index = index
        n = starts.at.size if index is None else index.size
        if self.inner.shape != (n,) or (self._outer is not None and self._outer.shape != (n,)):
            raise ValueError(f"finger rows {self.inner.shape} do not match the {n} starts")
        self.geometry, self.starts, self.size, self.margin = geometry, starts, starts.size, starts.margin

    def _of_starts(self, values: np.ndarray) -> np.ndarray:
        return values if self._index is None else values.take(self._index)

    @functools.cached_property
    def at(self) -> np.ndarray:
        """(n,) flat indices into the (16, P, P) maps."""
        return self._of_starts(self.starts.at)

    @functools.cached_property
    def anchors(self) -> np.ndarray:
        """(n,) the starts in the row sums' layout."""
        return self._of_starts(self.starts.anchors)

    @property
    def outer(self) -> np.ndarray:
        if self._outer is None:
            raise ValueError("these starts were taken without their outer finger rows")
        return self._outer

    @functools.cached_property
    def _inner_rows(self) -> np.ndarray:
        return self.inner * self.size

    @functools.cached_property
    def _outer_rows(self) -> np.ndarray:
        return (self.outer + self.geometry.grow) * self.size

    @functools.cached_property
    def _next_rows(self) -> np.ndarray:
        return self.anchors + self.size

    @functools.cached_property
    def gap_below(self) -> np.ndarray:
        """Layout indices of rows ``inner + 1``: with :attr:`gap_above` (rows ``-inner``) they
        bound the rows between the finger pads."""
        return self._next_rows + self._inner_rows

    @functools.cached_property
    def gap_above(self) -> np.ndarray:
        return self.anchors - self._inner_rows

    @functools.cached_property
    def finger_below(self) -> np.ndarray:
        """Layout indices of rows ``outer + grow + 1`` and (:attr:`finger_above`)
        ``-(outer + grow)``: with the gap's they bound each finger's rows grown by the descent
        margin."""
        return self._next_rows + self._outer_rows

    @functools.cached_property
    def finger_above(self) -> np.ndarray:
        return self.anchors - self._outer_rows

    def subset(self, keep: np.ndarray, outer: bool = True) -> StackedFingers:
        """The starts where ``keep`` ((n,) bool) holds (without their outer rows unless
        ``outer``: a check between the pads reads none)."""
        index = np.flatnonzero(keep)
        if self._index is not None:
            index = self._index.take(index)
        return StackedFingers(self.geometry, self.starts, self.inner[keep], self.outer[keep] if outer else None, index)

    def check_rows(self, reach: int) -> None:
        """Raise ValueError unless every start has 0 <= inner and outer + ``reach`` <= the
        footprint's margin (the per-bin checks' bound: ``reach`` is how far past ``outer`` a
        check reads) and the layout's."""
        if not self.inner.size:
            return
        low, high = int(self.inner.min()), int(self.outer.max()) + reach
        if low < 0 or high > self.geometry.margin:
            raise ValueError(f"finger rows inner={low}..outer={high - 1} are outside 0..{self.geometry.margin - 1}: an aperture beyond the gripper's limits?")
        if high > self.margin:
            raise ValueError(f"finger rows reach {high - 1} rows from the start, past the {self.margin} rows the stacked layout holds")


class StackedRowSums:
    """:class:`_RowWindowSums` of a (B, P, P) stack of binary maps at once (map k in bin k's
    frame), cumulated down the rows in the layout of :class:`StackedStarts` (``margin`` rows
    above and below each map): :meth:`between` reads, for each start, its own map's sum over
    a range of rows, columns c + cols[0] .. c + cols[1] around the start (zeros outside the
    map). int16 where no sum can overflow it (half the memory the gathers read)."""

    def __init__(self, binary: np.ndarray, cols: tuple[int, int], margin: int) -> None:
        binary = np.asarray(binary)
        if binary.ndim != 3 or binary.shape[1] != binary.shape[2]:
            raise ValueError(f"StackedRowSums needs a (B, P, P) stack of maps, got shape {binary.shape}")
        b, p, m = binary.shape[0], binary.shape[1], int(margin)
        # Columns padded only as far as the window reaches. Rows are summed only from a map's
        # first set row to its last: above them the sums cumulate nothing, below nothing more.
        left, right = max(0, -cols[0]), max(0, cols[1])
        padded = np.zeros((b, p, left + p + right), dtype=np.uint8)
        padded[:, :, left : left + p] = binary
        dtype = np.int16 if p * (cols[1] - cols[0] + 1) <= np.iinfo(np.int16).max else np.int32
        down = np.empty((b, p + 2 * m + 1, p), dtype=dtype)
        set_rows: np.ndarray = np.any(binary, axis=2)
        for k in range(b):
            rows = np.flatnonzero(set_rows[k])
            first, stop = (int(rows[0]), int(rows[-1]) + 1) if rows.size else (0, 0)
            down[k, : m + first + 1] = 0
            if stop > first:
                integral = cv2.integral(padded[k, first:stop], sdepth=cv2.CV_32S)
                np.subtract(
                    integral[:, left + cols[1] + 1 : left + cols[1] + 1 + p],
                    integral[:, left + cols[0] : left + cols[0] + p],
                    out=down[k, m + first : m + stop + 1],
                    casting="unsafe",  # the sums fit the dtype chosen above
                )
            down[k, m + stop + 1 :] = down[k, m + stop]
        self._down = down.reshape(-1)
        self.size, self.margin, self.bins = p, m, b

    def between(self, first: np.ndarray, stop: np.ndarray) -> np.ndarray:
        """(n,) int: the sums over the rows from layout index ``first`` to ``stop`` (same
        column, exclusive), e.g. ``StackedFingers.gap_above`` .. ``gap_below``."""
        result: np.ndarray = self._down.take(stop) - self._down.take(first)
        return result

    def rows(self, first: np.ndarray | int, last: np.ndarray | int, starts: StackedStarts | StackedFingers) -> np.ndarray:
        """(n,) int: sums over rows r + first .. r + last (inclusive) at each start (offsets
        within the margin)."""
        if (starts.size, starts.margin) != (self.size, self.margin):
            raise ValueError(f"starts laid out for P={starts.size}, margin={starts.margin}, not these sums' P={self.size}, margin={self.margin}")
        p, anchors = self.size, starts.anchors
        return self.between(anchors + np.asarray(first) * p, anchors + (np.asarray(last) + 1) * p)

    def boxes(self, rows: tuple[int, int]) -> np.ndarray:
        """(B, P, P) int: the sums over rows r + rows[0] .. r + rows[1] at every (r, c) of
        every map (a fixed box at each start)."""
        p, m = self.size, self.margin
        if min(rows[0], -rows[1]) < -m:
            raise ValueError(f"box rows {rows} exceed the margin {m}")
        down = self._down.reshape(self.bins, p + 2 * m + 1, p)
        boxes: np.ndarray = down[:, m + rows[1] + 1 : m + rows[1] + 1 + p] - down[:, m + rows[0] : m + rows[0] + p]
        return boxes


@functools.lru_cache(maxsize=8)
def _workspace_limits(shape: tuple[int, int], geometry: FingerGeometry) -> np.ndarray:
    """(16, P, P) int16, read-only: the largest ``outer`` for which both fingers stay on the
    workspace from each start (:class:`_WorkspaceRows`: rows r - outer and r + outer inside,
    which in a row-convex column holds exactly for outer <= the distance to the nearer end of
    the column's run; -1 where the start is outside every run)."""
    per_bin = _workspace_rows(shape, geometry)
    p, m = per_bin[0].size, per_bin[0].margin
    limits = np.full((N_ROTATIONS, p, p), -1, dtype=np.int16)
    rows = np.arange(m, m + p)[:, None]  # the anchor rows in _WorkspaceRows' padded frame
    for k, workspace in enumerate(per_bin):
        full = workspace._full.reshape(p + 2 * m, p)
        has_run = full.any(axis=0)
        top = np.argmax(full, axis=0)
        bottom = p + 2 * m - 1 - np.argmax(full[::-1], axis=0)
        limits[k] = np.where(has_run, np.minimum(rows - top, bottom - rows), -1)
    limits.flags.writeable = False
    return limits


class StackedCollisionCheck:
    """:class:`CollisionCheck` of every rotation bin at once: which starts of
    :class:`StackedFingers` let the fingers and palm descend and push freely, each start at its
    own finger rows. The same sums as the 16 per-bin checks, so the same answers, read for all
    the bins' starts with three gathers: the finger sums below and above, and one per start
    that joins the palm's (fixed) box and the workspace test.

    Args:
        rot_heights: (16, P, P) heights in metres, map k in bin k's frame
            (:attr:`~unveiler.perception.rotation.RotatedScene.nearest`), padded from a
            heightmap of shape ``shape``.
        shape, geometry, gripper, descent_margin: as in :class:`CollisionCheck`.
        unknown: optional (16, P, P) bool (:func:`unknown_in_bins`), blocked for the fingers.
    """

    def __init__(
        self,
        rot_heights: np.ndarray,
        shape: tuple[int, int],
        geometry: FingerGeometry,
        gripper: GripperSpec,
        descent_margin: float,
        unknown: np.ndarray | None = None,
    ) -> None:
        g, m = geometry, geometry.margin
        rot_heights = np.asarray(rot_heights)
        p = rot_heights.shape[-1]
        if rot_heights.shape != (N_ROTATIONS, p, p):
            raise ValueError(f"rot_heights must be ({N_ROTATIONS}, P, P), one map per bin, got {rot_heights.shape}")
        limits = _workspace_limits(tuple(shape), geometry)
        if limits.shape != rot_heights.shape:
            raise ValueError(f"rot_heights {rot_heights.shape} is not padded from a heightmap of shape {tuple(shape)}")
        blocked = _finger_blocked(rot_heights, unknown, gripper.grasp_height - descent_margin, "stack in the bins' frames")
        # Grown outward and along the push only, as in CollisionCheck.
        rows = layout_margin(geometry)
        self._near = StackedRowSums(blocked, (g.pad_cols[0] - g.grow, g.pad_cols[1] + g.grow), rows)
        under_palm = rot_heights > gripper.grasp_height + gripper.finger_length
        if under_palm.any():
            if max(g.palm_rows, g.palm_cols) > m:
                raise ValueError(f"box offsets rows={(-g.palm_rows, g.palm_rows)} cols={(-g.palm_cols, g.palm_cols)} exceed the margin {m}")
            # The palm's box holds a cell under it exactly where the dilation by the box is set
            # (the box is symmetric about the start; outside the map counts as empty).
            kernel = np.ones((2 * g.palm_rows + 1, 2 * g.palm_cols + 1), dtype=np.uint8)
            palm = np.stack([cv2.dilate(bin_cells, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) for bin_cells in under_palm.view(np.uint8)])
            # A start whose palm lands on something passes for no finger rows at all.
            limits = limits.copy()
            np.copyto(limits, np.int16(-1), where=palm.view(bool))
        self._limits = limits.reshape(-1)
        self.geometry = geometry

    def free(self, fingers: StackedFingers) -> np.ndarray:
        """(n,) bool: no descent contact at each start, and the fingers stay on the workspace."""
        fingers.check_rows(self.geometry.grow + 1)
        if fingers.margin != self._near.margin:
            raise ValueError(f"starts laid out for margin {fingers.margin}, not the stacked check's {self._near.margin} (layout_margin)")
        near = self._near
        # Counts are never negative: both fingers are clear exactly when their bits are all 0.
        hits = np.bitwise_or(near.between(fingers.gap_below, fingers.finger_below), near.between(fingers.finger_above, fingers.gap_above))
        result: np.ndarray = (hits == 0) & (fingers.outer <= self._limits.take(fingers.at))
        return result


def stacked_collision_check(
    scene: RotatedScene, geometry: FingerGeometry, gripper: GripperSpec, descent_margin: float, unknown: np.ndarray | None = None
) -> StackedCollisionCheck:
    """The :class:`StackedCollisionCheck` of ``scene``'s heights for one footprint, built once
    and kept with the scene (as :func:`collision_check`); ``unknown`` is the same observation's
    :func:`unknown_in_bins` or None."""
    key = ("footprints.stacked_collision_check", geometry, gripper, float(descent_margin), unknown is not None)
    return scene.memo(key, lambda: StackedCollisionCheck(scene.nearest, scene.shape, geometry, gripper, descent_margin, unknown))


def stacked_capture_hits(rot_cells: np.ndarray, fingers: StackedFingers) -> np.ndarray:
    """:func:`capture_hits` of every bin at once: ``rot_cells`` (16, P, P) bool, map k the
    object's graspable cells in bin k's frame; (n,) int, one per start of ``fingers``, each at
    its own ``inner``."""
    if fingers.inner.size and (int(fingers.inner.min()) < 0 or int(fingers.inner.max()) >= min(fingers.geometry.margin, fingers.margin)):
        raise ValueError(
            f"finger rows inner={int(fingers.inner.min())}..{int(fingers.inner.max())} are outside 0..{min(fingers.geometry.margin, fingers.margin) - 1}"
        )
    return StackedRowSums(rot_cells, fingers.geometry.end_cols, fingers.margin).between(fingers.gap_above, fingers.gap_below)


def stacked_finger_descent_hits(rot_cells: np.ndarray, fingers: StackedFingers) -> np.ndarray:
    """:func:`finger_descent_hits` of every bin at once (``rot_cells`` (16, P, P) bool); (n,)."""
    fingers.check_rows(fingers.geometry.grow + 1)
    g = fingers.geometry
    sums = StackedRowSums(rot_cells, (g.pad_cols[0] - g.grow, g.pad_cols[1] + g.grow), fingers.margin)
    return np.add(sums.between(fingers.gap_below, fingers.finger_below), sums.between(fingers.finger_above, fingers.gap_above), dtype=np.int32)


def stacked_finger_sweep_hits(rot_cells: np.ndarray, fingers: StackedFingers) -> np.ndarray:
    """:func:`finger_sweep_hits` of every bin at once (``rot_cells`` (16, P, P) bool); (n,)."""
    fingers.check_rows(1)
    sums = StackedRowSums(rot_cells, fingers.geometry.swept_cols, fingers.margin)
    # Rows inner + 1 .. outer either side (no descent margin).
    return np.add(sums.rows(fingers.inner + 1, fingers.outer, fingers), sums.rows(-fingers.outer, -fingers.inner - 1, fingers), dtype=np.int32)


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
