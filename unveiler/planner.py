"""One call from an RGB-D frame to the next removal, for use inside another manipulation stack.

:class:`RGBDPlanner` chains the real-camera path (:mod:`unveiler.perception.rgbd`, the depth
segmenter, the target tracker) with a selector and an executor (by default the shipped SRE
and action decoder) and returns the object to remove, its mask and a push-grasp in world
coordinates. It never imports the simulator::

    planner = RGBDPlanner()                       # shipped weights, default 0.5 m workspace
    removal = planner.plan(depth_mm, intrinsics, camera_pose, target_reference, prior_world=(0.02, -0.05))
    removal.grasp.position, removal.grasp.angle   # metres and radians in the camera pose's world frame

The planner remembers where the target was last seen: call :meth:`RGBDPlanner.reset` for a new
task. ``examples/plan_from_rgbd.py`` runs it on an exported scene folder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.policy import FactorisedPolicy
from unveiler.core.registry import make_executor, make_selector
from unveiler.core.types import Decision, Observation, PushGrasp
from unveiler.perception.camera import CameraIntrinsics, PerceptionError
from unveiler.perception.rgbd import heightmap_from_rgbd
from unveiler.perception.segmentation import DepthSegmenter, Segmenter
from unveiler.perception.target_matching import TargetMatcher, TargetTracker


@dataclass(frozen=True)
class PlannedRemoval:
    """What to do next.

    Attributes:
        index: the object to remove, an index into ``observation.masks``.
        mask: (H, W) bool, its cells in the heightmap (``observation.bounds``, ``pixel_size``).
        is_target: whether that object is the target (grasping it ends the task).
        grasp: the push-grasp, world (x, y) metres, angle radians, aperture metres; None when
            the executor found none for any object.
        observation: the heightmap, masks, target index and reference the decision saw.
        decision: the selector's distribution and the executor's plan, with their timings.
    """

    index: int
    mask: np.ndarray
    is_target: bool
    grasp: PushGrasp | None
    observation: Observation
    decision: Decision


class RGBDPlanner:
    """RGB-D + target reference -> object to remove, its mask, a push-grasp (module docstring).

    Args:
        selector, executor: registry names (``"sre"``, ``"heuristic"``, ...; ``"fcn"``,
            ``"analytic"``), built with ``selector_config`` / ``executor_config``.
        workspace: the table workspace in the camera pose's world frame (default: the 0.5 m
            square at 5 mm; :func:`~unveiler.perception.rgbd.calibrate_table` fits one).
        segmenter, matcher: the mask and target-matching stages.
    """

    def __init__(
        self,
        selector: str = "sre",
        executor: str = "fcn",
        workspace: Workspace | None = None,
        segmenter: Segmenter | None = None,
        matcher: TargetMatcher | None = None,
        selector_config: dict | None = None,
        executor_config: dict | None = None,
    ) -> None:
        self.policy = FactorisedPolicy(make_selector(selector, **(selector_config or {})), make_executor(executor, **(executor_config or {})), fallback=True)
        self.workspace = workspace or Workspace()
        self.segmenter = segmenter or DepthSegmenter()
        self.matcher = matcher or TargetMatcher()
        self.tracker: TargetTracker | None = None

    def reset(self) -> None:
        """A new task: forget the target's last position and the executor's tried starts."""
        self.tracker = None
        self.policy.reset()

    def plan(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        camera_pose: np.ndarray,
        target_reference: np.ndarray,
        prior_world: tuple[float, float] | None = None,
        color: np.ndarray | None = None,
        depth_units: str | None = None,
    ) -> PlannedRemoval:
        """The next removal for one frame.

        Args:
            depth: (H, W) depth image (uint16 mm or float m; ``depth_units`` overrides).
            intrinsics, camera_pose: the camera (pose: camera-to-world, OpenCV axes, the table
                top at z = 0 in that world).
            target_reference: (h, w) float32 top-down heights of the target alone, metres, at
                the workspace's pixel size.
            prior_world: where the target roughly is, world (x, y) metres; needed on the first
                call of a task, later calls default to where it was last matched.
            color: optional (H, W, 3) uint8 RGB registered to the depth.
        Raises:
            PerceptionError: bad input, nothing segmented, or no prior on a task's first call.
        """
        fused = heightmap_from_rgbd(depth, intrinsics, camera_pose, self.workspace, color, depth_units)
        masks = self.segmenter.segment(fused.heightmap, fused.color if color is not None else None)
        if len(masks) == 0:
            raise PerceptionError("the segmenter found no object on the table")
        if prior_world is not None:
            prior_row, prior_col = self.workspace.world_to_pixel(np.asarray(prior_world, dtype=np.float64)[None])[0]
            prior_px = (float(prior_row), float(prior_col))
            self.tracker = TargetTracker(prior_px, self.matcher)
        if self.tracker is None:
            raise PerceptionError("the first plan of a task needs prior_world: roughly where the target is, world (x, y) metres")
        reference = np.asarray(target_reference, dtype=np.float32)
        target = self.tracker.update(fused.heightmap, masks, reference)
        obs = Observation(
            heightmap=fused.heightmap,
            masks=masks,
            target_reference=reference,
            target_prior_px=self.tracker.prior_px,
            target_index=target,
            color=fused.color if color is not None else None,
            pixel_size=self.workspace.pixel_size,
            bounds=self.workspace.bounds,
        )
        decision = self.policy.act(obs)
        index = decision.selection.index
        return PlannedRemoval(index, masks[index], index == target, decision.plan.grasp, obs, decision)
