"""The error decomposition of DESIGN.md section 7 and the check of the paper's bound.

    J(pi*) - J(pi) <= H * Delta * eps_sel + eps_exec

- ``J``: task completion. ``J(pi*) = 1``: the ideal policy retrieves every target (the paper
  leaves pi* abstract; 1 is the value no policy can beat, so the check is the strictest).
- ``eps_sel``: the fraction of the policy's steps whose selector pick is outside the oracle's
  acceptable set (:attr:`Summary.selection_error`).
- ``eps_exec``: what the executor loses on its own, measured with the oracle selector in front
  of it: in the bound it is the completion the oracle pair misses, 1 - J(oracle + executor)
  (completion units, like the left side); the per-attempt failure rate given an acceptable
  object is reported beside it.
- ``H``: steps per episode. The bound is checked with the observed mean of the evaluated
  policy; the cap gives a looser right side, also reported.
- ``Delta``: the completion one wrong pick costs, measured by injecting wrong picks: the
  ``noisy`` selector replaces the oracle's pick by a wrong object at rates p, and Delta is
  minus the least-squares slope of completion against wrong picks per episode over the rates
  (p = 0 is the oracle pair itself). The rate is randomised, so the slope is causal: harder
  scenes do not get more wrong picks. Its interval is a percentile bootstrap over episodes.

The verdict uses the intervals: ``holds`` when the left side's upper bound is below the right
side's lower bound, ``violated`` when the left side's lower bound exceeds the right side's
upper bound, ``inconclusive`` otherwise; the margin is right minus left at the point estimates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from unveiler.core.records import EpisodeRecord
from unveiler.eval.metrics import Rate, Summary

BOOTSTRAP_SAMPLES = 2000


def wrong_picks(record: EpisodeRecord) -> int:
    """Steps of an episode whose selector pick was outside the acceptable set."""
    return sum(s.selection_correct is False for s in record.steps)


@dataclass(frozen=True)
class DeltaEstimate:
    """Delta with its 95% bootstrap interval, and the points it was fitted on.

    Attributes:
        value: completion lost per wrong pick (NaN when the picks did not vary).
        ci: percentile bootstrap interval.
        points: per injection rate, (rate, episodes, mean wrong picks per episode, completion).
    """

    value: float
    ci: tuple[float, float]
    points: tuple[tuple[float, int, float, float], ...]


def _slope(picks: Sequence[np.ndarray], success: Sequence[np.ndarray]) -> float:
    x = np.array([p.mean() for p in picks])
    y = np.array([s.mean() for s in success])
    if np.ptp(x) == 0:
        return float("nan")
    return float(-np.polyfit(x, y, 1)[0])


def estimate_delta(by_rate: Mapping[float, Sequence[EpisodeRecord]], seed: int = 0) -> DeltaEstimate:
    """Delta from episodes of the noisy oracle at several injection rates (rate -> records)."""
    rates = sorted(r for r, records in by_rate.items() if records)
    if len(rates) < 2:
        raise ValueError(f"Delta needs episodes at two or more injection rates, got rates {sorted(by_rate)}")
    picks = [np.array([wrong_picks(r) for r in by_rate[rate]], dtype=float) for rate in rates]
    success = [np.array([r.success for r in by_rate[rate]], dtype=float) for rate in rates]
    value = _slope(picks, success)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(BOOTSTRAP_SAMPLES):
        chosen = [rng.integers(len(p), size=len(p)) for p in picks]
        draws.append(_slope([p[c] for p, c in zip(picks, chosen)], [s[c] for s, c in zip(success, chosen)]))
    draws_arr = np.array([d for d in draws if np.isfinite(d)])
    ci = (float(np.percentile(draws_arr, 2.5)), float(np.percentile(draws_arr, 97.5))) if draws_arr.size else (float("nan"), float("nan"))
    points = tuple((float(rate), len(p), float(p.mean()), float(s.mean())) for rate, p, s in zip(rates, picks, success))
    return DeltaEstimate(value, ci, points)


@dataclass(frozen=True)
class BoundCheck:
    """One policy's bound check in one condition (fields as in the module docstring).

    Attributes:
        gap, gap_ci: J(pi*) - J(pi) = 1 - completion, with the Wilson interval.
        horizon: H used (observed mean steps); horizon_cap: the step cap.
        eps_sel: the policy's selection error.
        eps_exec, eps_exec_ci: 1 - completion of oracle + the same executor.
        eps_exec_attempt: the oracle pair's failed attempts / attempts.
        delta: the Delta estimate used.
        bound, bound_ci: H * Delta * eps_sel + eps_exec and its interval.
        bound_at_cap: the same with H = the step cap.
        verdict: ``holds``, ``violated`` or ``inconclusive``.
        margin: bound - gap.
    """

    gap: float
    gap_ci: tuple[float, float]
    horizon: float
    horizon_cap: int
    eps_sel: Rate
    eps_exec: float
    eps_exec_ci: tuple[float, float]
    eps_exec_attempt: Rate
    delta: DeltaEstimate
    bound: float
    bound_ci: tuple[float, float]
    bound_at_cap: float
    verdict: str
    margin: float


def _product_interval(h: float, delta: tuple[float, float], eps: tuple[float, float]) -> tuple[float, float]:
    """Interval of h * Delta * eps for intervals of Delta and eps (eps >= 0, Delta of any sign)."""
    corners = [h * d * e for d in delta for e in eps]
    return (min(corners), max(corners))


def check_bound(policy: Summary, oracle: Summary, delta: DeltaEstimate, max_steps: int) -> BoundCheck:
    """The bound for ``policy`` given the oracle pair with the same executor and Delta."""
    gap = 1.0 - policy.completion
    gap_ci = (1.0 - policy.completion_ci[1], 1.0 - policy.completion_ci[0])
    eps_exec = 1.0 - oracle.completion
    eps_exec_ci = (1.0 - oracle.completion_ci[1], 1.0 - oracle.completion_ci[0])
    eps_sel = policy.selection_error
    eps_point = eps_sel.value if eps_sel.n else 0.0
    eps_ci = eps_sel.ci if eps_sel.n else (0.0, 0.0)
    h = policy.mean_steps
    delta_point = delta.value if np.isfinite(delta.value) else 0.0
    bound = h * delta_point * eps_point + eps_exec
    low, high = _product_interval(h, delta.ci if np.all(np.isfinite(delta.ci)) else (delta_point, delta_point), eps_ci)
    bound_ci = (low + eps_exec_ci[0], high + eps_exec_ci[1])
    if gap_ci[1] <= bound_ci[0]:
        verdict = "holds"
    elif gap_ci[0] > bound_ci[1]:
        verdict = "violated"
    else:
        verdict = "inconclusive"
    return BoundCheck(
        gap=gap,
        gap_ci=gap_ci,
        horizon=h,
        horizon_cap=max_steps,
        eps_sel=eps_sel,
        eps_exec=eps_exec,
        eps_exec_ci=eps_exec_ci,
        eps_exec_attempt=Rate.of(oracle.grasp_success.n - oracle.grasp_success.k, oracle.grasp_success.n),
        delta=delta,
        bound=bound,
        bound_ci=bound_ci,
        bound_at_cap=max_steps * delta_point * eps_point + eps_exec,
        verdict=verdict,
        margin=bound - gap,
    )
