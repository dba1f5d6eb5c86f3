"""Workspace geometry: pixel <-> world conversions, rotation bins and the gripper's dimensions.

Frames and units follow DESIGN section 3: world origin at the table-top centre, z up, metres and
radians. A heightmap pixel (row r, col c) has its centre at

    x = xmin + (c + 0.5) * pixel_size,    y = ymax - (r + 0.5) * pixel_size

so row 0 is the far (+y) edge and columns grow with +x. Pure numpy: no simulator, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

N_ROTATIONS = 16
"""Number of push-direction bins; bin k means theta = k * pi / 8 (counter-clockwise from +x)."""

ROTATION_STEP = 2.0 * math.pi / N_ROTATIONS

DEFAULT_BOUNDS = ((-0.25, 0.25), (-0.25, 0.25), (0.0, 0.30))
"""Workspace bounds [[xmin, xmax], [ymin, ymax], [zmin, zmax]] in metres (the paper's 0.5 m table)."""

DEFAULT_PIXEL_SIZE = 0.005
"""Heightmap resolution in metres per pixel (100 x 100 over the default workspace)."""


def bin_angle(rotation_bin: int) -> float:
    """Angle in radians, in [0, 2 pi), of rotation bin ``rotation_bin`` (0..15)."""
    if not 0 <= int(rotation_bin) < N_ROTATIONS:
        raise ValueError(f"rotation_bin must be in [0, {N_ROTATIONS}), got {rotation_bin}")
    return int(rotation_bin) * ROTATION_STEP


def angle_bin(angle: float) -> int:
    """Nearest rotation bin (0..15) of an angle in radians (any value; wrapped to [0, 2 pi))."""
    if not math.isfinite(angle):
        raise ValueError(f"angle must be finite, got {angle}")
    return int(round(wrap_angle(angle) / ROTATION_STEP)) % N_ROTATIONS


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [0, 2 pi)."""
    return float(angle) % (2.0 * math.pi)


def angle_difference(a: float, b: float) -> float:
    """Smallest signed difference a - b in radians, in [-pi, pi)."""
    return (float(a) - float(b) + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Workspace:
    """The box the heightmap covers, and its pixel grid.

    Attributes:
        bounds: (3, 2) float64 [[xmin, xmax], [ymin, ymax], [zmin, zmax]] in metres, world frame.
        pixel_size: edge of one heightmap cell in metres.
    """

    bounds: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_BOUNDS, dtype=np.float64))
    pixel_size: float = DEFAULT_PIXEL_SIZE

    def __post_init__(self) -> None:
        raw = np.asarray(self.bounds)
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"bounds must be real numbers of metres, got dtype {raw.dtype}")
        bounds = raw.astype(np.float64)
        if bounds.shape != (3, 2):
            raise ValueError(f"bounds must have shape (3, 2) [[xmin, xmax], [ymin, ymax], [zmin, zmax]], got {bounds.shape}")
        if not np.all(np.isfinite(bounds)):
            raise ValueError(f"bounds must be finite, got {bounds.tolist()}")
        if not np.all(bounds[:, 1] > bounds[:, 0]):
            raise ValueError(f"bounds need min < max on every axis, got {bounds.tolist()}")
        size = float(self.pixel_size)
        if not (math.isfinite(size) and size > 0):
            raise ValueError(f"pixel_size must be a positive number of metres, got {self.pixel_size}")
        bounds.flags.writeable = False
        object.__setattr__(self, "bounds", bounds)
        object.__setattr__(self, "pixel_size", size)

    @property
    def shape(self) -> tuple[int, int]:
        """Heightmap shape (H, W): rows span y, columns span x."""
        (xmin, xmax), (ymin, ymax) = self.bounds[0], self.bounds[1]
        return (int(round((ymax - ymin) / self.pixel_size)), int(round((xmax - xmin) / self.pixel_size)))

    def pixel_to_world(self, pixels: np.ndarray | tuple[float, float]) -> np.ndarray:
        """World (x, y) in metres of pixel centres.

        Args:
            pixels: (..., 2) (row, col); integer pixels give cell centres, fractional ones
                interpolate (pixel (r, c) spans [r, r + 1) x [c, c + 1)).
        Returns:
            (..., 2) float64 (x, y) in metres.
        """
        px = np.asarray(pixels, dtype=np.float64)
        if px.shape[-1:] != (2,):
            raise ValueError(f"pixels must have a last axis of 2 (row, col), got shape {px.shape}")
        x = self.bounds[0, 0] + (px[..., 1] + 0.5) * self.pixel_size
        y = self.bounds[1, 1] - (px[..., 0] + 0.5) * self.pixel_size
        return np.stack([x, y], axis=-1)

    def world_to_pixel(self, points: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Integer (row, col) of the cell containing each world (x, y).

        Points outside the workspace give indices outside [0, H) x [0, W); check with
        :meth:`contains_pixel`. Points exactly on the max edge fall in the next cell out.

        Args:
            points: (..., 2) (x, y) in metres (extra trailing coordinates are not accepted).
        Returns:
            (..., 2) int64 (row, col).
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[-1:] != (2,):
            raise ValueError(f"points must have a last axis of 2 (x, y), got shape {pts.shape}")
        col = np.floor((pts[..., 0] - self.bounds[0, 0]) / self.pixel_size)
        row = np.floor((self.bounds[1, 1] - pts[..., 1]) / self.pixel_size)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def contains_pixel(self, pixels: np.ndarray | tuple[int, int]) -> np.ndarray:
        """Bool (...) whether each (row, col) lies inside the heightmap."""
        px = np.asarray(pixels)
        h, w = self.shape
        return (px[..., 0] >= 0) & (px[..., 0] < h) & (px[..., 1] >= 0) & (px[..., 1] < w)

    def contains_point(self, points: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Bool (...) whether each world (x, y) lies inside the workspace rectangle (edges included)."""
        pts = np.asarray(points, dtype=np.float64)
        inside: np.ndarray = (
            (pts[..., 0] >= self.bounds[0, 0]) & (pts[..., 0] <= self.bounds[0, 1]) & (pts[..., 1] >= self.bounds[1, 0]) & (pts[..., 1] <= self.bounds[1, 1])
        )
        return inside


@dataclass(frozen=True)
class GripperSpec:
    """Dimensions of the floating parallel-jaw gripper that planners and the simulator share.

    All lengths in metres. The fingers close along the axis perpendicular to the push direction;
    ``aperture`` is the gap between the inner finger faces.

    Attributes:
        aperture_min, aperture_max: limits of the commanded opening.
        finger_thickness: finger extent along the closing axis.
        finger_width: finger extent along the push direction.
        grasp_height: fingertip height above the table during the push (fixed, the paper's
            constraint i); any surface higher than this in a finger's path is a contact.
        push_distance: length of the push along the push direction before closing.
        finger_length: fingertip depth below the palm's underside.
        palm_width, palm_depth: the palm's extent across the closing axis and along the push;
            a surface higher than grasp_height + finger_length under it is a contact.
    """

    aperture_min: float = 0.02
    aperture_max: float = 0.10
    finger_thickness: float = 0.01
    finger_width: float = 0.02
    grasp_height: float = 0.015
    push_distance: float = 0.12
    finger_length: float = 0.06
    palm_width: float = 0.14
    palm_depth: float = 0.03

    def __post_init__(self) -> None:
        for name in (
            "aperture_min",
            "aperture_max",
            "finger_thickness",
            "finger_width",
            "grasp_height",
            "push_distance",
            "finger_length",
            "palm_width",
            "palm_depth",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"GripperSpec.{name} must be a positive number of metres, got {value!r}")
        if self.aperture_min >= self.aperture_max:
            raise ValueError(f"GripperSpec needs aperture_min < aperture_max, got {self.aperture_min} >= {self.aperture_max}")


HOUSEHOLD_GRIPPER = GripperSpec(
    aperture_min=0.02,
    aperture_max=0.12,
    finger_thickness=0.0125,
    finger_width=0.025,
    grasp_height=0.02,
    push_distance=0.15,
    finger_length=0.155,
    palm_width=0.165,
    palm_depth=0.035,
)
"""The gripper of the ``household`` tier (5-20 cm objects, up to 24 cm tall), at the scale of the
paper's Barrett hand. Chosen from the SEEN household objects only (the 280 of
``household_set("seen")``, each dropped alone on the table with a random yaw as scenes drop
them and settled; the resting extent read from ``World.body_pose`` and the model's hull
vertices; 18 of them fell over). Measured (cm), p50 / p90 / p95 / max: narrowest horizontal
width 7.0 / 9.5 / 10.3 / 11.5 (10.8 / 11.7 at p95 / max over the 8 closing axes the 16
rotation bins give), resting height 6.1 / 12.8 / 15.3 / 20.1, lowest top 3.0, heaviest 0.89 kg.

- ``aperture_max`` 0.12 m: the p95 width 10.3 cm plus 1.5 cm to spare (the clearance planner
  opens to the rasterised width + 2 x 5 mm side margin) is 11.8 cm; 96 % of the seen objects
  fit with 1.5 cm to spare (94 % at 0.115 m).
- ``grasp_height`` 0.02 m: scenes keep objects whose top is at least 2.5 cm
  (``unveiler.sim.scenes.MIN_TOP_HEIGHT``) and the flattest seen objects are 3.0 cm tall, so
  the planners still see 0.5-1 cm of their sides above it (the simulated fingertips run
  0.01 m lower, as the compact gripper's do); 0.005 m above the compact gripper's.
- ``finger_length`` 0.155 m: the simulated palm's underside moves at grasp_height +
  finger_length - 0.01 m = 0.165 m (pybullet moves the hand by its palm's centre of mass,
  0.01 m above the underside: :data:`unveiler.sim.gripper.BASE_OFFSET`, the same for the
  compact gripper), which clears the p95 resting height plus 1 cm (15.3 + 1 = 16.3 cm): 96 %
  of the seen objects rest lower than 0.165 m - 1 cm (94 % with 0.15 m fingers); by the
  planners' reckoning (grasp_height + finger_length = 0.175 m) 97.5 %.
- ``finger_thickness`` 0.0125 m, ``finger_width`` 0.025 m, ``push_distance`` 0.15 m: the
  compact gripper's 0.01 / 0.02 / 0.12 m scaled by 1.25 (about the ratio of the apertures,
  0.12 / 0.10, rounded to keep the palm a whole number of millimetres).
- ``palm_width`` 0.165 m = aperture_max + 2 x finger_thickness + 2 x 1 cm (the compact palm's
  1 cm beyond each finger at the widest commanded aperture); ``palm_depth`` 0.035 m =
  finger_width + 1 cm, as the compact palm's 0.03 m.

The simulated fingers (:mod:`unveiler.sim.gripper`) keep the compact gripper's 30 N each:
with the fingers' friction 1.0 and the objects' 0.5-1.0 (combined by product), two fingers
hold at least 2 x 30 N x 0.5 = 30 N, three times the weight of a 1 kg object.

Measured with ``oracle+analytic`` (the clearance planner) on validation-split scenes of seen
objects: a single object, at most 3 attempts, 40 scenes: 37 lifted (36 at the first attempt)
against 14 (12) with the compact gripper; 9-12 objects, partial occlusion, at most 6 attempts,
20 scenes: 12 completed against 1."""

GRIPPERS: Mapping[str, GripperSpec] = MappingProxyType({"compact": GripperSpec(), "household": HOUSEHOLD_GRIPPER})
"""The gripper presets by name: ``compact`` (``GripperSpec()``, the first release's gripper for
4-8 cm objects) and ``household`` (:data:`HOUSEHOLD_GRIPPER`). Each benchmark tier plays with its
own (``unveiler.eval.cases.tier_gripper``)."""


def gripper_for(name: str) -> GripperSpec:
    """The :data:`GRIPPERS` preset called ``name``; a ValueError listing the known names for another."""
    if not isinstance(name, str) or name not in GRIPPERS:
        raise ValueError(f"unknown gripper {name!r}; known grippers: {', '.join(GRIPPERS)}")
    return GRIPPERS[name]
