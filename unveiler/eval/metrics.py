"""Summaries of episode records: completion with confidence intervals, steps, outcomes."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Sequence

from scipy.stats import binomtest

from unveiler.core.records import EpisodeRecord


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion (sound near 0 and 1, unlike the normal one),
    from scipy; (0, 1) when there are no trials."""
    if n == 0:
        return (0.0, 1.0)
    interval = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(interval.low), float(interval.high))


@dataclass(frozen=True)
class Summary:
    """Figures of a group of episodes.

    Attributes:
        episodes: how many.
        completion: fraction that retrieved the target, with its 95% Wilson interval.
        mean_steps: steps per episode (the final grasp counts), all episodes.
        mean_steps_success: the same over successful episodes (NaN when none).
        outcomes: step outcome -> count.
        faults: episodes that ended with an error.
        mean_decision_ms: mean selector + executor wall time per step.
    """

    episodes: int
    completion: float
    completion_ci: tuple[float, float]
    mean_steps: float
    mean_steps_success: float
    outcomes: dict[str, int]
    faults: int
    mean_decision_ms: float


def summarise(records: Sequence[EpisodeRecord]) -> Summary:
    n = len(records)
    successes = sum(r.success for r in records)
    steps = [r.n_steps for r in records]
    good = [r.n_steps for r in records if r.success]
    outcomes = Counter(s.outcome.value for r in records for s in r.steps)
    timings = [s.timings.total_s for r in records for s in r.steps]
    return Summary(
        episodes=n,
        completion=successes / n if n else float("nan"),
        completion_ci=wilson_interval(successes, n),
        mean_steps=sum(steps) / n if n else float("nan"),
        mean_steps_success=sum(good) / len(good) if good else float("nan"),
        outcomes=dict(sorted(outcomes.items())),
        faults=sum(r.error is not None for r in records),
        mean_decision_ms=1000 * sum(timings) / len(timings) if timings else float("nan"),
    )
