"""Pinhole camera model: depth images to point clouds in the world frame.

Conventions: the camera frame is OpenCV's (x right, y down, z along the optical axis);
``camera_pose`` is the 4 x 4 homogeneous transform from camera to world coordinates; depth is
the z coordinate in the camera frame in metres (not the length of the ray). A simulator with
OpenGL conventions converts its view matrix before calling this (the sim package does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


class PerceptionError(ValueError):
    """Bad input to a perception function; the message names the argument and the problem."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for a ``width`` x ``height`` image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise PerceptionError(f"CameraIntrinsics.{name} must be a positive focal length in pixels, got {value}")
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise PerceptionError(f"CameraIntrinsics.{name} must be finite, got {getattr(self, name)}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value > 0):
                raise PerceptionError(f"CameraIntrinsics.{name} must be a positive integer, got {value!r}")

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> CameraIntrinsics:
        """Square-pixel intrinsics from a vertical field of view, principal point at the centre."""
        if not 0 < fov_y_deg < 180:
            raise PerceptionError(f"fov_y_deg must be in (0, 180), got {fov_y_deg}")
        f = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
        return cls(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)


def check_pose(camera_pose: np.ndarray, name: str = "camera_pose") -> np.ndarray:
    """(4, 4) float64 rigid transform, or PerceptionError saying what is wrong with it."""
    pose = np.asarray(camera_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise PerceptionError(f"{name} must be a 4 x 4 homogeneous transform, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise PerceptionError(f"{name} has NaN or infinite entries")
    if not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise PerceptionError(f"{name} last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0:
        raise PerceptionError(f"{name} rotation block is not a proper rotation (orthonormal, det +1)")
    return pose


def depth_to_points(depth: np.ndarray, intrinsics: CameraIntrinsics, camera_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image to world points.

    Args:
        depth: (H, W) float depth in metres along the optical axis; values <= 0 or non-finite
            mark missing measurements.
        intrinsics: the camera's intrinsics (H, W must match ``depth``).
        camera_pose: (4, 4) camera-to-world transform (OpenCV camera axes).
    Returns:
        points: (H, W, 3) float32 world (x, y, z) in metres (garbage where not ``valid``).
        valid: (H, W) bool, True where the pixel had a measurement.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise PerceptionError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if depth.dtype.kind not in "fiu":
        raise PerceptionError(f"depth must be numeric metres, got dtype {depth.dtype}")
    if depth.dtype.kind in "iu":
        raise PerceptionError(f"depth has integer dtype {depth.dtype}; convert to float metres first (e.g. millimetres / 1000)")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise PerceptionError(f"depth shape {depth.shape} does not match intrinsics {intrinsics.height} x {intrinsics.width}")
    pose = check_pose(camera_pose)
    z = depth.astype(np.float32)
    valid = np.isfinite(z) & (z > 0)
    z[~valid] = 0.0
    # Ray directions of the pixel grid (x/z, y/z) are separable: one row vector, one column vector.
    ray_x = ((np.arange(intrinsics.width, dtype=np.float32) - intrinsics.cx) / intrinsics.fx)[None, :]
    ray_y = ((np.arange(intrinsics.height, dtype=np.float32) - intrinsics.cy) / intrinsics.fy)[:, None]
    rotation = pose[:3, :3].astype(np.float32)
    translation = pose[:3, 3].astype(np.float32)
    world = np.empty((*depth.shape, 3), dtype=np.float32)
    for axis in range(3):
        # World coordinate = R[axis] . (ray_x * z, ray_y * z, z) + t[axis], without a (H, W, 3) temporary per term.
        coefficient = rotation[axis, 0] * ray_x + rotation[axis, 1] * ray_y + rotation[axis, 2]
        world[..., axis] = coefficient * z + translation[axis]
    return world, valid


def look_at_pose(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world pose of a camera at ``eye`` looking at ``target`` (OpenCV axes:
    z toward the target, x to the right of the image, y down the image)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise PerceptionError("look_at_pose: eye and target coincide")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: any perpendicular works; pick world +y as image-down's opposite
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose
