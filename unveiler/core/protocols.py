"""The two component interfaces of the factorised policy (DESIGN section 5)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from unveiler.core.types import ExecutionPlan, Observation, Selection


@runtime_checkable
class Selector(Protocol):
    """Decides which visible object to remove next: pi_sel(i | s, t).

    ``select`` returns a distribution over ``obs.masks`` and the chosen index; the target itself
    is chosen when it can be grasped. A selector may define ``reset()`` to clear episode state.
    """

    def select(self, obs: Observation) -> Selection: ...


@runtime_checkable
class Executor(Protocol):
    """Decides how to remove object ``index``: pi_exec(a | s, i).

    ``plan`` returns an :class:`ExecutionPlan`; an object with no valid push-grasp gives a plan
    whose ``grasp`` is None (never an exception). An executor may define ``reset()``.
    """

    def plan(self, obs: Observation, index: int) -> ExecutionPlan: ...


def reset_component(component: object) -> None:
    """Call ``component.reset()`` when the component defines it (the method is optional)."""
    reset = getattr(component, "reset", None)
    if callable(reset):
        reset()
