"""Simulated RGB-D cameras and the observation they give, through ``unveiler.perception``.

A :class:`SimCamera` is a pinhole camera described as a real one is (intrinsics and a
camera-to-world pose in OpenCV axes); it renders depth, colour and the simulator's
segmentation with PyBullet's CPU renderer. The heightmap is then built by exactly the code a
real camera uses: back-projection and fusion in :mod:`unveiler.perception`.

Default rig (the paper's dual-camera setup, positions from the authors' code): a top camera
at (0, 0, 0.5) m and a front camera at (0, 0.5, 0.5) m, both aimed at the table centre.
Resolution 256 x 256 at fx = fy = 230 px: from 0.5 m it covers +-0.28 m (the whole 0.5 m
table) at about 2.2 mm per pixel, so every 5 mm heightmap cell gets about five samples from
the top view. (``benchmarks/test_sim_speed.py`` times the renderer at several sizes.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet

from unveiler.perception import CameraIntrinsics, CameraView, look_at_pose
from unveiler.sim.world import World

NEAR, FAR = 0.01, 2.0
"""Clipping planes of the renderer, metres."""
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes: y up, looking along -z


@dataclass(frozen=True)
class SimCamera:
    """A camera in the simulated world.

    Attributes:
        intrinsics: square pixels and a centred principal point (cx = (w - 1) / 2,
            cy = (h - 1) / 2), which is what PyBullet's projection can render.
        pose: (4, 4) camera-to-world, OpenCV axes.
    """

    intrinsics: CameraIntrinsics
    pose: np.ndarray

    def __post_init__(self) -> None:
        k = self.intrinsics
        if not math.isclose(k.fx, k.fy) or not math.isclose(k.cx, (k.width - 1) / 2) or not math.isclose(k.cy, (k.height - 1) / 2):
            raise ValueError("SimCamera needs fx == fy and a centred principal point (PyBullet's projection model)")

    @classmethod
    def looking_at(cls, eye, target=(0.0, 0.0, 0.0), width: int = 256, height: int = 256, focal: float = 230.0) -> SimCamera:
        intrinsics = CameraIntrinsics(fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
        return cls(intrinsics, look_at_pose(eye, target))

    @classmethod
    def orbit(
        cls,
        elevation: float,
        azimuth: float,
        distance: float,
        target=(0.0, 0.0, 0.0),
        width: int = 640,
        height: int = 480,
        focal: float = 450.0,
    ) -> SimCamera:
        """A camera on a sphere about ``target`` looking at it: ``elevation`` (radians, pi/2 =
        straight down, 0 = level with the table), ``azimuth`` (radians, counter-clockwise about
        +z from +x: where the camera stands, seen from the target) and ``distance`` (metres)."""
        if not 0 < elevation <= math.pi / 2 + 1e-9:
            raise ValueError(f"SimCamera.orbit: elevation must be in (0, pi/2] radians, got {elevation}")
        if not distance > 0:
            raise ValueError(f"SimCamera.orbit: distance must be positive metres, got {distance}")
        target = np.asarray(target, dtype=np.float64)
        direction = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
        return cls.looking_at(target + distance * direction, target, width=width, height=height, focal=focal)

    def view_matrix(self) -> list[float]:
        """PyBullet's view matrix (world -> OpenGL camera), column-major."""
        world_from_gl = self.pose @ _GL_FROM_CV
        return np.linalg.inv(world_from_gl).T.ravel().tolist()

    def projection_matrix(self) -> list[float]:
        k = self.intrinsics
        fov_y = math.degrees(2 * math.atan(k.height / (2 * k.fy)))
        return list(pybullet.computeProjectionMatrixFOV(fov_y, k.width / k.height, NEAR, FAR))

    def render(self, world: World, lighting: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth (H, W) float32 metres along the optical axis, colour (H, W, 3) uint8 and
        segmentation (H, W) int32 (body id; -1 for background).

        ``lighting``: optional keyword arguments of PyBullet's ``getCameraImage`` for the light
        (``lightDirection``, ``lightColor``, ``lightAmbientCoeff``, ``lightDiffuseCoeff``,
        ``lightSpecularCoeff``, ``shadow``); None renders with the renderer's default light and
        no shadow."""
        k = self.intrinsics
        light = {"shadow": 0, **(lighting or {})}
        _, _, rgba, depth_buffer, segmentation = world.client.getCameraImage(
            k.width, k.height, self.view_matrix(), self.projection_matrix(), renderer=pybullet.ER_TINY_RENDERER, **light
        )
        depth_buffer = np.asarray(depth_buffer, dtype=np.float64).reshape(k.height, k.width)
        depth = FAR * NEAR / (FAR - (FAR - NEAR) * depth_buffer)
        colour = np.asarray(rgba, dtype=np.uint8).reshape(k.height, k.width, 4)[..., :3]
        return depth.astype(np.float32), np.ascontiguousarray(colour), np.asarray(segmentation, dtype=np.int32).reshape(k.height, k.width)

    def view(self, world: World, object_bodies: set[int]) -> CameraView:
        """A :class:`CameraView` with labels = body id for object pixels, -1 elsewhere."""
        depth, colour, segmentation = self.render(world)
        labels = np.where(np.isin(segmentation, list(object_bodies)), segmentation, -1).astype(np.int32)
        depth = np.where(depth < FAR * 0.999, depth, 0.0).astype(np.float32)  # background: no measurement
        return CameraView(depth, self.intrinsics, self.pose, color=colour, labels=labels)


def default_cameras(width: int = 256, height: int = 256, focal: float = 230.0) -> tuple[SimCamera, SimCamera]:
    """The top and front cameras of the default rig."""
    return (
        SimCamera.looking_at((0.0, 0.0, 0.5), width=width, height=height, focal=focal),
        SimCamera.looking_at((0.0, 0.5, 0.5), width=width, height=height, focal=focal),
    )
