"""Core contracts: types, protocols, registries, the factorised policy, the episode runner,
seeding and workspace geometry. Numpy only; never imports a simulator."""

from unveiler.core.geometry import (
    DEFAULT_BOUNDS,
    DEFAULT_PIXEL_SIZE,
    N_ROTATIONS,
    GripperSpec,
    Workspace,
    angle_bin,
    bin_angle,
)
from unveiler.core.policy import FactorisedPolicy, NoScoreMapsError, softmax_score_maps
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.protocols import Executor, Selector
from unveiler.core.records import EpisodeRecord, ObservationSummary, RecordError, StepRecord
from unveiler.core.registry import (
    EnvironmentRequiredError,
    UnknownComponentError,
    available_executors,
    available_selectors,
    make_executor,
    make_selector,
    needs_env,
    register_executor,
    register_lazy_executor,
    register_lazy_selector,
    register_selector,
)
from unveiler.core.runner import DEFAULT_MAX_STEPS, run_episode
from unveiler.core.seeding import make_rng, seed_everything, split_seed
from unveiler.core.types import (
    ActionError,
    Decision,
    ExecutionPlan,
    Observation,
    ObservationError,
    Outcome,
    PushGrasp,
    Selection,
    SelectionError,
    Timings,
)

__all__ = [
    "DEFAULT_BOUNDS",
    "DEFAULT_PIXEL_SIZE",
    "DEFAULT_MAX_STEPS",
    "N_ROTATIONS",
    "ActionError",
    "Decision",
    "EnvironmentRequiredError",
    "EpisodeRecord",
    "ExecutionPlan",
    "Executor",
    "FactorisedPolicy",
    "GripperSpec",
    "NoScoreMapsError",
    "Observation",
    "ObservationError",
    "ObservationSummary",
    "Outcome",
    "PolicySpec",
    "PushGrasp",
    "RecordError",
    "Selection",
    "SelectionError",
    "Selector",
    "StepRecord",
    "Timings",
    "UnknownComponentError",
    "Workspace",
    "angle_bin",
    "available_executors",
    "available_selectors",
    "bin_angle",
    "make_executor",
    "make_rng",
    "make_selector",
    "needs_env",
    "register_executor",
    "register_lazy_executor",
    "register_lazy_selector",
    "register_selector",
    "run_episode",
    "seed_everything",
    "softmax_score_maps",
    "split_seed",
]
