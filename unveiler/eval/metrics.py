"""Summaries of episode records: completion with confidence intervals, steps, outcomes."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest
from scipy.stats import t as t_distribution

from unveiler.core.records import EpisodeRecord


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion (sound near 0 and 1, unlike the normal one),
    from scipy; (0, 1) when there are no trials."""
    if n == 0:
        return (0.0, 1.0)
    interval = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(interval.low), float(interval.high))


@dataclass(frozen=True)
class Rate:
    """A proportion k / n with its 95% Wilson interval (NaN and (0, 1) when n = 0)."""

    k: int
    n: int
    value: float
    ci: tuple[float, float]

    @classmethod
    def of(cls, k: int, n: int) -> Rate:
        return cls(int(k), int(n), k / n if n else float("nan"), wilson_interval(k, n))


@dataclass(frozen=True)
class Summary:
    """Figures of a group of episodes.

    Attributes:
        episodes: how many.
        completion: fraction that retrieved the target, with its 95% Wilson interval.
        mean_steps: steps per episode (the final grasp counts), all episodes.
        steps_ci: the 95% Student-t interval of ``mean_steps``.
        mean_steps_success: the same over successful episodes (NaN when none).
        outcomes: step outcome -> count.
        faults: episodes that ended with an error.
        mean_decision_ms: mean selector + executor wall time per step.
        first_attempt: episodes whose first executed push-grasp lifted the object it was
            planned for, alone, over episodes with an executed push-grasp.
        grasp_success: executed push-grasps that lifted the object they were planned for,
            alone, over executed push-grasps (steps without a valid action are not attempts).
        selection_error: eps_sel, steps whose selector pick (before any fallback) is outside
            the oracle's acceptable set, over steps the oracle labelled with a non-empty set.
        selector_ms, executor_ms: median wall time per step of each component.
        selector_fallback: steps on which a selector that can fall back (the ``vlm``: no valid
            answer from its endpoint) let its fallback decide, over the steps of such selectors
            (n = 0 for the others); ``selection.info["fallback"]`` says so per step.
    """

    episodes: int
    completion: float
    completion_ci: tuple[float, float]
    mean_steps: float
    mean_steps_success: float
    steps_ci: tuple[float, float]
    outcomes: dict[str, int]
    faults: int
    mean_decision_ms: float
    first_attempt: Rate
    grasp_success: Rate
    selection_error: Rate
    selector_ms: float
    executor_ms: float
    selector_fallback: Rate


def mean_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """Student-t interval of a mean (scipy); (NaN, NaN) with fewer than two values."""
    if len(values) < 2:
        return (float("nan"), float("nan"))
    mean, sem = float(np.mean(values)), float(np.std(values, ddof=1)) / np.sqrt(len(values))
    if sem == 0:
        return (mean, mean)
    low, high = t_distribution.interval(confidence, len(values) - 1, loc=mean, scale=sem)
    return (float(low), float(high))


def _median_ms(values: list[float]) -> float:
    return 1000 * float(np.median(values)) if values else float("nan")


def summarise(records: Sequence[EpisodeRecord]) -> Summary:
    n = len(records)
    successes = sum(r.success for r in records)
    steps = [r.n_steps for r in records]
    good = [r.n_steps for r in records if r.success]
    all_steps = [s for r in records for s in r.steps]
    outcomes = Counter(s.outcome.value for s in all_steps)
    timings = [s.timings.total_s for s in all_steps]
    executed = [s for s in all_steps if s.executed]
    firsts = [next(s for s in r.steps if s.executed) for r in records if any(s.executed for s in r.steps)]
    labelled = [s.selection_correct for s in all_steps if s.selection_correct is not None]
    can_fall_back = [s for s in all_steps if "fallback" in s.selection.info]
    return Summary(
        episodes=n,
        completion=successes / n if n else float("nan"),
        completion_ci=wilson_interval(successes, n),
        mean_steps=sum(steps) / n if n else float("nan"),
        mean_steps_success=sum(good) / len(good) if good else float("nan"),
        steps_ci=mean_interval(steps),
        outcomes=dict(sorted(outcomes.items())),
        faults=sum(r.error is not None for r in records),
        mean_decision_ms=1000 * sum(timings) / len(timings) if timings else float("nan"),
        first_attempt=Rate.of(sum(s.removed_selected for s in firsts), len(firsts)),
        grasp_success=Rate.of(sum(s.removed_selected for s in executed), len(executed)),
        selection_error=Rate.of(sum(not ok for ok in labelled), len(labelled)),
        selector_ms=_median_ms([s.timings.selector_s for s in all_steps]),
        executor_ms=_median_ms([s.timings.executor_s for s in all_steps]),
        selector_fallback=Rate.of(sum(s.selection.info["fallback"] is not None for s in can_fall_back), len(can_fall_back)),
    )
