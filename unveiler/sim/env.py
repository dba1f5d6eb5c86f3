"""``ClutterEnv``: the retrieval task as a gymnasium environment (DESIGN section 5).

``reset(seed=, options=)`` builds (or loads) a scene and returns the first observation;
``step(action)`` runs one push-grasp. ``info["observation"]`` is the typed
:class:`~unveiler.core.types.Observation`, ``info["acceptable"]`` the oracle's acceptable next
removals as mask indices, ``info["outcome"]`` the step's :class:`~unveiler.core.types.Outcome`.

Outcomes: the target lifted alone is ``TARGET_RETRIEVED``; another object lifted alone is
``OBSTACLE_REMOVED`` when the oracle counted it among the acceptable removals before the step,
else ``WRONG_OBJECT_REMOVED`` (a removal that did not bring the target closer); the rest
follow the primitive (``COLLISION``, ``GRASP_MISSED``, ``MULTI_OBJECT_GRASP``, ``SLIPPED``).
The episode ends on the target retrieved, the target lost (off the table), or a simulator
fault (``SIM_FAULT``: NaN poses, objects through the table); it is truncated at ``max_steps``.
Reward: 1 for the retrieval, 0 otherwise (training code shapes its own).

Actions (one documented rule): a push-grasp whose start (x, y) or aperture lies outside
``action_space`` (the workspace bounds, the gripper's aperture limits; 1e-6 of float slack) is
rejected with :class:`~unveiler.core.types.ActionError`, nothing is executed and no step is
counted; the angle may be any finite number of radians and is wrapped into [0, 2 pi). Once an
episode has terminated or been truncated, every ``step*`` call raises :class:`EpisodeOverError`
until ``reset()``; after ``close()`` every call raises it for good.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from unveiler.core.geometry import GripperSpec, Workspace
from unveiler.core.runner import DEFAULT_MAX_STEPS
from unveiler.core.types import ActionError, Observation, Outcome, PushGrasp
from unveiler.perception import FusedHeightmap, target_crop
from unveiler.perception.segmentation import MASK_SOURCES, Segmenter, make_segmenter
from unveiler.perception.target_matching import TargetMatcher
from unveiler.sim.cameras import SimCamera, default_cameras
from unveiler.sim.gripper import Gripper
from unveiler.sim.objects import ObjectSet
from unveiler.sim.observe import MaskDegradation, observation_from_world, render_heightmap, segmented_observation
from unveiler.sim.oracle import Oracle, OracleLabels
from unveiler.sim.primitive import execute_push_grasp
from unveiler.sim.scenes import SceneCase, SceneSpec, generate_scene, instantiate
from unveiler.sim.world import SimulationFault, World

GymObservation = dict[str, Any]
"""The gymnasium observation: arrays keyed as in ``observation_space`` (counts as ints)."""
StepResult = tuple[GymObservation, float, bool, bool, dict[str, Any]]
"""gymnasium's five step values: observation, reward, terminated, truncated, info."""

MAX_OBJECTS = 24
"""Mask slots of the gymnasium observation (scenes hold at most 20 objects; splits add some)."""
REFERENCE_SIZE = 64
_STATUS_OUTCOME = {
    "collision": Outcome.COLLISION,
    "missed": Outcome.GRASP_MISSED,
    "multi": Outcome.MULTI_OBJECT_GRASP,
    "slipped": Outcome.SLIPPED,
}
ACTION_SLACK = 1e-6
"""Metres a push-grasp's start or aperture may lie outside ``action_space`` (float32 bounds)."""


class EpisodeOverError(RuntimeError):
    """The environment was stepped after its episode ended (call ``reset()``) or after ``close()``."""


class ClutterEnv(gym.Env):
    """Target retrieval from clutter in PyBullet.

    Args:
        scene: the :class:`SceneSpec` scenes are built from when reset gets no case.
        max_steps: truncation limit, an integer >= 1 (the evaluation cap; default 6, the paper's protocol; 15 is an option).
        degradation: optional segmentation errors (the paper's mismatch).
        cameras: the RGB-D rig (default: top and front, 256 x 256).
        gui: open the PyBullet GUI.
        object_set: the :class:`~unveiler.sim.objects.ObjectSet` for names outside the embedded library.
        gripper: the :class:`~unveiler.core.geometry.GripperSpec` the simulated hand is built from
            (:class:`~unveiler.sim.gripper.Gripper`), which the oracle's fit and the action
            space's aperture limits use too (``gripper_spec``); default the compact
            ``GripperSpec()``; the presets are :data:`~unveiler.core.geometry.GRIPPERS`.
        masks: where the observation's masks and target index come from: ``"true"`` (the
            simulator's segmentation and target, the default), ``"segmenter"`` (the default
            real-camera segmenter, :data:`~unveiler.perception.segmentation.DEFAULT_SEGMENTER`),
            a segmenter name (``"learned"``, ``"depth"``) or a
            :class:`~unveiler.perception.segmentation.Segmenter`; with a segmenter the target
            index is the :class:`~unveiler.perception.target_matching.TargetMatcher`'s on its
            masks (perception in the loop), and ``mask_bodies()`` says which bodies each mask
            covers (:func:`~unveiler.sim.observe.mask_groups`). ``mask_source`` names the choice.

    ``reset(options={"case": SceneCase | path})`` replays a case file; ``options={"scene": SceneSpec}``
    overrides the spec for that episode, ``options={"max_steps": n}`` its truncation limit (kept in
    ``step_cap``), so one env serves episodes of different caps without being changed in between.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        scene: SceneSpec | None = None,
        max_steps: int = DEFAULT_MAX_STEPS,
        degradation: MaskDegradation | None = None,
        cameras: tuple[SimCamera, ...] | None = None,
        gui: bool = False,
        object_set=None,
        gripper: GripperSpec | None = None,
        render_mode: str | None = None,
        masks: Any = "true",
    ) -> None:
        super().__init__()
        _check_arguments(scene, max_steps, degradation, cameras, gui, object_set, gripper, render_mode)
        self.mask_source, self.segmenter = _mask_source(masks, degradation)
        self.matcher = TargetMatcher()
        self.scene_spec = scene or SceneSpec()
        self.max_steps = int(max_steps)
        self.step_cap = self.max_steps  # the current episode's truncation limit (reset's "max_steps" option)
        self.degradation = degradation
        self.cameras = cameras or default_cameras()
        self.object_set = object_set
        self.gripper_spec = gripper or GripperSpec()
        self.render_mode = render_mode
        self.workspace = Workspace()
        h, w = self.workspace.shape
        self.world = World(gui=gui)
        self.gripper = Gripper(self.world, self.gripper_spec)
        self.oracle = Oracle(self.gripper_spec)
        self.observation_space = spaces.Dict(
            {
                "heightmap": spaces.Box(0.0, float(self.workspace.bounds[2, 1]), (h, w), np.float32),
                "masks": spaces.MultiBinary((MAX_OBJECTS, h, w)),
                "n_objects": spaces.Discrete(MAX_OBJECTS + 1),
                "target_index": spaces.Discrete(MAX_OBJECTS + 1),  # MAX_OBJECTS: not visible
                "target_reference": spaces.Box(0.0, float(self.workspace.bounds[2, 1]), (REFERENCE_SIZE, REFERENCE_SIZE), np.float32),
                "target_prior": spaces.Box(0.0, float(max(h, w)), (2,), np.float32),
            }
        )
        b = self.workspace.bounds
        self.action_space = spaces.Box(
            low=np.array([b[0, 0], b[1, 0], 0.0, self.gripper_spec.aperture_min], dtype=np.float32),
            high=np.array([b[0, 1], b[1, 1], 2 * math.pi, self.gripper_spec.aperture_max], dtype=np.float32),
            dtype=np.float32,
        )
        self.case: SceneCase | None = None
        self._obs: Observation | None = None
        self.fused: FusedHeightmap | None = None
        """The cameras' fused heightmap of the current state (what a segmenter reads)."""
        self._groups: list[tuple[int, ...]] = []
        self._labels: OracleLabels | None = None
        self._ended: str | None = "no episode has started: call reset() before step()"

    # -- gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[GymObservation, dict[str, Any]]:
        if self._ended == "closed":
            raise EpisodeOverError("ClutterEnv was closed: make a new ClutterEnv")
        self._ended = "the last reset() failed"  # until this one succeeds, there is no episode to step
        super().reset(seed=seed)
        options = options or {}
        case = options.get("case")
        if isinstance(case, (str, os.PathLike)):
            case = SceneCase.load(case)
        if case is not None and not isinstance(case, SceneCase):
            raise TypeError(f"reset option 'case' must be a SceneCase or a case file path, got {type(case).__name__}")
        spec = options.get("scene", self.scene_spec)
        if not isinstance(spec, SceneSpec):
            raise TypeError(f"reset option 'scene' must be a SceneSpec, got {type(spec).__name__}")
        step_cap = options.get("max_steps", self.max_steps)
        if isinstance(step_cap, bool) or not isinstance(step_cap, (int, np.integer)) or step_cap < 1:
            raise ValueError(f"reset option max_steps must be a positive integer, got {step_cap!r}")
        if case is None:
            scene_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
            case = generate_scene(spec, scene_seed, self.workspace, self.cameras)
        self.case = case
        self.world.reset()
        self.gripper = Gripper(self.world, self.gripper_spec)
        # A spec built on one's own meshes names them in its cases: the spec's set resolves them.
        object_set = self.object_set if self.object_set is not None else (spec.object_set if isinstance(spec.object_set, ObjectSet) else None)
        self.bodies = instantiate(self.world, case, object_set)
        self.target_body = self.bodies[case.target]
        self.steps = 0
        self.step_cap = int(step_cap)
        self._mask_rng = np.random.default_rng([case.seed or 0, 99])
        self._observe()
        self._ended = None
        return self._gym_obs(), self._info()

    def step(self, action: PushGrasp | np.ndarray | Sequence[float]) -> StepResult:
        """Run one push-grasp (a :class:`PushGrasp` or its array form [x, y, angle, aperture]).
        Raises ActionError for an action outside ``action_space`` (module docstring) and
        EpisodeOverError after the episode ended or ``close()``."""
        self._check_running("step")
        grasp = self._checked_action(action)
        acceptable_before = set(self._labels.acceptable) if self._labels else set()
        self.steps += 1
        extra: dict[str, Any] = {}
        try:
            result = execute_push_grasp(self.world, self.gripper, grasp, self.gripper_spec)
            self.world.check_state()
        except (SimulationFault, ArithmeticError) as exc:
            self._ended = "the episode terminated on a simulator fault"
            return self._gym_obs(), 0.0, True, False, self._info(Outcome.SIM_FAULT, {"error": f"{type(exc).__name__}: {exc}"})
        if result.status == "grasped":
            if result.grasped == self.target_body:
                outcome = Outcome.TARGET_RETRIEVED
            elif result.grasped in acceptable_before:
                outcome = Outcome.OBSTACLE_REMOVED
            else:
                outcome = Outcome.WRONG_OBJECT_REMOVED
            extra["grasped_body"] = result.grasped
            extra["grasped_mask"] = next((i for i, g in enumerate(self._groups) if result.grasped in g), None)
        else:
            outcome = _STATUS_OUTCOME[result.status]
        extra["moved"] = {str(b): round(d, 4) for b, d in result.moved.items()}
        if result.contact_bodies:
            extra["contact_bodies"] = list(result.contact_bodies)
        return self._finish_step(outcome, extra, observe=True)

    def step_without_action(self, reason: str | None = None) -> StepResult:
        """Count a step in which nothing was executed (the executor found no push-grasp):
        outcome ``NO_VALID_ACTION``, the scene unchanged. Returns the five gymnasium values."""
        self._check_running("step_without_action")
        self.steps += 1
        info = self._info(Outcome.NO_VALID_ACTION, {"reason": reason} if reason else None)
        truncated = self.steps >= self.step_cap
        if truncated:
            self._ended = f"the episode was truncated at its step cap ({self.step_cap} steps)"
        return self._gym_obs(), 0.0, False, truncated, info

    def step_ideal(self, mask_index: int, obstacle_fit: bool = False) -> StepResult:
        """The fast ideal-removal transition (for training the selector; no gripper moves).

        The object under mask ``mask_index`` of the current observation is removed when the
        oracle's check passes (:meth:`Oracle.graspable`), and the scene settles. The target
        needs the oracle's gripper fit (free, and a collision-free parallel-jaw fit: the
        oracle's "graspable"); an obstacle needs only to be free, as the oracle's acceptable
        set assumes (its removals are free objects, fit or not: a push-grasp pushes a wedged
        object clear before closing), unless ``obstacle_fit``. With ``obstacle_fit`` on 16
        training scenes (N in [2, 12], every occlusion level) the oracle's own first choice
        failed the fit in 120 of its 129 steps and the oracle selector retrieved 8 targets
        within 15 steps: in dense piles hardly any obstacle has a clear fit in place.
        Outcomes: ``TARGET_RETRIEVED``,
        ``OBSTACLE_REMOVED`` / ``WRONG_OBJECT_REMOVED`` (as in :meth:`step`), and a failed
        attempt that changes nothing: ``NO_VALID_ACTION`` (the check failed) or
        ``MULTI_OBJECT_GRASP`` (the mask covers several bodies; a mask over no body, a segmenter's
        false detection, is ``NO_VALID_ACTION``). Returns the five gymnasium
        values; ``info["transition"]`` is ``"ideal"``.
        """
        self._check_running("step_ideal")
        if self._obs is None:
            raise EpisodeOverError("no observation to act on: call reset()")
        if not 0 <= int(mask_index) < self._obs.n_objects:
            raise ValueError(f"mask_index {mask_index} is not one of the {self._obs.n_objects} visible objects")
        acceptable_before = set(self._labels.acceptable) if self._labels else set()
        self.steps += 1
        extra: dict[str, Any] = {"transition": "ideal"}
        bodies = self._groups[int(mask_index)]
        try:
            if not bodies:  # a segmenter's false detection: there is nothing there to remove
                outcome = Outcome.NO_VALID_ACTION
            elif len(bodies) != 1:
                outcome = Outcome.MULTI_OBJECT_GRASP
            elif not self.oracle.graspable(self.world, bodies[0], require_fit=obstacle_fit or bodies[0] == self.target_body):
                outcome = Outcome.NO_VALID_ACTION
            else:
                body = bodies[0]
                if body == self.target_body:
                    outcome = Outcome.TARGET_RETRIEVED
                else:
                    outcome = Outcome.OBSTACLE_REMOVED if body in acceptable_before else Outcome.WRONG_OBJECT_REMOVED
                self.world.remove_object(body)
                extra["grasped_body"], extra["grasped_mask"] = body, int(mask_index)
                if outcome is not Outcome.TARGET_RETRIEVED:
                    self.world.settle()
                    self.world.check_state()
        except (SimulationFault, ArithmeticError) as exc:
            self._ended = "the episode terminated on a simulator fault"
            return self._gym_obs(), 0.0, True, False, self._info(Outcome.SIM_FAULT, {**extra, "error": f"{type(exc).__name__}: {exc}"})
        return self._finish_step(outcome, extra, observe="grasped_body" in extra)

    def _finish_step(self, outcome: Outcome, extra: dict[str, Any], observe: bool) -> StepResult:
        """The end of every step: the episode ends on retrieval or a lost target; otherwise the
        next observation is taken (when ``observe``: the scene changed) and the step count checked
        against ``step_cap``. Returns the five gymnasium values."""
        terminated = outcome is Outcome.TARGET_RETRIEVED
        if not terminated and self.world.off_table(self.target_body):
            outcome, terminated = Outcome.TARGET_LOST, True
        if not terminated and observe:
            self._observe()
            if self._obs is None:
                outcome, terminated = Outcome.SIM_FAULT, True
                extra["error"] = "no object visible"
        truncated = not terminated and self.steps >= self.step_cap
        if terminated:
            self._ended = f"the episode terminated ({outcome.value})"
        elif truncated:
            self._ended = f"the episode was truncated at its step cap ({self.step_cap} steps)"
        reward = 1.0 if outcome is Outcome.TARGET_RETRIEVED else 0.0
        return self._gym_obs(), reward, terminated, truncated, self._info(outcome, extra)

    def render(self) -> np.ndarray:
        """The top camera's colour image (H, W, 3) uint8."""
        return self.cameras[0].render(self.world)[1]

    def close(self) -> None:
        """Disconnect the simulator; the env cannot be reset or stepped afterwards (closing twice is fine)."""
        self._ended = "closed"
        self.world.close()

    def _check_running(self, call: str) -> None:
        """Raise EpisodeOverError when there is no running episode to ``call`` into."""
        if self._ended == "closed":
            raise EpisodeOverError(f"{call}() on a closed ClutterEnv: make a new ClutterEnv")
        if self._ended is not None or self.case is None:
            raise EpisodeOverError(f"{call}() with no running episode ({self._ended or 'never reset'}): call reset() to start a new one")

    def _checked_action(self, action: PushGrasp | np.ndarray | Sequence[float]) -> PushGrasp:
        """The action as a PushGrasp (angle wrapped into [0, 2 pi)), or ActionError when its
        start or aperture lies outside ``action_space`` by more than ACTION_SLACK."""
        grasp = action if isinstance(action, PushGrasp) else PushGrasp.from_array(np.asarray(action, dtype=np.float64), self.workspace)
        b, g = self.workspace.bounds, self.gripper_spec
        limits = (("x", grasp.position[0], b[0]), ("y", grasp.position[1], b[1]), ("aperture", grasp.aperture, (g.aperture_min, g.aperture_max)))
        for name, value, (low, high) in limits:
            if not low - ACTION_SLACK <= value <= high + ACTION_SLACK:
                raise ActionError(f"action {name} = {value:.6g} m is outside the action space [{low:.6g}, {high:.6g}] m; nothing was executed")
        return grasp

    # -- internals -----------------------------------------------------------------------------

    def _observe(self) -> None:
        if self.case is None:
            raise RuntimeError("call reset() before observing")
        fused = render_heightmap(self.world, self.cameras, self.workspace)
        self.fused = fused
        position = self.world.pose(self.target_body)[0][:2]
        h, w = self.workspace.shape
        r, c = np.clip(self.workspace.world_to_pixel(position), 0, [h - 1, w - 1])
        prior = (float(r), float(c))
        if self.segmenter is None:
            self._obs, self._groups = observation_from_world(
                fused, self.target_body, self.case.target_reference, prior, self.workspace, self.degradation, self._mask_rng
            )
        else:
            self._obs, self._groups = segmented_observation(fused, self.case.target_reference, prior, self.workspace, self.segmenter, self.matcher)
        self._labels = self.oracle.label(self.world, self.target_body)

    def knock_over_target(self, axis: Sequence[float] = (1.0, 0.0)) -> Observation | None:
        """Knock the target over (:meth:`World.tip_over`: a quarter turn about the horizontal
        world axis ``axis``, then the scene settles) and observe again, the step count unchanged:
        a robustness test of perception on a target that no longer rests as its reference shows
        (the reference stays the one the case gives). Returns the new observation. Raises
        EpisodeOverError before a reset or after the episode ended, SimulationFault when the
        scene comes out broken, RuntimeError when the target left the table."""
        self._check_running("knock_over_target")
        self.world.tip_over(self.target_body, axis)
        self.world.check_state()
        if self.world.off_table(self.target_body):
            raise RuntimeError("the knocked-over target fell off the table")
        self._observe()
        return self._obs

    def oracle_labels(self) -> OracleLabels | None:
        """The oracle's labels for the current state (privileged: for the oracle selector and evaluation)."""
        return self._labels

    @property
    def current_observation(self) -> Observation | None:
        """The typed observation of the current state (None before reset)."""
        return self._obs

    def mask_bodies(self) -> list[tuple[int, ...]]:
        """For each mask of the current observation, the simulator bodies it covers (privileged)."""
        return list(self._groups)

    def acceptable_masks(self) -> list[int]:
        """The oracle's acceptable removals as mask indices of the current observation, best first."""
        if self._labels is None or self._obs is None:
            return []
        order = []
        for body in self._labels.acceptable:
            for i, group in enumerate(self._groups):
                if body in group and i not in order:
                    order.append(i)
        return order

    def _info(self, outcome: Outcome | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        info: dict[str, Any] = {"observation": self._obs, "acceptable": self.acceptable_masks(), "step": self.steps}
        if self._labels is not None:
            info["removals_needed"] = self._labels.total_removals
        if outcome is not None:
            info["outcome"] = outcome
        info.update(extra or {})
        return info

    def _gym_obs(self) -> GymObservation:
        h, w = self.workspace.shape
        obs = self._obs
        masks = np.zeros((MAX_OBJECTS, h, w), dtype=np.int8)
        if obs is None:
            return {
                "heightmap": np.zeros((h, w), np.float32),
                "masks": masks,
                "n_objects": 0,
                "target_index": MAX_OBJECTS,
                "target_reference": np.zeros((REFERENCE_SIZE, REFERENCE_SIZE), np.float32),
                "target_prior": np.zeros(2, np.float32),
            }
        n = min(obs.n_objects, MAX_OBJECTS)
        masks[:n] = obs.masks[:n]
        target = obs.target_index if obs.target_index is not None and obs.target_index < MAX_OBJECTS else MAX_OBJECTS
        return {
            "heightmap": np.clip(obs.heightmap, 0.0, self.workspace.bounds[2, 1]).astype(np.float32),
            "masks": masks,
            "n_objects": n,
            "target_index": target,
            "target_reference": np.clip(target_crop(obs.target_reference, REFERENCE_SIZE), 0.0, self.workspace.bounds[2, 1]).astype(np.float32),
            "target_prior": np.asarray(obs.target_prior_px, dtype=np.float32),
        }


def _check_arguments(scene: Any, max_steps: Any, degradation: Any, cameras: Any, gui: Any, object_set: Any, gripper: Any, render_mode: Any) -> None:
    """ClutterEnv's constructor arguments, checked before a simulator is started."""
    if scene is not None and not isinstance(scene, SceneSpec):
        raise TypeError(f"ClutterEnv scene must be a SceneSpec or None, got {type(scene).__name__}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"ClutterEnv max_steps must be an integer >= 1, got {max_steps!r}")
    if degradation is not None and not isinstance(degradation, MaskDegradation):
        raise TypeError(f"ClutterEnv degradation must be a MaskDegradation or None, got {type(degradation).__name__}")
    if cameras is not None and (not isinstance(cameras, (tuple, list)) or not cameras or not all(isinstance(c, SimCamera) for c in cameras)):
        raise TypeError(f"ClutterEnv cameras must be a non-empty tuple of SimCamera (the first is the top camera), got {cameras!r}")
    if not isinstance(gui, bool):
        raise TypeError(f"ClutterEnv gui must be True or False, got {gui!r}")
    if object_set is not None and not isinstance(object_set, ObjectSet):
        raise TypeError(f"ClutterEnv object_set must be an ObjectSet or None, got {type(object_set).__name__}")
    if gripper is not None and not isinstance(gripper, GripperSpec):
        raise TypeError(f"ClutterEnv gripper must be a GripperSpec or None, got {type(gripper).__name__}")
    if render_mode is not None and render_mode not in ClutterEnv.metadata["render_modes"]:
        raise ValueError(f"ClutterEnv render_mode must be one of {ClutterEnv.metadata['render_modes']} or None, got {render_mode!r}")


def _mask_source(masks: Any, degradation: MaskDegradation | None) -> tuple[str, Segmenter | None]:
    """(the name of the mask source, the segmenter or None for the simulator's masks)."""
    if isinstance(masks, str):
        if masks not in MASK_SOURCES:
            raise ValueError(f"ClutterEnv masks must be one of {MASK_SOURCES} or a Segmenter, got {masks!r}")
        if masks == "true":
            return masks, None
        segmenter = make_segmenter() if masks == "segmenter" else make_segmenter(masks)
    elif isinstance(masks, Segmenter):
        segmenter = masks
    else:
        raise TypeError(f"ClutterEnv masks must be one of {MASK_SOURCES} or a Segmenter, got {type(masks).__name__}")
    if degradation is not None and degradation.active:
        raise ValueError("ClutterEnv: degraded masks model a segmenter's errors; with masks from a segmenter, leave degradation out")
    return (masks if isinstance(masks, str) else type(masks).__name__), segmenter
