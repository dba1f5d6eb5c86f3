"""Real RGB-D frames in: depth units, one-camera heightmaps and the table calibration.

A real camera gives a depth image in its own units (a RealSense's z16 stream is uint16
millimetres), intrinsics and, from a hand-eye or fiducial calibration, a camera pose that is
rarely exact about the table. :func:`heightmap_from_rgbd` turns one frame into the heightmap
the selectors and executors read, with errors for wrong shapes, units and poses that leave the
table out of view. :func:`calibrate_table` is the paper's one real-world adaptation: from one
depth image of the table it fits the table plane and extent, and returns a corrected camera
pose (the table top at z = 0, its centre at the origin, DESIGN section 3) with the workspace
bounds that fit on the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from unveiler.core.geometry import DEFAULT_PIXEL_SIZE, Workspace
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, check_pose, depth_to_points
from unveiler.perception.heightmap import CameraView, FusedHeightmap, fuse_views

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


def heightmap_from_rgbd(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_pose: np.ndarray,
    workspace: Workspace | None = None,
    color: np.ndarray | None = None,
    units: str | None = None,
    min_coverage: float = 0.2,
) -> FusedHeightmap:
    """One RGB-D frame to the heightmap and colour map of the workspace.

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
    Returns:
        :class:`~unveiler.perception.heightmap.FusedHeightmap` (heightmap (H', W') metres above
        the table, colour, observed cells).
    """
    metres = depth_in_metres(depth, units)
    pose = check_pose(camera_pose)
    color = _check_color(color, metres.shape)
    if metres.shape != (intrinsics.height, intrinsics.width):
        raise PerceptionError(f"depth shape {metres.shape} does not match intrinsics {intrinsics.height} x {intrinsics.width}")
    if not 0 <= min_coverage <= 1:
        raise PerceptionError(f"min_coverage must be a fraction in [0, 1], got {min_coverage}")
    workspace = workspace or Workspace()
    fused = fuse_views([CameraView(metres, intrinsics, pose, color)], workspace)
    coverage = float(fused.observed.mean())
    if coverage < min_coverage:
        b = workspace.bounds
        raise PerceptionError(
            f"only {coverage:.0%} of the workspace's cells (x {b[0, 0]:+.2f}..{b[0, 1]:+.2f} m, y {b[1, 0]:+.2f}..{b[1, 1]:+.2f} m, "
            f"z {b[2, 0]:+.2f}..{b[2, 1]:+.2f} m) got a depth point: the pose puts the table out of view, or the bounds or "
            f"the pose's frame are wrong; {_view_summary(pose)} (calibrate_table fits the table from this image)"
        )
    return fused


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
) -> TableCalibration:
    """Fit the table plane and extent in one depth image of the table (objects may lie on it).

    RANSAC over the world points of the valid pixels in the middle of the image
    (``fit_window``; ``iterations`` random triples, inliers within ``threshold`` metres), then a
    least-squares refit on the inliers; the plane with the most inliers is the table. Written with numpy rather than a point-cloud library (Open3D's
    ``segment_plane`` does the same) to keep the dependencies of DESIGN section 8. The extent
    is the 1st-99th percentile of the inliers' coordinates in the table frame, robust to
    stray points on the plane beyond the table.

    Args:
        depth, intrinsics, camera_pose, units: the frame, as for :func:`heightmap_from_rgbd`;
            the pose only needs to be roughly right (the fit corrects height and tilt).
        rng: randomness of the RANSAC samples.
        threshold: metres from the plane that count as on it.
        height: z extent of the returned bounds, metres.
        square: make the bounds a square (the paper's 0.5 m x 0.5 m workspace is one).
        max_points: points sampled for the fit.
        min_inlier_fraction: below it there is no dominant plane (the table is not in view).
        fit_window: side of the central image window the plane is fitted in, as a fraction of
            the image's sides (the camera must look at the table).
    """
    metres = depth_in_metres(depth, units)
    pose = check_pose(camera_pose)
    if not 0 < fit_window <= 1:
        raise PerceptionError(f"fit_window must be a fraction in (0, 1], got {fit_window}")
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
    if best_inliers is None:
        raise PerceptionError("calibrate_table found no plane: the valid depth points are collinear")
    fraction = best_count / len(cloud)
    if fraction < min_inlier_fraction:
        raise PerceptionError(
            f"no dominant plane: the best fit holds {fraction:.0%} of the depth points in the middle of the image (needs {min_inlier_fraction:.0%}); is the table in view? {_view_summary(pose)}"
        )
    fitted = cloud[best_inliers]
    centroid = fitted.mean(axis=0)
    _, _, vt = np.linalg.svd(fitted - centroid, full_matrices=False)
    normal = vt[2]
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
