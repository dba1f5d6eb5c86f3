"""Real RGB-D frames in: depth units, heightmaps from one or several cameras, unknown cells
and the table calibration.

A real camera gives a depth image in its own units (a RealSense's z16 stream is uint16
millimetres), intrinsics and, from a hand-eye or fiducial calibration, a camera pose that is
rarely exact about the table. :func:`heightmap_from_frames` turns one or several registered
frames (:class:`RGBDFrame`) into the heightmap the selectors and executors read, with errors
naming the frame for wrong shapes, units and poses that leave the table out of view;
:func:`heightmap_from_rgbd` is its one-frame form. The cells no camera saw (behind an object
seen from the side, outside every view) are unknown, not table: :class:`RGBDHeightmap` gives
them a height (the tallest observed cell around them) and marks them, and
``Observation.unknown`` carries the mark to the selector and the executor (which puts no
finger down on one). :func:`calibrate_table` is the paper's one real-world adaptation: from one
depth image of the table it fits the table plane and extent, and returns a corrected camera
pose (the table top at z = 0, its centre at the origin, DESIGN section 3) with the workspace
bounds that fit on the table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from unveiler.core.geometry import DEFAULT_PIXEL_SIZE, Workspace
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, check_pose, depth_to_points
from unveiler.perception.heightmap import NO_LABEL, CameraView, FusedHeightmap, fill_unseen, fuse_views, unseen_regions

DEPTH_UNITS = ("m", "mm")
# Plausible depths for a tabletop camera; outside them the units are almost surely wrong.
MIN_PLAUSIBLE_DEPTH_M, MAX_PLAUSIBLE_DEPTH_M = 0.05, 10.0


def depth_in_metres(depth: np.ndarray, units: str | None = None) -> np.ndarray:
    """A depth image as float32 metres along the optical axis (0 where missing).

    Args:
        depth: (H, W) integer (default units ``"mm"``, e.g. a RealSense z16 frame) or float
            (default ``"m"``); 0, negative and non-finite values mark missing pixels.
        units: ``"m"`` or ``"mm"``; None takes the default of the dtype.
    Returns:
        (H, W) float32 metres.
    Raises:
        PerceptionError: wrong shape or dtype, unknown units, no valid pixel, or a median depth
            outside 0.05-10 m (the message says which units would fit).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise PerceptionError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if depth.dtype.kind not in "fiu":
        raise PerceptionError(f"depth must be numeric, got dtype {depth.dtype}")
    if units is None:
        units = "mm" if depth.dtype.kind in "iu" else "m"
    if units not in DEPTH_UNITS:
        raise PerceptionError(f"depth units must be one of {DEPTH_UNITS}, got {units!r}")
    metres = depth.astype(np.float32) / np.float32(1000.0 if units == "mm" else 1.0)
    valid = np.isfinite(metres) & (metres > 0)
    if not valid.any():
        raise PerceptionError("depth has no valid pixel (all zero, negative or non-finite)")
    median = float(np.median(metres[valid]))
    if median > MAX_PLAUSIBLE_DEPTH_M:
        hint = " (millimetres? pass units='mm')" if units == "m" else ""
        raise PerceptionError(f"median depth {median:.1f} m is beyond a tabletop camera's range{hint}")
    if median < MIN_PLAUSIBLE_DEPTH_M:
        hint = " (metres read as millimetres? pass units='m')" if units == "mm" else ""
        raise PerceptionError(f"median depth {median:.4f} m is closer than a tabletop camera sees{hint}")
    return np.where(valid, metres, np.float32(0.0))


def _check_color(color: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    if color is None:
        return None
    color = np.asarray(color)
    if color.shape != (*shape, 3) or color.dtype != np.uint8:
        raise PerceptionError(f"color must be {(*shape, 3)} uint8 RGB aligned with the depth image, got {color.shape} {color.dtype}")
    return color


def _view_summary(pose: np.ndarray) -> str:
    eye, axis = pose[:3, 3], pose[:3, 2]
    return f"the camera is at ({eye[0]:+.2f}, {eye[1]:+.2f}, {eye[2]:+.2f}) m looking along ({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f})"


def _bounds_summary(workspace: Workspace) -> str:
    b = workspace.bounds
    return f"x {b[0, 0]:+.2f}..{b[0, 1]:+.2f} m, y {b[1, 0]:+.2f}..{b[1, 1]:+.2f} m, z {b[2, 0]:+.2f}..{b[2, 1]:+.2f} m"


@dataclass(frozen=True)
class RGBDFrame:
    """One registered RGB-D frame: what :func:`heightmap_from_frames` fuses.

    Attributes:
        depth: (H, W) depth image: uint16 millimetres (a RealSense z16 frame) or float metres
            along the optical axis (:func:`depth_in_metres`); 0 or non-finite where missing.
        intrinsics: pinhole intrinsics of the depth image (fx, fy, cx, cy in pixels).
        pose: (4, 4) camera-to-world transform, OpenCV camera axes (x right, y down, z
            forward), in the world frame of DESIGN section 3 (table top at z = 0): every frame
            of one call in the same world (registered).
        color: optional (H, W, 3) uint8 RGB registered to the depth image.
        units: depth units, ``"m"`` or ``"mm"`` (None: by dtype).

    Checked where it is used, so that an error can name the frame.
    """

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    pose: np.ndarray
    color: np.ndarray | None = None
    units: str | None = None


@dataclass(frozen=True)
class RGBDHeightmap(FusedHeightmap):
    """The workspace seen by one or several RGB-D frames, with what none of them saw.

    Attributes:
        heightmap, color, labels, observed: as in :class:`FusedHeightmap`: the highest point
            per cell over every frame (0 where no point fell), its colour (0 without colour),
            ``NO_LABEL`` labels, and whether a point fell in the cell.
        filled: (H, W) float32 metres, ``heightmap`` with every cell where no point fell set
            by :func:`~unveiler.perception.heightmap.fill_unseen` (a gap: its nearest observed
            cells' height; an unknown region: the tallest cell bordering it, so an occlusion
            shadow reads as tall as the object casting it). What
            :attr:`Observation.heightmap <unveiler.core.types.Observation>` takes.
        unknown: (H, W) bool, the cells no frame saw, less the narrow gaps between observed
            cells (:func:`~unveiler.perception.heightmap.unseen_regions`), which read their
            fill and count as seen. What ``Observation.unknown`` takes.
        frame_coverage: per frame, the fraction of the workspace's cells it put a point in.
    """

    filled: np.ndarray
    unknown: np.ndarray
    frame_coverage: tuple[float, ...]

    @property
    def coverage(self) -> float:
        """The fraction of the workspace's cells some frame put a point in."""
        return float(self.observed.mean())


def _frame_view(frame: object, name: str | None) -> CameraView:
    """The checked frame as a CameraView in metres; errors start with ``name`` (e.g.
    ``frames[1]``; None: the frame of :func:`heightmap_from_rgbd`, whose arguments the
    messages name)."""
    if not isinstance(frame, RGBDFrame):
        raise PerceptionError(f"{name or 'frame'} must be an RGBDFrame, got {type(frame).__name__}")
    where = "" if name is None else f"{name}: "
    pose_name = "camera_pose" if name is None else "pose"
    try:
        if not isinstance(frame.intrinsics, CameraIntrinsics):
            raise PerceptionError(f"intrinsics must be CameraIntrinsics, got {type(frame.intrinsics).__name__}")
        metres = depth_in_metres(frame.depth, frame.units)
        pose = check_pose(frame.pose, pose_name)
        color = _check_color(frame.color, metres.shape)
        if metres.shape != (frame.intrinsics.height, frame.intrinsics.width):
            raise PerceptionError(f"depth shape {metres.shape} does not match intrinsics {frame.intrinsics.height} x {frame.intrinsics.width}")
    except PerceptionError as exc:
        if not where:
            raise
        raise PerceptionError(f"{where}{exc}") from None
    return CameraView(metres, frame.intrinsics, pose, color)


def _merge(fused: list[FusedHeightmap]) -> FusedHeightmap:
    """Per cell, the highest of the frames' heightmaps (ties: the later frame, as
    :func:`~unveiler.perception.heightmap.heightmap_from_points` keeps the later point) with
    its colour: the fusion of every frame's points at once."""
    if len(fused) == 1:
        return fused[0]
    observed = np.stack([f.observed for f in fused])
    heights = np.where(observed, np.stack([f.heightmap for f in fused]), -np.inf)
    last = len(fused) - 1 - np.argmax(heights[::-1], axis=0)
    seen = np.any(observed, axis=0).astype(bool)
    heightmap = np.where(seen, np.take_along_axis(heights, last[None], axis=0)[0], 0.0).astype(np.float32)
    color = np.take_along_axis(np.stack([f.color for f in fused]), last[None, ..., None], axis=0)[0]
    color = np.where(seen[..., None], color, 0).astype(np.uint8)
    return FusedHeightmap(heightmap, color, np.full(heightmap.shape, NO_LABEL, dtype=np.int32), seen)


def _fuse_frames(frames: Sequence[object], names: Sequence[str | None], workspace: Workspace | None, min_coverage: float, close_radius: int) -> RGBDHeightmap:
    """:func:`heightmap_from_frames` of ``frames``, whose errors start with ``names``."""
    if not 0 <= min_coverage <= 1:
        raise PerceptionError(f"min_coverage must be a fraction in [0, 1], got {min_coverage}")
    if isinstance(close_radius, (bool, np.bool_)) or not isinstance(close_radius, (int, np.integer)) or close_radius < 0:
        raise PerceptionError(f"close_radius must be a non-negative integer (cells), got {close_radius!r}")
    if len(frames) == 0:
        raise PerceptionError("heightmap_from_frames needs at least one RGBDFrame")
    workspace = workspace or Workspace()
    views = [_frame_view(frame, name) for frame, name in zip(frames, names)]
    with_color = [i for i, view in enumerate(views) if view.color is not None]
    if with_color and len(with_color) != len(views):
        without = [i for i in range(len(views)) if i not in with_color]
        raise PerceptionError(f"frames {with_color} have colour and frames {without} do not: give every frame its colour, or none")
    # One frame at a time, so that a frame that sees none of the workspace is named.
    fused = [fuse_views([view], workspace) for view in views]
    coverage = [float(f.observed.mean()) for f in fused]
    if len(views) > 1 and min_coverage > 0:
        for i, (view, share) in enumerate(zip(views, coverage)):
            if share == 0:
                raise PerceptionError(
                    f"frames[{i}] puts none of its depth points in the workspace ({_bounds_summary(workspace)}): its pose is wrong, "
                    f"in another world frame, or it looks elsewhere; {_view_summary(view.pose)}"
                )
    merged = _merge(fused)
    total = float(merged.observed.mean())
    if total < min_coverage:
        if len(views) == 1:
            raise PerceptionError(
                f"only {total:.0%} of the workspace's cells ({_bounds_summary(workspace)}) got a depth point: the pose puts the table out of view, "
                f"or the bounds or the pose's frame are wrong; {_view_summary(views[0].pose)} (calibrate_table fits the table from this image)"
            )
        shares = ", ".join(f"frames[{i}] {share:.0%}" for i, share in enumerate(coverage))
        raise PerceptionError(
            f"only {total:.0%} of the workspace's cells ({_bounds_summary(workspace)}) got a depth point from any frame ({shares}): "
            "the poses put the table out of view, or the bounds or the poses' frame are wrong (calibrate_table fits the table from a frame)"
        )
    unknown = unseen_regions(merged.observed, int(close_radius))
    filled = fill_unseen(merged.heightmap, merged.observed, unknown)
    return RGBDHeightmap(merged.heightmap, merged.color, merged.labels, merged.observed, filled, unknown, tuple(coverage))


def heightmap_from_frames(
    frames: RGBDFrame | Sequence[RGBDFrame],
    workspace: Workspace | None = None,
    min_coverage: float = 0.2,
    close_radius: int = 1,
) -> RGBDHeightmap:
    """One or several registered RGB-D frames to the heightmap of the workspace, with the cells
    no frame saw marked unknown.

    Each frame is back-projected on its own (:func:`~unveiler.perception.heightmap.fuse_views`)
    and the frames are fused cell by cell (the highest point wins, as for one frame). A cell no
    frame put a point in is unknown (an occlusion shadow behind an object, a part of the
    workspace out of view), except the gaps at most ``2 * close_radius`` cells wide between
    observed cells: with 5 mm cells a 1 cm gap is where a distant or grazing camera's pixels
    land further apart than a cell, or a dropped pixel, too narrow to hide an object. Every
    cell without a point gets a height (:attr:`RGBDHeightmap.filled`): a gap its nearest
    observed cells', an unknown region the tallest cell around it.

    Args:
        frames: one :class:`RGBDFrame` or a sequence of them, their poses in one world frame.
        workspace: bounds and pixel size (default: the 0.5 m square at 5 mm).
        min_coverage: the least fraction of workspace cells that must receive a depth point
            from some frame; below it the poses (or the bounds) are taken to leave the table
            out of view. With several frames, each must also put some point in the workspace
            (unless ``min_coverage`` is 0, which turns both checks off).
        close_radius: unseen gaps at most twice this many cells wide between observed cells
            count as seen (:func:`~unveiler.perception.heightmap.unseen_regions`; 0: none does).
    Returns:
        :class:`RGBDHeightmap` ((H', W') heightmaps, colour, observed and unknown cells).
    Raises:
        PerceptionError: a frame's depth, units, intrinsics, pose or colour is wrong (the
            message starts with ``frames[i]``), some frames have colour and some do not, or the
            coverage checks fail.
    """
    if isinstance(frames, RGBDFrame):
        return _fuse_frames([frames], ["frame"], workspace, min_coverage, close_radius)
    sequence = list(frames)
    return _fuse_frames(sequence, [f"frames[{i}]" for i in range(len(sequence))], workspace, min_coverage, close_radius)


def heightmap_from_rgbd(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_pose: np.ndarray,
    workspace: Workspace | None = None,
    color: np.ndarray | None = None,
    units: str | None = None,
    min_coverage: float = 0.2,
    close_radius: int = 1,
) -> RGBDHeightmap:
    """One RGB-D frame to the heightmap and colour map of the workspace:
    :func:`heightmap_from_frames` of one :class:`RGBDFrame`.

    Args:
        depth: (H, W) depth image (:func:`depth_in_metres` for units).
        intrinsics: pinhole intrinsics of the depth image (fx, fy, cx, cy in pixels).
        camera_pose: (4, 4) camera-to-world transform, OpenCV camera axes (x right, y down, z
            forward), the world frame of DESIGN section 3 (table top at z = 0).
        workspace: bounds and pixel size (default: the 0.5 m square at 5 mm).
        color: optional (H, W, 3) uint8 RGB registered to the depth image.
        units: depth units, ``"m"`` or ``"mm"`` (None: by dtype).
        min_coverage: the least fraction of workspace cells that must receive a depth point;
            below it the pose (or the bounds) is taken to leave the table out of view.
        close_radius: as for :func:`heightmap_from_frames`.
    Returns:
        :class:`RGBDHeightmap` (a :class:`~unveiler.perception.heightmap.FusedHeightmap`:
        heightmap (H', W') metres above the table, colour, observed cells; with the filled
        heightmap and the unknown cells).
    """
    return _fuse_frames([RGBDFrame(depth, intrinsics, camera_pose, color, units)], [None], workspace, min_coverage, close_radius)


@dataclass(frozen=True)
class TableCalibration:
    """The table fitted in one depth image.

    Attributes:
        camera_pose: (4, 4) corrected camera-to-world transform: in its world frame the table
            top is the plane z = 0 with +z towards the camera and the origin at the centre of the
            table's visible extent; x keeps the direction of the given world's x.
        bounds: (3, 2) workspace bounds in that frame: the largest centred box (a square with
            ``square``) inside the table's visible extent, z from 0 to ``height``.
        table_extent: (2, 2) [[xmin, xmax], [ymin, ymax]] of the table points in that frame.
        normal: (3,) unit normal of the table in the given world frame.
        inlier_fraction: share of the central window's valid depth pixels on the plane.
        rms_error: root-mean-square distance of the inliers to the plane, metres.
    """

    camera_pose: np.ndarray
    bounds: np.ndarray
    table_extent: np.ndarray
    normal: np.ndarray
    inlier_fraction: float
    rms_error: float

    def workspace(self, pixel_size: float = DEFAULT_PIXEL_SIZE) -> Workspace:
        return Workspace(self.bounds, pixel_size)


def _rotation_onto_z(normal: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are the new axes: z = ``normal``, x = ``x_hint`` projected
    onto the plane (another axis when it is parallel to the normal), y = z x x."""
    z = normal / np.linalg.norm(normal)
    x = x_hint - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _ransac_plane(cloud: np.ndarray, rng: np.random.Generator, iterations: int, threshold: float) -> np.ndarray | None:
    """(M,) bool: the inliers (within ``threshold`` metres) of the plane through three of the
    (M, 3) ``cloud`` points that holds the most, over ``iterations`` random triples; None when
    every triple is collinear."""
    best_inliers, best_count = None, -1
    for _ in range(iterations):
        a, b, c = cloud[rng.choice(len(cloud), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        inliers = np.abs((cloud - a) @ normal) < threshold
        count = int(inliers.sum())
        if count > best_count:
            best_inliers, best_count = inliers, count
    return best_inliers


def _supported_planes(
    cloud: np.ndarray, rng: np.random.Generator, iterations: int, threshold: float, min_first: float, min_others: float, max_planes: int
) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], float | None]:
    """Up to ``max_planes`` planes fitted in turn to the (M, 3) ``cloud``, each on the points the
    earlier ones left, the first holding at least ``min_first`` of all M points and the others
    ``min_others``: per plane its inliers ((M,) bool), the centroid and the unit normal of their
    least-squares plane. Also the share of the points the first fit holds (None when every
    triple was collinear)."""
    planes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    first: float | None = None
    left = np.arange(len(cloud))
    while len(planes) < max_planes:
        need = (min_others if planes else min_first) * len(cloud)
        if len(left) < max(3, need):
            break
        inliers = _ransac_plane(cloud[left], rng, iterations, threshold)
        if inliers is None:
            break
        count = int(inliers.sum())
        first = count / len(cloud) if first is None else first
        if count < need:
            break
        on_plane = np.zeros(len(cloud), dtype=bool)
        on_plane[left[inliers]] = True
        fitted = cloud[on_plane]
        centroid = fitted.mean(axis=0)
        _, _, vt = np.linalg.svd(fitted - centroid, full_matrices=False)
        planes.append((on_plane, centroid, vt[2]))
        left = left[~inliers]
    return planes, first


def calibrate_table(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_pose: np.ndarray,
    rng: np.random.Generator,
    units: str | None = None,
    threshold: float = 0.005,
    iterations: int = 300,
    height: float = 0.30,
    square: bool = True,
    max_points: int = 20000,
    min_inlier_fraction: float = 0.3,
    fit_window: float = 0.5,
    max_tilt: float = 30.0,
    max_planes: int = 4,
    min_table_fraction: float = 0.1,
) -> TableCalibration:
    """Fit the table plane and extent in one depth image of the table (objects may lie on it).

    RANSAC over the world points of the valid pixels in the middle of the image
    (``fit_window``; ``iterations`` random triples, inliers within ``threshold`` metres), then a
    least-squares refit on the inliers. Written with numpy rather than a point-cloud library
    (Open3D's ``segment_plane`` does the same) to keep the dependencies of DESIGN section 8.
    The extent is the 1st-99th percentile of the inliers' coordinates in the table frame,
    robust to stray points on the plane beyond the table.

    Which plane is the table: the plane with the most inliers is not always it. A camera 1.2 m
    away at 30-45 degrees elevation with a RealSense-like 58 degree field of view sees two to
    four times as much floor as table even in the middle of the image
    (tests/perception/test_multiview.py), and the floor then wins. So up to ``max_planes``
    planes are fitted in turn, each on the points the earlier ones left (the first must hold
    ``min_inlier_fraction`` of the window's points, the others ``min_table_fraction``). Of those
    whose normal lies within ``max_tilt`` degrees of the given world's z (the pose is rough,
    not arbitrary), a plane with another one less than ``height`` beyond it (further from the
    camera) is an object's top; the nearest to the camera of the rest is the table: the floor
    lies beyond it.

    Args:
        depth, intrinsics, camera_pose, units: the frame, as for :func:`heightmap_from_rgbd`;
            the pose only needs to be roughly right (the fit corrects height and tilt).
        rng: randomness of the RANSAC samples.
        threshold: metres from the plane that count as on it.
        height: z extent of the returned bounds, metres: also the tallest object, which tells
            an object's top from the table below it.
        square: make the bounds a square (the paper's 0.5 m x 0.5 m workspace is one).
        max_points: points sampled for the fit.
        min_inlier_fraction: below it there is no dominant plane (the table is not in view).
        fit_window: side of the central image window the plane is fitted in, as a fraction of
            the image's sides (the camera must look at the table).
        max_tilt: degrees between the table's normal and the given world's z axis beyond
            which a plane is not the table (a wall); the given pose may be off by less.
        max_planes: planes fitted in turn to tell the table from the floor below it.
        min_table_fraction: the least share of the window's points the table's plane holds
            when another plane holds more (the floor seen from afar); at most
            ``min_inlier_fraction`` is used.
    """
    metres = depth_in_metres(depth, units)
    pose = check_pose(camera_pose)
    if not 0 < fit_window <= 1:
        raise PerceptionError(f"fit_window must be a fraction in (0, 1], got {fit_window}")
    if not 0 < max_tilt <= 90:
        raise PerceptionError(f"max_tilt must be degrees in (0, 90], got {max_tilt}")
    if isinstance(max_planes, (bool, np.bool_)) or not isinstance(max_planes, (int, np.integer)) or max_planes < 1:
        raise PerceptionError(f"max_planes must be a positive integer, got {max_planes!r}")
    if not 0 < min_table_fraction <= 1:
        raise PerceptionError(f"min_table_fraction must be a fraction in (0, 1], got {min_table_fraction}")
    points, valid = depth_to_points(metres, intrinsics, pose)
    # The plane is fitted in the central window only: the camera looks at the table, so the
    # table fills the middle of the image, while the floor or a wall beyond its edges can take
    # more of the whole image than the table does.
    h, w = metres.shape
    rows = slice(int(round(h * (1 - fit_window) / 2)), int(round(h * (1 + fit_window) / 2)))
    cols = slice(int(round(w * (1 - fit_window) / 2)), int(round(w * (1 + fit_window) / 2)))
    cloud = points[rows, cols][valid[rows, cols]].astype(np.float64)
    if len(cloud) < 3:
        raise PerceptionError("calibrate_table needs at least three valid depth pixels in the middle of the image")
    if len(cloud) > max_points:
        cloud = cloud[rng.choice(len(cloud), max_points, replace=False)]
    planes, first = _supported_planes(cloud, rng, iterations, threshold, min_inlier_fraction, min(min_table_fraction, min_inlier_fraction), max_planes)
    if first is None:
        raise PerceptionError("calibrate_table found no plane: the valid depth points are collinear")
    if not planes:
        raise PerceptionError(
            f"no dominant plane: the best fit holds {first:.0%} of the depth points in the middle of the image (needs {min_inlier_fraction:.0%}); is the table in view? {_view_summary(pose)}"
        )
    tilts = [float(np.degrees(np.arccos(min(1.0, abs(normal[2]))))) for _, _, normal in planes]
    level = [plane for plane, tilt in zip(planes, tilts) if tilt <= max_tilt]
    if not level:
        raise PerceptionError(
            f"no table plane: the planes in the middle of the image are tilted {', '.join(f'{t:.0f}' for t in tilts)} degrees "
            f"from the given world's z (at most {max_tilt:g}): is the pose's z up? {_view_summary(pose)}"
        )
    # Distance from the camera to each level plane; one with another plane beyond it by more
    # than the fit's noise (two fits of one surface) and less than the tallest object is an
    # object's top.
    reach = [abs(float(np.dot(pose[:3, 3] - centroid, normal))) for _, centroid, normal in level]
    tops = [any(2 * threshold < other - mine < height for other in reach) for mine in reach]
    table = [(distance, plane) for distance, plane, top in zip(reach, level, tops) if not top]  # never empty: nothing lies beyond the farthest
    best_inliers, centroid, normal = min(table, key=lambda item: item[0])[1]  # the nearest: the floor lies beyond the table
    fraction = int(best_inliers.sum()) / len(cloud)
    # The extent comes from every pixel on the refitted plane, not only the central window.
    everything = points[valid].astype(np.float64)
    table = everything[np.abs((everything - centroid) @ normal) < threshold]
    centroid = table.mean(axis=0)
    _, _, vt = np.linalg.svd(table - centroid, full_matrices=False)
    normal = vt[2]
    if np.dot(pose[:3, 3] - centroid, normal) < 0:  # +z towards the camera, as the table's up
        normal = -normal
    rms = float(np.sqrt(np.mean(((table - centroid) @ normal) ** 2)))
    rotation = _rotation_onto_z(normal, np.array([1.0, 0.0, 0.0]))
    in_plane = (table - centroid) @ rotation.T
    lo, hi = np.percentile(in_plane[:, :2], 1, axis=0), np.percentile(in_plane[:, :2], 99, axis=0)
    centre = (lo + hi) / 2
    origin = centroid + rotation[:2].T @ centre  # the table-top centre, world frame
    world_to_table = np.eye(4)
    world_to_table[:3, :3] = rotation
    world_to_table[:3, 3] = -rotation @ origin
    half = (hi - lo) / 2
    if square:
        half = np.full(2, half.min())
    bounds = np.array([[-half[0], half[0]], [-half[1], half[1]], [0.0, height]])
    extent = np.stack([lo - centre, hi - centre])
    if not math.isfinite(rms) or np.any(half <= 0):
        raise PerceptionError("calibrate_table found a degenerate table extent")
    return TableCalibration(world_to_table @ pose, bounds, extent.T, normal, float(fraction), rms)
