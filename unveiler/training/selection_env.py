"""The selection MDP the SRE is fine-tuned in (the paper's Section IV-A, Eq. 2).

State: the SRE's inputs (the typed :class:`~unveiler.core.types.Observation`: heightmap, masks,
target reference and prior). Action: the index of a visible object (a categorical over the
N visible objects, N changing from step to step: ``info["action_mask"]``). Each episode draws
N uniformly from ``MDPConfig.n_objects`` and the occlusion level uniformly from
``MDPConfig.occlusions``, builds a fresh scene of the seen object set, and runs at most
``horizon`` steps.

Reward (Eq. 2), every constant in :class:`RewardConfig`:

    r_t = alpha * 1[success] * (1 + beta * (H - t) / H)
          + r_access(a_t, s_t) + r_occl(a_t, s_t) * 1[a_t != target] + r_step

- t is the number of steps taken including this one (1 for a first-step retrieval);
- r_access = ``access_bonus`` when the target was chosen while the oracle found it graspable,
  ``-premature_penalty`` when it was chosen while not graspable (or not visible), else 0;
- r_occl = ``exposure_weight`` * (v_after - v_before) (direct exposure: the target's visible
  fraction, :func:`target_visible_fraction`) + ``clearance_weight`` * (needed_before -
  needed_after) (indirect clearance: the oracle's count of removals still needed before the
  target can be grasped);
- r_step < 0 on every step.

Two transition models behind one interface (:class:`TransitionModel`): :class:`IdealRemoval`
(the simulator removes the chosen object when the oracle's gripper-fit check passes, else the
step is a failed attempt; :meth:`ClutterEnv.step_ideal`) for sample-efficient training, and
:class:`PhysicalPushGrasp` (an executor plans a push-grasp for the chosen object and the
simulator runs it). ``info["transition"]`` names the model on every step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from unveiler.core.registry import make_executor
from unveiler.core.types import Observation, Outcome
from unveiler.sim.env import MAX_OBJECTS, ClutterEnv
from unveiler.sim.scenes import OCCLUSION_LEVELS, SceneSpec


@dataclass(frozen=True)
class RewardConfig:
    """The constants of Eq. 2 (module docstring). The defaults are the values used for the
    shipped fine-tuning run: a retrieval is worth 1 to 1 + beta, every shaping term is a tenth
    of that or less, so that shaping guides exploration without outweighing the task."""

    alpha: float = field(default=1.0, metadata={"help": "alpha, the success reward (times 1 + beta (H - t) / H)"})
    beta: float = field(default=0.5, metadata={"help": "beta, the bonus for retrieving the target early"})
    access_bonus: float = field(default=0.2, metadata={"help": "r_access for choosing the target while the oracle finds it graspable"})
    premature_penalty: float = field(default=0.1, metadata={"help": "the penalty (a positive number) for choosing the target before it is graspable"})
    exposure_weight: float = field(default=0.3, metadata={"help": "r_occl's weight on the gain in the target's visible fraction"})
    clearance_weight: float = field(default=0.1, metadata={"help": "r_occl's weight on the fall in the oracle's removals still needed"})
    step_penalty: float = field(default=-0.05, metadata={"help": "r_step, negative"})

    def __post_init__(self) -> None:
        if self.step_penalty >= 0:
            raise ValueError(f"RewardConfig.step_penalty must be negative (Eq. 2: r_step < 0), got {self.step_penalty}")
        for name in ("alpha", "beta", "access_bonus", "premature_penalty", "exposure_weight", "clearance_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig.{name} must be non-negative, got {getattr(self, name)}")


@dataclass(frozen=True)
class MDPConfig:
    """Episodes of the selection MDP. Each field's ``help`` says what it is (also the flags' text
    in ``unveiler ppo`` and ``unveiler mdp-eval``)."""

    n_objects: tuple[int, int] = field(default=(2, 12), metadata={"help": "N drawn uniformly in [LO, HI] (the paper: 2 12)", "metavar": ("LO", "HI")})
    occlusions: tuple[str, ...] = field(
        default=OCCLUSION_LEVELS, metadata={"help": "target occlusion levels, one drawn uniformly per episode", "choices": OCCLUSION_LEVELS}
    )
    object_set: str = field(default="seen", metadata={"help": "the object set scenes are built from (training: seen)"})
    horizon: int = field(default=15, metadata={"help": "H, the episode step limit (and the H of Eq. 2)"})
    gamma: float = field(default=0.95, metadata={"help": "the discount"})

    def __post_init__(self) -> None:
        lo, hi = self.n_objects
        if not 2 <= lo <= hi <= 20:
            raise ValueError(f"MDPConfig.n_objects must satisfy 2 <= lo <= hi <= 20, got {self.n_objects}")
        unknown = [o for o in self.occlusions if o not in OCCLUSION_LEVELS]
        if not self.occlusions or unknown:
            raise ValueError(f"MDPConfig.occlusions must be a non-empty subset of {OCCLUSION_LEVELS}, got {self.occlusions}")
        if self.horizon < 1:
            raise ValueError(f"MDPConfig.horizon must be >= 1, got {self.horizon}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"MDPConfig.gamma must be in (0, 1], got {self.gamma}")


def target_visible_fraction(obs: Observation | None) -> float:
    """The target's visible fraction in ``obs``: its mask's pixels over its footprint alone
    (the non-zero cells of the target reference, which is the target's top view alone), capped
    at 1; 0 when the target is not visible or there is no observation."""
    if obs is None or obs.target_index is None:
        return 0.0
    footprint = max(int((obs.target_reference > 0).sum()), 1)
    return min(1.0, float(obs.masks[obs.target_index].sum()) / footprint)


@dataclass(frozen=True)
class StepFacts:
    """What Eq. 2 needs to know about one step.

    Attributes:
        chose_target: a_t was the target's mask.
        target_accessible: the oracle found the target graspable before the step.
        success: the step retrieved the target.
        t: steps taken including this one (1-based).
        visible_before, visible_after: the target's visible fraction around the step.
        needed_before, needed_after: the oracle's removals still needed around the step.
    """

    chose_target: bool
    target_accessible: bool
    success: bool
    t: int
    visible_before: float
    visible_after: float
    needed_before: int
    needed_after: int


def step_reward(facts: StepFacts, config: RewardConfig, horizon: int) -> tuple[float, dict[str, float]]:
    """Eq. 2 for one step: the total and each term (``success``, ``access``, ``occlusion``, ``step``)."""
    success = config.alpha * (1.0 + config.beta * (horizon - facts.t) / horizon) if facts.success else 0.0
    if facts.chose_target:
        access = config.access_bonus if facts.target_accessible else -config.premature_penalty
        occlusion = 0.0
    else:
        access = 0.0
        occlusion = config.exposure_weight * (facts.visible_after - facts.visible_before) + config.clearance_weight * (facts.needed_before - facts.needed_after)
    terms = {"success": success, "access": access, "occlusion": occlusion, "step": config.step_penalty}
    return float(sum(terms.values())), terms


# -- transition models ---------------------------------------------------------------------------


class TransitionModel(Protocol):
    """How a chosen object index becomes the next state: ``step`` returns ClutterEnv's five
    values with ``info["outcome"]`` set."""

    name: str

    def step(self, env: ClutterEnv, obs: Observation, index: int) -> tuple[Any, float, bool, bool, dict[str, Any]]: ...


class IdealRemoval:
    """The chosen object is removed when the oracle's check passes (no physics of the gripper;
    the scene settles), else the step is a failed attempt: the target needs the oracle's
    gripper fit, an obstacle needs to be free (``obstacle_fit``: a fit too;
    :meth:`ClutterEnv.step_ideal` says why that is not the default)."""

    def __init__(self, obstacle_fit: bool = False) -> None:
        self.obstacle_fit = obstacle_fit
        self.name = "ideal" + ("[obstacle_fit]" if obstacle_fit else "")

    def step(self, env: ClutterEnv, obs: Observation, index: int):
        return env.step_ideal(index, obstacle_fit=self.obstacle_fit)


class PhysicalPushGrasp:
    """The executor plans a push-grasp for the chosen object and the simulator runs it; with
    no valid push-grasp the step is a failed attempt (``NO_VALID_ACTION``, nothing moves).

    Args:
        executor: an executor registry name (``"fcn"``, ``"analytic"``) or an Executor.
        options: the executor's constructor options when it is named.
    """

    def __init__(self, executor: Any = "fcn", **options: Any) -> None:
        self.executor = make_executor(executor, **options) if isinstance(executor, str) else executor
        self.name = f"physical:{executor if isinstance(executor, str) else type(executor).__name__}"

    def step(self, env: ClutterEnv, obs: Observation, index: int):
        plan = self.executor.plan(obs, index)
        if plan.grasp is None:
            return env.step_without_action(plan.info.get("reason"))
        return env.step(plan.grasp)

    def reset(self) -> None:
        """Start of an episode: executors with memory forget the last one."""
        if hasattr(self.executor, "reset"):
            self.executor.reset()


TRANSITIONS = ("ideal", "physical")


def make_transition(name: str, executor: str = "fcn") -> TransitionModel:
    """``"ideal"`` or ``"physical"`` (with ``executor``)."""
    if name == "ideal":
        return IdealRemoval()
    if name == "physical":
        return PhysicalPushGrasp(executor)
    raise ValueError(f"unknown transition model {name!r}; known: {TRANSITIONS}")


# -- the environment -----------------------------------------------------------------------------


class SelectionEnv(gym.Env):
    """The selection MDP as a gymnasium environment over a :class:`ClutterEnv`.

    ``reset(seed=)`` -> (obs, info); ``step(index)`` -> (obs, reward, terminated, truncated,
    info). ``obs`` is ClutterEnv's Dict observation; ``info["observation"]`` is the typed
    Observation the SRE reads, ``info["action_mask"]`` (MAX_OBJECTS,) bool marks the visible
    objects, ``info["reward_terms"]`` gives Eq. 2 term by term, ``info["transition"]`` the model.
    The episode ends on retrieval, target lost or a simulator fault, and is truncated after
    ``MDPConfig.horizon`` steps.
    """

    def __init__(
        self, transition: TransitionModel | None = None, mdp: MDPConfig = MDPConfig(), reward: RewardConfig = RewardConfig(), env: ClutterEnv | None = None
    ) -> None:
        super().__init__()
        self.transition = transition or IdealRemoval()
        self.mdp = mdp
        self.reward_config = reward
        self.env = env or ClutterEnv(max_steps=mdp.horizon)
        self.observation_space = self.env.observation_space
        self.action_space = spaces.Discrete(MAX_OBJECTS)
        self.scene: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A fresh scene: N and the occlusion level drawn from ``seed``. Raises SceneError when no
        scene meets them (the caller moves on to another seed)."""
        super().reset(seed=seed)
        rng = self.np_random
        lo, hi = self.mdp.n_objects
        n = int(rng.integers(lo, hi + 1))
        occlusion = str(self.mdp.occlusions[int(rng.integers(len(self.mdp.occlusions)))])
        self.scene = {"n_objects": n, "occlusion": occlusion, "seed": seed}
        spec = SceneSpec((n, n), occlusion, self.mdp.object_set)
        gym_obs, info = self.env.reset(seed=int(rng.integers(2**31)), options={"scene": spec, "max_steps": self.mdp.horizon})
        if hasattr(self.transition, "reset"):
            self.transition.reset()
        return gym_obs, self._info(info)

    def step(self, action):
        obs = self.env.current_observation
        if obs is None:
            raise RuntimeError("call reset() before step()")
        index = int(action)
        if not 0 <= index < obs.n_objects:
            raise ValueError(f"action {index} is not one of the {obs.n_objects} visible objects")
        labels = self.env.oracle_labels()
        accessible = bool(labels is not None and labels.target_graspable)
        needed_before = labels.total_removals if labels is not None else 0
        visible_before = target_visible_fraction(obs)
        gym_obs, _, terminated, truncated, info = self.transition.step(self.env, obs, index)
        outcome = info["outcome"]
        after = self.env.oracle_labels()
        facts = StepFacts(
            chose_target=obs.target_index is not None and index == obs.target_index,
            target_accessible=accessible,
            success=outcome is Outcome.TARGET_RETRIEVED,
            t=self.env.steps,
            visible_before=visible_before,
            visible_after=visible_before if terminated else target_visible_fraction(self.env.current_observation),
            needed_before=needed_before,
            needed_after=needed_before if terminated or after is None else after.total_removals,
        )
        reward, terms = step_reward(facts, self.reward_config, self.mdp.horizon)
        truncated = bool(truncated or (not terminated and self.env.steps >= self.mdp.horizon))
        info = self._info(info)
        info["reward_terms"] = terms
        return gym_obs, reward, bool(terminated), truncated, info

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        obs = self.env.current_observation
        mask = np.zeros(MAX_OBJECTS, dtype=bool)
        if obs is not None:
            mask[: min(obs.n_objects, MAX_OBJECTS)] = True
        return {**info, "action_mask": mask, "transition": self.transition.name, "scene": dict(self.scene)}

    def close(self) -> None:
        self.env.close()

    def config(self) -> dict[str, Any]:
        """The MDP, reward and transition model, for records."""
        return {"mdp": asdict(self.mdp), "reward": asdict(self.reward_config), "transition": self.transition.name}
