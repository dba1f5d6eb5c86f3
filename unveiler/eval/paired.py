"""Paired statistics: two methods compared on the same cases.

Every method of an evaluation plays the same case files, so two methods are compared case by
case, not through two unpaired intervals (whose overlap says little at 30 episodes):

- completion by an exact McNemar test: of the discordant cases (one method retrieved the target,
  the other did not), ``b`` favour A and ``c`` favour B; under "no difference" each discordant
  case is a fair coin, so the two-sided p-value is the exact binomial test of ``b`` in ``b + c``
  (:func:`scipy.stats.binomtest`); no discordant case gives p = 1;
- steps by a paired bootstrap of the mean per-case difference (A - B): cases are resampled with
  replacement, a 95 % percentile interval is read off the resampled means, and the two-sided
  p-value is the one that interval inverts (twice the smaller share of resampled means on either
  side of 0, with the +1 correction, capped at 1), so "p < 0.05" and "the 95 % interval excludes
  0" agree.

Records are paired by the case they played (:func:`case_identity`); cases only one method ran
are left out and counted. :func:`comparisons_in_condition` compares every method of one
condition with its best method (highest completion) and with a declared reference, and
:func:`verdict` phrases a comparison the only way the tests allow: "A beats B" only when the
test says so.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.stats import binomtest

from unveiler.core.records import EpisodeRecord
from unveiler.eval.tables import fmt, markdown_table, pct

DEFAULT_RESAMPLES = 10_000
"""Bootstrap resamples of a paired steps comparison."""
ALPHA = 0.05
"""The significance level of the reports' marks and verdicts."""
MARK = "†"
"""The mark a report puts on a cell that differs significantly from its row's best method."""
_BLOCK = 1_000_000  # resampled values drawn at once (memory bound: 8 MB of indices)


def case_identity(record: EpisodeRecord) -> tuple[Hashable, ...]:
    """The case a record played: its condition and case file name (``info["condition"]``,
    ``info["case"]``; for a record without a case name, the part of its episode id after the
    policy label, ``<label>/<case stem>``), and the case file's sha256 when the record keeps it
    (so two case files of the same name but different content never pair)."""
    info = record.info
    case = info.get("case")
    if case is None:
        case = record.episode_id.rsplit("/", 1)[-1]
    return (info.get("condition"), str(case).removesuffix(".json"), info.get("case_sha256"))


def _by_case(records: Sequence[EpisodeRecord], which: str) -> dict[tuple[Hashable, ...], EpisodeRecord]:
    out: dict[tuple[Hashable, ...], EpisodeRecord] = {}
    for record in records:
        key = case_identity(record)
        if key in out:
            raise ValueError(f"paired comparison: method {which} has two records of the same case {key[:2]} ({out[key].episode_id!r}, {record.episode_id!r})")
        out[key] = record
    return out


def pair_records(a: Sequence[EpisodeRecord], b: Sequence[EpisodeRecord]) -> tuple[list[tuple[EpisodeRecord, EpisodeRecord]], int, int]:
    """The records of the cases both ``a`` and ``b`` ran, as (A, B) pairs in ``a``'s order, and
    how many cases only A and only B ran. Raises ValueError when one side holds two records
    of one case."""
    by_a, by_b = _by_case(a, "A"), _by_case(b, "B")
    pairs = [(record, by_b[key]) for key, record in by_a.items() if key in by_b]
    return pairs, len(by_a) - len(pairs), len(by_b) - len(pairs)


class McNemar(NamedTuple):
    """The exact McNemar test: ``b`` cases A completed and B did not, ``c`` the reverse, and
    the two-sided p-value (1.0 when ``b + c`` is 0)."""

    b: int
    c: int
    p: float


def mcnemar_exact(a_success: Sequence[bool] | np.ndarray, b_success: Sequence[bool] | np.ndarray) -> McNemar:
    """The exact two-sided McNemar test on paired outcomes (two boolean sequences, one entry
    per case, in the same order): the binomial test of ``b`` successes in ``b + c`` trials at
    probability 1/2 (:func:`scipy.stats.binomtest`)."""
    x, y = np.asarray(a_success, dtype=bool), np.asarray(b_success, dtype=bool)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"mcnemar_exact: two 1-D sequences of the same length, got shapes {x.shape} and {y.shape}")
    b, c = int(np.sum(x & ~y)), int(np.sum(~x & y))
    p = 1.0 if b + c == 0 else float(binomtest(b, b + c, 0.5, alternative="two-sided").pvalue)
    return McNemar(b, c, min(1.0, p))


class PairedBootstrap(NamedTuple):
    """The paired bootstrap of a mean difference: the observed mean, its percentile interval
    and the two-sided p-value (NaN throughout without pairs)."""

    mean: float
    ci: tuple[float, float]
    p: float
    resamples: int


def paired_bootstrap(
    differences: Sequence[float] | np.ndarray, resamples: int = DEFAULT_RESAMPLES, rng: np.random.Generator | int | None = 0, confidence: float = 0.95
) -> PairedBootstrap:
    """Bootstrap of the mean of per-case differences (1-D, e.g. steps of A - steps of B).

    Written here rather than with :func:`scipy.stats.bootstrap` (``paired=True`` gives the same
    interval) because the reports need the p-value that the percentile interval inverts, which
    scipy does not return; the resampling is vectorised (blocks of at most a million draws).

    Args:
        differences: one value per paired case.
        resamples: bootstrap resamples (>= 1).
        rng: a Generator, or a seed for :func:`numpy.random.default_rng` (the default 0: the
            same figures on every call).
        confidence: the interval's coverage.

    Returns:
        the mean, the percentile interval, the two-sided p-value of "mean 0":
        ``min(1, 2 * min(1 + #{m* <= 0}, 1 + #{m* >= 0}) / (resamples + 1))`` over the
        resampled means ``m*`` (so p < 1 - confidence exactly when the interval leaves out 0,
        up to the +1), and the number of resamples.
    """
    d = np.asarray(differences, dtype=float)
    if d.ndim != 1:
        raise ValueError(f"paired_bootstrap: differences must be 1-D, got shape {d.shape}")
    if resamples < 1 or not 0 < confidence < 1:
        raise ValueError(f"paired_bootstrap: resamples >= 1 and 0 < confidence < 1, got {resamples} and {confidence}")
    if d.size == 0:
        return PairedBootstrap(float("nan"), (float("nan"), float("nan")), float("nan"), resamples)
    generator = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    n = d.size
    rows = max(1, _BLOCK // n)
    means = np.empty(resamples)
    for start in range(0, resamples, rows):
        stop = min(resamples, start + rows)
        means[start:stop] = d[generator.integers(0, n, size=(stop - start, n))].mean(axis=1)
    tail = (1 - confidence) / 2
    low, high = np.quantile(means, [tail, 1 - tail])
    below, above = int(np.sum(means <= 0)), int(np.sum(means >= 0))
    p = min(1.0, 2 * (1 + min(below, above)) / (resamples + 1))
    return PairedBootstrap(float(d.mean()), (float(low), float(high)), p, resamples)


class Significance(NamedTuple):
    """Whether a comparison's completion and steps differences are significant."""

    completion: bool
    steps: bool


@dataclass(frozen=True)
class PairedComparison:
    """Method A against method B on the cases both ran.

    Attributes:
        a, b: the two methods' names (labels).
        n: paired cases.
        only_a, only_b: cases only A, only B ran (left out).
        discordant_a: McNemar's b: cases A completed and B did not.
        discordant_b: McNemar's c: cases B completed and A did not.
        mcnemar_p: the exact two-sided McNemar p-value (NaN without pairs).
        completion_a, completion_b: completion (fractions) over the paired cases.
        completion_diff: completion of A - completion of B (fraction) = (b - c) / n.
        steps_a, steps_b: mean steps per episode over the paired cases.
        steps_diff: mean of A's steps - B's steps, per case.
        steps_ci: its 95 % paired-bootstrap percentile interval.
        steps_p: the bootstrap's two-sided p-value.
        resamples: bootstrap resamples.
    """

    a: str
    b: str
    n: int
    only_a: int
    only_b: int
    discordant_a: int
    discordant_b: int
    mcnemar_p: float
    completion_a: float
    completion_b: float
    completion_diff: float
    steps_a: float
    steps_b: float
    steps_diff: float
    steps_ci: tuple[float, float]
    steps_p: float
    resamples: int

    def significant(self, alpha: float = ALPHA) -> Significance:
        """Whether the completion (McNemar) and steps (bootstrap) differences are significant
        at level ``alpha`` (False without pairs)."""
        return Significance(bool(self.mcnemar_p < alpha), bool(self.steps_p < alpha))


def compare(
    a: Sequence[EpisodeRecord],
    b: Sequence[EpisodeRecord],
    name_a: str = "A",
    name_b: str = "B",
    resamples: int = DEFAULT_RESAMPLES,
    rng: np.random.Generator | int | None = 0,
) -> PairedComparison:
    """Method A's records against method B's, paired by case (:func:`pair_records`): the exact
    McNemar test on completion and the paired bootstrap on steps per episode
    (:func:`paired_bootstrap`, ``rng`` as there)."""
    pairs, only_a, only_b = pair_records(a, b)
    success_a = np.array([x.success for x, _ in pairs], dtype=bool)
    success_b = np.array([y.success for _, y in pairs], dtype=bool)
    steps_a = np.array([x.n_steps for x, _ in pairs], dtype=float)
    steps_b = np.array([y.n_steps for _, y in pairs], dtype=float)
    n = len(pairs)
    test = mcnemar_exact(success_a, success_b)
    boot = paired_bootstrap(steps_a - steps_b, resamples, rng)
    nan = float("nan")
    return PairedComparison(
        a=name_a,
        b=name_b,
        n=n,
        only_a=only_a,
        only_b=only_b,
        discordant_a=test.b,
        discordant_b=test.c,
        mcnemar_p=test.p if n else nan,
        completion_a=float(success_a.mean()) if n else nan,
        completion_b=float(success_b.mean()) if n else nan,
        completion_diff=(test.b - test.c) / n if n else nan,
        steps_a=float(steps_a.mean()) if n else nan,
        steps_b=float(steps_b.mean()) if n else nan,
        steps_diff=boot.mean,
        steps_ci=boot.ci,
        steps_p=boot.p,
        resamples=resamples,
    )


def format_p(p: float) -> str:
    """A p-value as the reports write it: three decimals, ``< 0.001`` below that, ``-`` for NaN."""
    if math.isnan(p):
        return "-"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def verdict(comparison: PairedComparison, alpha: float = ALPHA) -> str:
    """The comparison in words, claiming a difference only where its test finds one at
    ``alpha``: "A beats B on completion (McNemar p = 0.012)" or "no significant difference in
    completion (McNemar p = 0.51)", then the same for steps ("A needs fewer steps than B ...")."""
    c = comparison
    if c.n == 0:
        return f"{c.a} and {c.b} share no case: no comparison"
    significant = c.significant(alpha)
    p = format_p(c.mcnemar_p)
    p_text = f"p {p}" if p.startswith("<") else f"p = {p}"
    if significant.completion:
        winner, loser = (c.a, c.b) if c.discordant_a > c.discordant_b else (c.b, c.a)
        completion = f"{winner} beats {loser} on completion (McNemar {p_text}, {c.n} paired cases)"
    else:
        completion = f"no significant difference in completion between {c.a} and {c.b} (McNemar {p_text}, {c.n} paired cases)"
    sp = format_p(c.steps_p)
    sp_text = f"p {sp}" if sp.startswith("<") else f"p = {sp}"
    if significant.steps:
        # the difference read as "fewer steps", so that the number and its interval are positive
        (fewer, more), sign = ((c.a, c.b), -1.0) if c.steps_diff < 0 else ((c.b, c.a), 1.0)
        low, high = sorted((sign * c.steps_ci[0], sign * c.steps_ci[1]))
        steps = (
            f"{fewer} needs {fmt(sign * c.steps_diff, 2)} fewer steps per episode than {more} (95 % CI {fmt(low, 2)} to {fmt(high, 2)}, bootstrap {sp_text})"
        )
    else:
        interval = f"{c.a} - {c.b} = {fmt(c.steps_diff, 2)} steps per episode, 95 % CI {fmt(c.steps_ci[0], 2)} to {fmt(c.steps_ci[1], 2)}"
        steps = f"no significant difference in steps ({interval}, bootstrap {sp_text})"
    return f"{completion}; {steps}"


def best_method(records: Mapping[str, Sequence[EpisodeRecord]]) -> str:
    """The best of several methods' records on one condition: the highest completion, then
    the fewest mean steps, then the first listed. Raises ValueError for no methods."""
    if not records:
        raise ValueError("best_method: no methods")

    def rank(item: tuple[int, tuple[str, Sequence[EpisodeRecord]]]) -> tuple[float, float, int]:
        i, (_, group) = item
        if not group:
            return (math.inf, math.inf, i)
        return (-sum(r.success for r in group) / len(group), sum(r.n_steps for r in group) / len(group), i)

    return min(enumerate(records.items()), key=rank)[1][0]


@dataclass(frozen=True)
class ConditionComparisons:
    """The paired comparisons of one condition.

    Attributes:
        best: the condition's best method (:func:`best_method`).
        against_best: every other method -> it against ``best``.
        reference: the declared reference method, when there is one and it ran.
        against_reference: every other method -> it against ``reference``.
    """

    best: str
    against_best: dict[str, PairedComparison]
    reference: str | None = None
    against_reference: dict[str, PairedComparison] | None = None

    def marks(self, alpha: float = ALPHA) -> dict[str, Significance]:
        """Method -> whether it differs significantly from the best method (the best: no)."""
        marks = {self.best: Significance(False, False)}
        marks.update({name: c.significant(alpha) for name, c in self.against_best.items()})
        return marks


def comparisons_in_condition(
    records: Mapping[str, Sequence[EpisodeRecord]], reference: str | None = None, resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> ConditionComparisons:
    """Every method of one condition (name -> its records there, in report order) against the
    best one and against ``reference`` (a name of ``records``; None, or a name that did not
    run: no reference comparisons). Each comparison's bootstrap is seeded with ``seed``, so the
    same records give the same figures in every report."""
    best = best_method(records)
    against_best = {name: compare(group, records[best], name, best, resamples, seed) for name, group in records.items() if name != best}
    if reference is None or reference not in records:
        return ConditionComparisons(best, against_best)
    against_reference = {name: compare(group, records[reference], name, reference, resamples, seed) for name, group in records.items() if name != reference}
    return ConditionComparisons(best, against_best, reference, against_reference)


def significance_legend(alpha: float = ALPHA, resamples: int = DEFAULT_RESAMPLES) -> str:
    """The sentence under a table whose cells carry :data:`MARK`."""
    return (
        f"{MARK}: differs from the best method of its row at the {100 * alpha:g} % level, the best method being the one with the "
        "highest completion at that step cap (fewer mean steps, then the first listed, breaking ties); a completion cell by an exact "
        f"two-sided McNemar test on the cases both methods ran, a steps cell by a paired bootstrap of the mean per-case difference in "
        f"steps ({resamples:,} resamples). No mark: no significant difference from the best method (or the best method itself). "
        "Unpaired intervals (the metrics table of `report.md`) are not the basis of any comparison."
    )


def marked(text: str, mark: bool) -> str:
    """``text`` with :data:`MARK` appended when ``mark``."""
    return f"{text}{MARK}" if mark else text


def comparison_rows(comparisons: Mapping[str, PairedComparison], alpha: float = ALPHA) -> list[list[str]]:
    """Table rows of comparisons: method, against, paired cases, b, c, McNemar p, completion
    difference (points), mean steps difference with its 95 % interval, bootstrap p, verdict."""
    rows = []
    for c in comparisons.values():
        rows.append(
            [
                c.a,
                c.b,
                str(c.n),
                str(c.discordant_a),
                str(c.discordant_b),
                format_p(c.mcnemar_p),
                pct(c.completion_diff),
                f"{fmt(c.steps_diff, 2)} ({fmt(c.steps_ci[0], 2)} to {fmt(c.steps_ci[1], 2)})",
                format_p(c.steps_p),
                verdict(c, alpha),
            ]
        )
    return rows


COMPARISON_HEADER = (
    "method (A)",
    "against (B)",
    "paired cases",
    "b (A only)",
    "c (B only)",
    "McNemar p",
    "completion A - B (points)",
    "steps A - B (95% CI)",
    "bootstrap p",
    "verdict",
)


def paired_section(by_condition: Mapping[str, ConditionComparisons], cap: int, alpha: float = ALPHA, resamples: int = DEFAULT_RESAMPLES) -> str:
    """The paired-comparison section of a report: per condition, every method against the
    condition's best method, then against the reference (when declared), as markdown."""
    parts = [
        f"Every method against the best method of each condition (highest completion at step cap {cap}) and, where the spec "
        "declares one, against the reference method, on the cases both ran. b: cases A completed and B did not; c: the "
        f"reverse; McNemar p: the exact two-sided test on the b + c discordant cases; steps: the mean per-case difference "
        f"with its 95 % paired-bootstrap percentile interval ({resamples:,} resamples, seeded) and p-value. A verdict says "
        f"one method beats another only where its test gives p < {alpha:g}.\n"
    ]
    for condition, comparisons in by_condition.items():
        parts.append(f"### {condition}: best {comparisons.best}\n")
        rows = comparison_rows(comparisons.against_best, alpha)
        if comparisons.reference is not None and comparisons.reference != comparisons.best and comparisons.against_reference:
            # the best method against the reference is the row above read the other way round
            rows += comparison_rows({k: v for k, v in comparisons.against_reference.items() if k != comparisons.best}, alpha)
        parts.append(markdown_table(COMPARISON_HEADER, rows) if rows else "Only one method ran.\n")
    return "\n".join(parts)
