"""Markdown tables: the one number formatter, the one table helper, and the outcome abbreviations.

Every markdown table under :mod:`unveiler.eval` (the evaluation report, the experiment tables,
the segmentation and selection reports, the demo's summary) is built with :func:`markdown_table`
and its numbers with :func:`fmt` and its wrappers, so a figure reads the same in every report:
a missing value (None or NaN) is ``-``, a value that rounds to zero is ``0.0`` (never ``-0.0``),
and percentages are fractions scaled by 100.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

from unveiler.eval.metrics import Summary

OUTCOME_SHORT = {
    "target_retrieved": "ret",
    "obstacle_removed": "obs",
    "wrong_object_removed": "wrong",
    "grasp_missed": "miss",
    "multi_object_grasp": "multi",
    "slipped": "slip",
    "collision": "coll",
    "target_lost": "lost",
    "no_valid_action": "noact",
    "sim_fault": "fault",
}
"""Outcome value -> the abbreviation the tables' outcome counts use."""

ALIGNMENTS = {"left": ":---", "right": "---:", "center": ":---:", "": "---"}
"""Column alignment -> the markdown separator cell (``""``: the renderer's default)."""


def fmt(value: float | None, digits: int = 1, scale: float = 1.0) -> str:
    """``scale * value`` rounded to ``digits`` decimals; ``-`` for None or NaN, and no ``-0.0``."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    rounded = round(scale * value, digits)
    return f"{rounded if rounded != 0 else 0.0:.{digits}f}"


def pct(fraction: float | None, digits: int = 1) -> str:
    """A fraction in [0, 1] as a percentage number (no % sign): ``pct(0.5)`` is ``50.0``."""
    return fmt(fraction, digits, 100.0)


def interval(bounds: Sequence[float], digits: int = 1, scale: float = 1.0, sep: str = "-") -> str:
    """A (low, high) pair as ``low-high`` (``sep`` between; use ``" to "`` where values can be negative)."""
    low, high = bounds
    return f"{fmt(low, digits, scale)}{sep}{fmt(high, digits, scale)}"


def pct_interval(bounds: Sequence[float], digits: int = 1, sep: str = "-") -> str:
    """A (low, high) pair of fractions as percentages: ``pct_interval((0.1, 0.25))`` is ``10.0-25.0``."""
    return interval(bounds, digits, 100.0, sep)


def count(value: int | None) -> str:
    """An integer count with thousands separators (``1,234``); ``-`` for None."""
    return "-" if value is None else f"{value:,}"


def density_label(n_objects: Sequence[int]) -> str:
    """An object-count range (lo, hi) as the tables write it: ``6-9``."""
    lo, hi = n_objects
    return f"{lo}-{hi}"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]], align: Sequence[str] | None = None) -> str:
    """A markdown table: the header row, the separator row and one line per row, newline-terminated.

    Args:
        header: the column titles.
        rows: the cells of each row (``str()`` of each; format numbers with :func:`fmt` first).
        align: per column ``"left"``, ``"right"``, ``"center"`` or ``""`` (the default: plain ``---``).

    Raises:
        ValueError: a row or ``align`` whose length is not the header's, or an unknown alignment.
    """
    align = [""] * len(header) if align is None else list(align)
    if len(align) != len(header):
        raise ValueError(f"markdown_table: {len(align)} alignments for {len(header)} columns")
    unknown = sorted(set(align) - set(ALIGNMENTS))
    if unknown:
        raise ValueError(f"markdown_table: unknown alignment(s) {unknown}; known: {sorted(ALIGNMENTS)}")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(ALIGNMENTS[a] for a in align) + "|"]
    for i, row in enumerate(rows):
        cells = [str(c) for c in row]
        if len(cells) != len(header):
            raise ValueError(f"markdown_table: row {i} has {len(cells)} cells for {len(header)} columns: {cells}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def outcome_counts(outcomes: Mapping[str, int]) -> str:
    """Step outcome counts in the tables' short form: ``miss 3, ret 30``."""
    return ", ".join(f"{OUTCOME_SHORT.get(k, k)} {v}" for k, v in outcomes.items())


def outcome_legend() -> str:
    """The abbreviations of :func:`outcome_counts`: ``ret = target_retrieved, ...``."""
    return ", ".join(f"{v} = {k}" for k, v in OUTCOME_SHORT.items())


def summary_table(rows: Sequence[tuple[str, str, Summary]]) -> str:
    """One row per (policy, condition) with completion, its 95% CI, steps and outcome counts
    (what ``unveiler demo`` prints), followed by the legend of faults and outcomes."""
    header = ["policy", "condition", "episodes", "completion %", "95% CI", "steps (all)", "steps (success)", "decision ms", "faults", "outcomes"]
    body = [
        [
            policy,
            condition,
            s.episodes,
            pct(s.completion),
            pct_interval(s.completion_ci),
            fmt(s.mean_steps, 2),
            fmt(s.mean_steps_success, 2),
            fmt(s.mean_decision_ms),
            s.faults,
            outcome_counts(s.outcomes),
        ]
        for policy, condition, s in rows
    ]
    return markdown_table(header, body) + f"\nFaults: episodes ended by an error (in the records). Outcome counts are over steps: {outcome_legend()}.\n"
