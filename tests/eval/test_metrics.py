import math

import pytest

from unveiler.core.records import EpisodeRecord, ObservationSummary, StepRecord
from unveiler.core.types import ExecutionPlan, Outcome, Selection, Timings
from unveiler.eval.conditions import GRID, Condition
from unveiler.eval.metrics import summarise, wilson_interval
from unveiler.eval.tables import summary_table


def episode(outcomes, error=None):
    summary = ObservationSummary(3, 0, (10.0, 10.0), (100, 100))
    steps = tuple(
        StepRecord(t, summary, Selection(probs=[1.0, 0.0, 0.0], index=0), None, ExecutionPlan(None), o, Timings(0.01, 0.02)) for t, o in enumerate(outcomes)
    )
    return EpisodeRecord(f"e{len(outcomes)}", None, 15, steps, error=error)


def test_wilson_interval_known_values():
    low, high = wilson_interval(7, 10)
    assert math.isclose(low, 0.3968, abs_tol=1e-4) and math.isclose(high, 0.8922, abs_tol=1e-4)
    assert math.isclose(wilson_interval(0, 10)[0], 0.0, abs_tol=1e-12) and math.isclose(wilson_interval(10, 10)[1], 1.0)
    assert math.isclose(wilson_interval(0, 10)[1], 0.2775, abs_tol=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_of_hand_built_episodes():
    records = [
        episode([Outcome.OBSTACLE_REMOVED, Outcome.TARGET_RETRIEVED]),
        episode([Outcome.GRASP_MISSED] * 4),
        episode([Outcome.TARGET_RETRIEVED]),
        episode([], error="reset: boom"),
    ]
    s = summarise(records)
    assert s.episodes == 4 and s.completion == 0.5 and s.faults == 1
    assert s.mean_steps == (2 + 4 + 1 + 0) / 4 and s.mean_steps_success == 1.5
    assert s.outcomes == {"grasp_missed": 4, "obstacle_removed": 1, "target_retrieved": 2}
    assert math.isclose(s.mean_decision_ms, 30.0)
    table = summary_table([("heuristic+analytic", "2-6-partial", s)])
    assert "| heuristic+analytic | 2-6-partial | 4 | 50.0 |" in table and "| 1 | miss 4" in table


def test_empty_summary_is_nan_not_an_error():
    s = summarise([])
    assert s.episodes == 0 and math.isnan(s.completion) and math.isnan(s.mean_steps)


def test_conditions():
    assert [c.name for c in GRID] == ["2-6-partial", "2-6-full", "6-9-partial", "6-9-full", "9-12-partial", "9-12-full"]
    assert Condition.parse("9-12-full") == Condition((9, 12), "full")
    with pytest.raises(ValueError, match="named like"):
        Condition.parse("dense")


def test_mean_interval_is_the_student_t_interval():
    from unveiler.eval.metrics import mean_interval

    low, high = mean_interval([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, sd 1.29099, sem 0.645497, t(0.975, 3) = 3.182446
    assert low == pytest.approx(2.5 - 3.182446 * 0.645497, abs=1e-5) and high == pytest.approx(2.5 + 3.182446 * 0.645497, abs=1e-5)
    assert mean_interval([3.0, 3.0]) == (3.0, 3.0)
    assert all(math.isnan(v) for v in mean_interval([1.0]))


def test_the_vlm_fallback_rate_is_counted_over_the_steps_of_selectors_that_can_fall_back():
    """issue 17, deliverable 10: the share of steps on which the VLM's fallback decided."""
    summary = ObservationSummary(3, 0, (10.0, 10.0), (100, 100))

    def step(t, fallback):
        info = {} if fallback == "none-such" else {"fallback": fallback}
        selection = Selection(probs=[1.0, 0.0, 0.0], index=0, info=info)
        return StepRecord(t, summary, selection, None, ExecutionPlan(None), Outcome.GRASP_MISSED, Timings(0.01, 0.02))

    vlm = EpisodeRecord("v", None, 15, (step(0, None), step(1, {"reason": "timeout", "selector": "proximity"}), step(2, None), step(3, None)))
    s = summarise([vlm])
    assert (s.selector_fallback.k, s.selector_fallback.n) == (1, 4) and s.selector_fallback.value == 0.25
    assert summarise([episode([Outcome.TARGET_RETRIEVED])]).selector_fallback.n == 0  # a selector without a fallback
