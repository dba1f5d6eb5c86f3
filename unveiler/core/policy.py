"""The factorised policy of Eq. 1: pi(a | s) = sum_i pi_sel(i | s, t) * pi_exec(a | s, i)."""

from __future__ import annotations

import time

import numpy as np

from unveiler.core.protocols import Executor, Selector, reset_component
from unveiler.core.types import Decision, ExecutionPlan, Observation, Selection, SelectionError, Timings


class NoScoreMapsError(RuntimeError):
    """The executor gives no score maps, so the marginal action distribution is undefined."""


def softmax_score_maps(score_maps: np.ndarray) -> np.ndarray:
    """pi_exec over (bin, row, col) from (16, H, W) logits; -inf entries get probability 0.

    Returns (16, H, W) float64 summing to 1, or all zeros when every entry is -inf.
    """
    logits = np.asarray(score_maps, dtype=np.float64)
    peak = logits.max()
    if not np.isfinite(peak):
        return np.zeros_like(logits)
    weights = np.exp(logits - peak)
    normalised: np.ndarray = weights / weights.sum()
    return normalised


class FactorisedPolicy:
    """A selector in front of an executor; both are measured apart.

    ``act`` asks the selector for an object and the executor for a push-grasp on it, timing each.

    Args:
        fallback: when the executor has no valid push-grasp for the selected object, try the
            other objects in decreasing selection probability (those with probability > 0)
            and execute the first that has one. The returned selection then carries the
            executed index, with the selector's own choice in ``info["selected"]`` so that
            selection error can still be measured on it. Off by default: each component is
            then measured exactly as it is.
    """

    def __init__(self, selector: Selector, executor: Executor, fallback: bool = False) -> None:
        if not callable(getattr(selector, "select", None)):
            raise TypeError(f"selector must have a select(obs) method, got {type(selector).__name__}")
        if not callable(getattr(executor, "plan", None)):
            raise TypeError(f"executor must have a plan(obs, index) method, got {type(executor).__name__}")
        self.selector = selector
        self.executor = executor
        self.fallback = bool(fallback)

    def reset(self) -> None:
        """Clear both components' episode state (for those that keep any)."""
        reset_component(self.selector)
        reset_component(self.executor)

    def _select(self, obs: Observation) -> Selection:
        selection = self.selector.select(obs)
        if not isinstance(selection, Selection):
            raise TypeError(f"{type(self.selector).__name__}.select returned {type(selection).__name__}, not a Selection")
        if selection.probs.shape != (obs.n_objects,):
            raise SelectionError(f"{type(self.selector).__name__} gave {selection.probs.shape[0]} probabilities for {obs.n_objects} objects")
        return selection

    def _plan(self, obs: Observation, index: int) -> ExecutionPlan:
        plan = self.executor.plan(obs, index)
        if not isinstance(plan, ExecutionPlan):
            raise TypeError(f"{type(self.executor).__name__}.plan returned {type(plan).__name__}, not an ExecutionPlan")
        return plan

    def act(self, obs: Observation) -> Decision:
        """Select an object, plan a push-grasp for it; timings are wall-clock seconds."""
        start = time.perf_counter()
        selection = self._select(obs)
        selected = time.perf_counter()
        plan = self._plan(obs, selection.index)
        if self.fallback and not plan.is_valid:
            selection, plan = self._fall_back(obs, selection, plan)
        done = time.perf_counter()
        return Decision(selection=selection, plan=plan, timings=Timings(selector_s=selected - start, executor_s=done - selected))

    def _fall_back(self, obs: Observation, selection: Selection, plan: ExecutionPlan) -> tuple[Selection, ExecutionPlan]:
        order = [int(i) for i in np.argsort(-selection.probs, kind="stable") if selection.probs[i] > 0 and i != selection.index]
        for index in order:
            candidate = self._plan(obs, index)
            if candidate.is_valid:
                info = {**selection.info, "selected": selection.index, "fallback": True}
                return Selection(selection.probs, index, selection.scores, info), candidate
        return selection, plan

    def action_distribution(self, obs: Observation) -> np.ndarray:
        """The marginal pi(a | s) of Eq. 1 over (rotation bin, start pixel).

        Plans every object with non-zero selection probability and mixes the executor's
        softmaxed score maps with the selector's probabilities. Objects whose plan has no
        feasible action carry no action mass; the rest is renormalised over the objects that do.

        Returns:
            (16, H, W) float64 summing to 1.
        Raises:
            NoScoreMapsError: the executor returns no score maps, or no object has a feasible action.
        """
        selection = self._select(obs)
        mixture = np.zeros((16, *obs.shape), dtype=np.float64)
        for index in np.flatnonzero(selection.probs > 0):
            plan = self._plan(obs, int(index))
            if plan.score_maps is None:
                raise NoScoreMapsError(f"{type(self.executor).__name__} returns no score maps; pi(a|s) is undefined")
            if plan.score_maps.shape[1:] != obs.shape:
                raise NoScoreMapsError(f"score maps of shape {plan.score_maps.shape} do not match the heightmap {obs.shape}")
            mixture += selection.probs[index] * softmax_score_maps(plan.score_maps)
        total = mixture.sum()
        if total <= 0:
            raise NoScoreMapsError("no selected object has a feasible action")
        distribution: np.ndarray = mixture / total
        return distribution
