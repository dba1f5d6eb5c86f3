"""Unveiler: retrieve a target object from dense tabletop clutter.

The policy factorises into a Selector (which object to remove next) and an Executor (how to
remove it): pi(a | s) = sum_i pi_sel(i | s, t) * pi_exec(a | s, i). Build both by name::

    from unveiler import FactorisedPolicy, make_executor, make_selector
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    decision = policy.act(observation)
"""

# The component packages register the built-in selectors and executors (the heavy ones by name
# only), so that every built-in name resolves after ``import unveiler``; core names none of them.
import unveiler.executors  # noqa: F401
import unveiler.selectors  # noqa: F401
from unveiler.core import (
    Decision,
    EpisodeRecord,
    ExecutionPlan,
    Executor,
    FactorisedPolicy,
    GripperSpec,
    Observation,
    ObservationError,
    Outcome,
    PushGrasp,
    Selection,
    Selector,
    StepRecord,
    Workspace,
    available_executors,
    available_selectors,
    make_executor,
    make_selector,
    run_episode,
)

__version__ = "0.1.0"

__all__ = [
    "Decision",
    "EpisodeRecord",
    "ExecutionPlan",
    "Executor",
    "FactorisedPolicy",
    "GripperSpec",
    "Observation",
    "ObservationError",
    "Outcome",
    "PushGrasp",
    "Selection",
    "Selector",
    "StepRecord",
    "Workspace",
    "available_executors",
    "available_selectors",
    "make_executor",
    "make_selector",
    "run_episode",
    "__version__",
]
