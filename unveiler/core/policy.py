"""The factorised policy of Eq. 1: pi(a | s) = sum_i pi_sel(i | s, t) * pi_exec(a | s, i).

Two ways to decide (``FactorisedPolicy(decide=...)``):

- ``"sequential"`` (the paper's): the selector's argmax, then the executor's argmax for it.
- ``"joint"``: Eq. 1 is a joint distribution over (object, push-grasp), and acting on the two
  argmaxes in turn ignores whether the chosen object can be grasped from where it lies. The
  selector's ``top_k`` most probable objects are planned in one batched call of the executor
  (``plan_objects``), each plan carrying the executor's predicted probability that its
  push-grasp lifts that object alone (``plan.info["success_probability"]``, the ``fcn``
  decoder's success head), and the pair maximising

      score(i) = pi_sel(i | s) ** selector_weight * P(success | s, i, a_i)

  is executed, a_i the executor's best push-grasp for object i. With ``selector_weight=1``
  (default) it is the probability that the step both removes an object the selector would
  remove and succeeds, if those were independent; 0 ranks the top-K by success alone
  (``objective="product"``, the default).

  ``objective="progress"``: the expected progress toward the target that the step makes,

      score(i) = value(i) * P(success | s, i, a_i),
      value(target) = 1,  value(obstacle i) = obstacle_value * (pi_sel(i | s) / max_j pi_sel(j | s)) ** selector_weight,

  and the visible target is always a candidate, whatever its rank. Lifting the target ends the
  episode; lifting an obstacle is worth at most ``obstacle_value`` (< 1) of that, the
  selector's most probable object the most, since at least one more attempt is still needed
  after it and the protocol allows few. It acts on Eq. 1 where the product objective does
  not: a target the decoder can lift from where it lies is taken although the selector rates
  an obstacle higher (a selector trained on the oracle's labels
  sends the decoder to the target only when the oracle's fit test passes, while a push-grasp
  often lifts a target that test calls blocked). The target is planned first, alone; the other
  candidates only when its predicted success is at most ``obstacle_value``, since above that no
  obstacle can beat it (the same choice as planning all of them, for one object's cost).

  The selector's own pick stays in ``selection.info["selected"]``, so eps_sel is measured on
  it as in the sequential mode; ``selection.info["decided"]`` says which mode decided and
  ``selection.info["candidates"]`` what each candidate scored.
"""

from __future__ import annotations

import time
from typing import Any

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


DECISIONS = ("sequential", "joint")
OBJECTIVES = ("product", "progress")


class FactorisedPolicy:
    """A selector in front of an executor; both are measured apart.

    ``act`` asks the selector for an object and the executor for a push-grasp on it, timing each
    (``decide``: the module docstring).

    Args:
        fallback: when the executor has no valid push-grasp for the selected object, try the
            other objects in decreasing selection probability (those with probability > 0)
            and execute the first that has one. The returned selection then carries the
            executed index, with the selector's own choice in ``info["selected"]`` so that
            selection error can still be measured on it. Off by default: each component is
            then measured exactly as it is.
        decide: ``"sequential"`` or ``"joint"`` (module docstring).
        top_k: (joint) how many of the most probable objects are scored; 0 scores every object
            with non-zero probability. The progress objective adds the visible target when
            it is not among them (K + 1 candidates).
        selector_weight: (joint) the exponent of pi_sel in the score, >= 0.
        objective: (joint) ``"product"`` or ``"progress"`` (module docstring).
        obstacle_value: (joint, ``"progress"``) what lifting the selector's most probable
            obstacle is worth against lifting the target, in (0, 1].
    """

    def __init__(
        self,
        selector: Selector,
        executor: Executor,
        fallback: bool = False,
        decide: str = "sequential",
        top_k: int = 3,
        selector_weight: float = 1.0,
        objective: str = "product",
        obstacle_value: float = 0.5,
    ) -> None:
        if not callable(getattr(selector, "select", None)):
            raise TypeError(f"selector must have a select(obs) method, got {type(selector).__name__}")
        if not callable(getattr(executor, "plan", None)):
            raise TypeError(f"executor must have a plan(obs, index) method, got {type(executor).__name__}")
        self.selector = selector
        self.executor = executor
        self.fallback = bool(fallback)
        if decide not in DECISIONS:
            raise ValueError(f"decide must be one of {DECISIONS}, got {decide!r}")
        if decide == "joint" and not callable(getattr(executor, "plan_objects", None)):
            raise TypeError(f"the joint decision needs an executor with plan_objects(obs, indices) (the fcn decoder); {type(executor).__name__} has none")
        if decide == "joint" and getattr(executor, "predicts_success", True) is False:
            raise TypeError(
                f"the joint decision needs the executor's predicted success; this {type(executor).__name__} has no success head "
                "(use decoder weights trained on outcomes, e.g. fcn[weights=fcn-compact-outcomes.safetensors])"
            )
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 0:
            raise ValueError(f"top_k must be an integer >= 0 (0: every object), got {top_k!r}")
        if isinstance(selector_weight, bool) or not isinstance(selector_weight, (int, float)) or not selector_weight >= 0:
            raise ValueError(f"selector_weight must be a number >= 0, got {selector_weight!r}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        if isinstance(obstacle_value, bool) or not isinstance(obstacle_value, (int, float)) or not 0 < obstacle_value <= 1:
            raise ValueError(f"obstacle_value must be a number in (0, 1], got {obstacle_value!r}")
        self.decide, self.top_k, self.selector_weight = decide, top_k, float(selector_weight)
        self.objective, self.obstacle_value = objective, float(obstacle_value)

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
        if self.decide == "joint":
            selection, plan = self._decide_jointly(obs, selection)
        else:
            plan = self._plan(obs, selection.index)
            selection = Selection(selection.probs, selection.index, selection.scores, {**selection.info, "decided": "sequential"})
        if self.fallback and not plan.is_valid:
            selection, plan = self._fall_back(obs, selection, plan)
        done = time.perf_counter()
        return Decision(selection=selection, plan=plan, timings=Timings(selector_s=selected - start, executor_s=done - selected))

    def _decide_jointly(self, obs: Observation, selection: Selection) -> tuple[Selection, ExecutionPlan]:
        """The top-K objects planned in one batched call (two under the progress objective,
        below), the best-scoring pair chosen (module docstring); a candidate without a valid
        plan scores 0. When none has one, the
        selector's pick and its plan are returned (the fallback, when on, goes on from there).

        Progress objective: the visible target is planned first, alone, and the other candidates
        only when its predicted success is at most ``obstacle_value``. An obstacle is worth at
        most ``obstacle_value`` and succeeds with probability at most 1, so a target above that
        wins whatever the others would score: the choice is the one planning every candidate
        gives, for one object's cost (most steps where the target is visible). The candidates
        not planned are recorded with ``planned`` False and no success or score."""
        ranked = [int(i) for i in np.argsort(-selection.probs, kind="stable") if selection.probs[i] > 0]
        candidates = ranked if self.top_k == 0 else ranked[: self.top_k]
        if selection.index not in candidates:  # a selector that does not pick its own argmax
            room = len(candidates) if self.top_k == 0 or len(candidates) < self.top_k else self.top_k - 1
            candidates = [selection.index, *candidates[:room]]
        target = obs.target_index
        if self.objective == "progress" and target is not None and target not in candidates:
            candidates.append(target)
        plans: dict[int, ExecutionPlan] = {}
        rest = candidates
        if self.objective == "progress" and target is not None and len(candidates) > 1:
            plans[target] = self._plan_batch(obs, [target])[0]
            target_wins = plans[target].is_valid and self._success(plans[target]) > self.obstacle_value
            rest = [] if target_wins else [i for i in candidates if i != target]
        if rest:
            plans.update(zip(rest, self._plan_batch(obs, rest)))
        scored = []
        for index in candidates:
            entry: dict[str, Any] = {"index": index, "prob": float(selection.probs[index]), "value": self._value(selection.probs, index, target)}
            plan = plans.get(index)
            if plan is None:
                scored.append({**entry, "success": None, "score": None, "valid": None, "planned": False})
                continue
            success = self._success(plan)
            scored.append({**entry, "success": success, "score": entry["value"] * success if plan.is_valid else 0.0, "valid": plan.is_valid, "planned": True})
        planned = [j for j, entry in enumerate(scored) if entry["planned"]]
        best = max(planned, key=lambda j: (scored[j]["valid"], scored[j]["score"], -j))
        chosen, plan = candidates[best], plans[candidates[best]]
        if not plan.is_valid:
            chosen, plan = selection.index, plans[selection.index]
        note = getattr(self.executor, "note_executed", None)
        if callable(note):
            note(obs, plan)
        info = {**selection.info, "selected": selection.index, "decided": "joint", "candidates": scored}
        return Selection(selection.probs, chosen, selection.scores, info), plan

    def _plan_batch(self, obs: Observation, indices: list[int]) -> list[ExecutionPlan]:
        """One batched ``plan_objects`` call, its answer checked."""
        plans = self.executor.plan_objects(obs, indices)  # type: ignore[attr-defined]  # checked in __init__
        if len(plans) != len(indices) or not all(isinstance(p, ExecutionPlan) for p in plans):
            raise TypeError(f"{type(self.executor).__name__}.plan_objects must return one ExecutionPlan per object")
        return list(plans)

    def _success(self, plan: ExecutionPlan) -> float:
        """The executor's predicted success of ``plan`` (0 for no valid action); a probability
        outside [0, 1] is refused (the progress objective's early choice relies on it)."""
        if not plan.is_valid:
            return 0.0
        if "success_probability" not in plan.info:
            raise TypeError(
                f"the joint decision needs the executor's predicted success (plan.info['success_probability']); "
                f"{type(self.executor).__name__} gave none (an fcn decoder needs a success head)"
            )
        success = float(plan.info["success_probability"])
        if not 0.0 <= success <= 1.0:
            raise ValueError(f"{type(self.executor).__name__} gave success_probability {success!r}, not a probability in [0, 1]")
        return success

    def _value(self, probs: np.ndarray, index: int, target: int | None) -> float:
        """What lifting object ``index`` is worth under the objective (module docstring)."""
        if self.objective == "product":
            return float(float(probs[index]) ** self.selector_weight)  # float ** float is typed Any
        if index == target:
            return 1.0
        return float(self.obstacle_value * float(probs[index] / probs.max()) ** self.selector_weight)

    def _fall_back(self, obs: Observation, selection: Selection, plan: ExecutionPlan) -> tuple[Selection, ExecutionPlan]:
        order = [int(i) for i in np.argsort(-selection.probs, kind="stable") if selection.probs[i] > 0 and i != selection.index]
        for index in order:
            candidate = self._plan(obs, index)
            if candidate.is_valid:
                info = {**selection.info, "selected": int(selection.info.get("selected", selection.index)), "fallback": True}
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
