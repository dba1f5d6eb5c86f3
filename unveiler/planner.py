"""One call from an RGB-D frame to the next removal, for use inside another manipulation stack.

:class:`RGBDPlanner` chains the real-camera path (:mod:`unveiler.perception.rgbd`, the
segmenter, the target tracker) with a selector and an executor (by default the default planner,
:data:`~unveiler.core.policy_spec.DEFAULT_PLANNERS`: the shipped SRE and outcome decoder,
choosing between the SRE's pick and the visible target) and returns the object to remove, its
mask and a push-grasp in world coordinates. It never imports the simulator::

    planner = RGBDPlanner()                       # shipped weights, default 0.5 m workspace
    removal = planner.plan(depth_mm, intrinsics, camera_pose, target_reference, prior_world=(0.02, -0.05))
    removal.grasp.position, removal.grasp.angle   # metres and radians in the camera pose's world frame

Several registered cameras (or one camera moved around the table) go in as
:class:`~unveiler.perception.rgbd.RGBDFrame` values, fused into one heightmap::

    frames = [RGBDFrame(depth_a, intrinsics_a, pose_a), RGBDFrame(depth_b, intrinsics_b, pose_b)]
    removal = planner.plan(frames, target_reference, prior_world=(0.02, -0.05))

Cells no frame saw are unknown (``removal.observation.unknown``): no mask covers them, they read
as tall as the tallest observed cell around them, and the executors put no finger down on them.

The planner remembers where the target was last seen: call :meth:`RGBDPlanner.reset` for a new
task. ``examples/plan_from_rgbd.py`` runs it on an exported scene folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, overload

import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.policy import FactorisedPolicy
from unveiler.core.policy_spec import PolicySpec, default_planner
from unveiler.core.registry import make_executor, make_selector
from unveiler.core.types import Decision, Observation, PushGrasp
from unveiler.perception.camera import CameraIntrinsics, PerceptionError
from unveiler.perception.rgbd import RGBDFrame, heightmap_from_frames
from unveiler.perception.segmentation import Segmenter, make_segmenter, segment_fused
from unveiler.perception.target_matching import TargetMatcher, TargetTracker, apply_match


@dataclass(frozen=True)
class PlannedRemoval:
    """What to do next.

    Attributes:
        index: the object to remove, an index into ``observation.masks``.
        mask: (H, W) bool, its cells in the heightmap (``observation.bounds``, ``pixel_size``).
        is_target: whether that object is the target (grasping it ends the task).
        grasp: the push-grasp, world (x, y) metres, angle radians, aperture metres; None when
            the executor found none for any object.
        observation: the heightmap, masks, target index, reference and unknown cells the
            decision saw.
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
            ``"analytic"``), built with ``selector_config`` / ``executor_config`` and deciding
            sequentially (the selector's pick, then the executor's push-grasp for it); one
            left out is ``"sre"`` or ``"fcn"``. With neither (and no ``policy``): the default
            planner for the gripper in ``executor_config`` (compact when none is given,
            :data:`~unveiler.core.policy_spec.DEFAULT_PLANNERS`).
        policy: a policy label instead (not with ``selector`` or ``executor``), e.g.
            ``"sre+fcn[weights=fcn-compact-outcomes.safetensors]+joint[top_k=3]"``;
            ``selector_config`` / ``executor_config`` are added to its options.
        workspace: the table workspace in the camera pose's world frame (default: the 0.5 m
            square at 5 mm; :func:`~unveiler.perception.rgbd.calibrate_table` fits one).
        segmenter, matcher: the mask and target-matching stages.
    """

    def __init__(
        self,
        selector: str | None = None,
        executor: str | None = None,
        workspace: Workspace | None = None,
        segmenter: Segmenter | None = None,
        matcher: TargetMatcher | None = None,
        selector_config: dict | None = None,
        executor_config: dict | None = None,
        policy: str | None = None,
    ) -> None:
        if policy is not None and (selector is not None or executor is not None):
            raise ValueError(f"give a policy label or a selector and executor, not both (policy={policy!r}, selector={selector!r}, executor={executor!r})")
        if policy is None and selector is None and executor is None:
            policy = default_planner((executor_config or {}).get("gripper"))
        if policy is not None:
            spec = PolicySpec.parse(policy)
            if selector_config:
                spec = replace(spec, selector_config={**spec.selector_config, **selector_config})
            self.policy = spec.build(**(executor_config or {}))
        else:
            self.policy = FactorisedPolicy(
                make_selector(selector or "sre", **(selector_config or {})), make_executor(executor or "fcn", **(executor_config or {})), fallback=True
            )
        self.workspace = workspace or Workspace()
        self.segmenter = segmenter or make_segmenter()
        self.matcher = matcher or TargetMatcher(pixel_size=self.workspace.pixel_size)
        self.tracker: TargetTracker | None = None

    def reset(self) -> None:
        """A new task: forget the target's last position and the executor's tried starts."""
        self.tracker = None
        self.policy.reset()

    @overload
    def plan(self, depth: RGBDFrame | Sequence[RGBDFrame], target_reference: np.ndarray, prior_world: tuple[float, float] | None = None) -> PlannedRemoval: ...

    @overload
    def plan(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        camera_pose: np.ndarray,
        target_reference: np.ndarray,
        prior_world: tuple[float, float] | None = None,
        color: np.ndarray | None = None,
        depth_units: str | None = None,
    ) -> PlannedRemoval: ...

    def plan(self, depth: Any, *args: Any, **kwargs: Any) -> PlannedRemoval:
        """The next removal for one frame, ``plan(depth, intrinsics, camera_pose,
        target_reference, prior_world=None, color=None, depth_units=None)``, or for one or
        several registered frames, ``plan(frames, target_reference, prior_world=None)``
        (:meth:`plan_frames`).

        Args:
            depth: (H, W) depth image (uint16 mm or float m; ``depth_units`` overrides), or an
                :class:`~unveiler.perception.rgbd.RGBDFrame` or a sequence of them.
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
        if isinstance(depth, RGBDFrame) or (isinstance(depth, (list, tuple)) and (len(depth) == 0 or any(isinstance(f, RGBDFrame) for f in depth))):
            return self.plan_frames(depth, *args, **kwargs)
        return self._plan_depth(depth, *args, **kwargs)

    def _plan_depth(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        camera_pose: np.ndarray,
        target_reference: np.ndarray,
        prior_world: tuple[float, float] | None = None,
        color: np.ndarray | None = None,
        depth_units: str | None = None,
    ) -> PlannedRemoval:
        return self.plan_frames(RGBDFrame(depth, intrinsics, camera_pose, color, depth_units), target_reference, prior_world)

    def plan_frames(
        self, frames: RGBDFrame | Sequence[RGBDFrame], target_reference: np.ndarray, prior_world: tuple[float, float] | None = None
    ) -> PlannedRemoval:
        """The next removal for one or several registered frames (their poses in one world,
        the table top at z = 0), fused by :func:`~unveiler.perception.rgbd.heightmap_from_frames`.

        The segmenter and the target matcher read the measured heights, with the unknown cells
        at the table's height (a shadow between two objects joins neither) and the narrow gaps
        filled; the masks lose any unknown cell
        (:func:`~unveiler.perception.segmentation.segment_fused`). A target the segmenter split
        is fused into one mask, one merged with a neighbour is cut out of it, one left out is
        added (:meth:`~unveiler.perception.target_matching.TargetMatcher.match_pieces`). The observation holds the filled heightmap
        (unknown cells as tall as the tallest observed cell around them) and the unknown cells,
        which the executor keeps its fingers off. Arguments and errors as for :meth:`plan`.
        """
        fused = heightmap_from_frames(frames, self.workspace)
        with_color = all(frame.color is not None for frame in ([frames] if isinstance(frames, RGBDFrame) else frames))
        color = fused.color if with_color else None
        heights = np.where(fused.unknown, np.float32(0.0), fused.filled)
        masks = segment_fused(self.segmenter, fused, with_color)
        if len(masks) == 0:
            raise PerceptionError("the segmenter found no object on the table")
        if prior_world is not None:
            prior_row, prior_col = self.workspace.world_to_pixel(np.asarray(prior_world, dtype=np.float64)[None])[0]
            prior_px = (float(prior_row), float(prior_col))
            self.tracker = TargetTracker(prior_px, self.matcher)
        if self.tracker is None:
            raise PerceptionError("the first plan of a task needs prior_world: roughly where the target is, world (x, y) metres")
        reference = np.asarray(target_reference, dtype=np.float32)
        masks, target = apply_match(masks, self.tracker.update_match(heights, masks, reference))
        obs = Observation(
            heightmap=fused.filled,
            masks=masks,
            target_reference=reference,
            target_prior_px=self.tracker.prior_px,
            target_index=target,
            color=color,
            pixel_size=self.workspace.pixel_size,
            bounds=self.workspace.bounds,
            unknown=fused.unknown,
        )
        decision = self.policy.act(obs)
        index = decision.selection.index
        return PlannedRemoval(index, masks[index], index == target, decision.plan.grasp, obs, decision)
