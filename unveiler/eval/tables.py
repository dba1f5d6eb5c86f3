"""The markdown table of episode summaries that `unveiler demo` prints, and the outcome abbreviations."""

from __future__ import annotations

import math
from typing import Sequence

from unveiler.eval.metrics import Summary

OUTCOME_SHORT = {
    "target_retrieved": "ret", "obstacle_removed": "obs", "wrong_object_removed": "wrong", "grasp_missed": "miss",
    "multi_object_grasp": "multi", "slipped": "slip", "collision": "coll", "target_lost": "lost",
    "no_valid_action": "noact", "sim_fault": "fault",
}


def _fmt(value: float, digits: int = 1) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def markdown_table(rows: Sequence[tuple[str, str, Summary]]) -> str:
    """One row per (policy, condition) with completion, its 95% CI, steps and outcome counts."""
    lines = [
        "| policy | condition | episodes | completion % | 95% CI | steps (all) | steps (success) | decision ms | faults | outcomes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for policy, condition, s in rows:
        outcomes = ", ".join(f"{OUTCOME_SHORT.get(k, k)} {v}" for k, v in s.outcomes.items())
        lines.append(
            f"| {policy} | {condition} | {s.episodes} | {_fmt(100 * s.completion)} | {_fmt(100 * s.completion_ci[0])}-{_fmt(100 * s.completion_ci[1])} "
            f"| {_fmt(s.mean_steps, 2)} | {_fmt(s.mean_steps_success, 2)} | {_fmt(s.mean_decision_ms)} | {s.faults} | {outcomes} |"
        )
    legend = ", ".join(f"{v} = {k}" for k, v in OUTCOME_SHORT.items())
    return "\n".join(lines) + f"\n\nFaults: episodes ended by an error (in the records). Outcome counts are over steps: {legend}.\n"
