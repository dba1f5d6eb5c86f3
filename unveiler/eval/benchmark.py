"""The benchmark report across object tiers: each tier's experiment beside the paper's Table II,
the orderings the paper claims tested pair by pair, and whether the benchmark separates methods.

It reads what ``unveiler experiment baselines/benchmark_<tier>.toml`` wrote (the episode stores
under each spec's ``out``) and runs nothing. Every "A beats B" in it comes from a paired test on
the same cases (:func:`unveiler.eval.paired.compare`: exact McNemar on completion, paired
bootstrap on steps); where a test does not reject, the report says there is no significant
difference.
"""

from __future__ import annotations

import os
from collections.abc import Hashable, Mapping, Sequence
from pathlib import Path

from unveiler.core.episode_store import EpisodeStore
from unveiler.core.records import EpisodeRecord, portable_path
from unveiler.eval.cases import case_statistics, failed_seeds, shipped_cases, tier_gripper
from unveiler.eval.conditions import GRID
from unveiler.eval.experiments import Experiment, load_experiment
from unveiler.eval.paired import ALPHA, case_identity, compare, format_p
from unveiler.eval.rollouts import store_path
from unveiler.eval.tables import density_label, markdown_table
from unveiler.sim.scenes import SceneSpec

PAPER_TABLE_II: dict[str, dict[str, tuple[float, float] | None]] = {
    "2-6-partial": {"GPT-4o": (86.0, 1.50), "CLIP-Ground.": (80.5, 1.67), "PPG": (40.6, 4.42), "Heur": (87.3, 2.35), "Unveiler": (96.1, 1.32)},
    "2-6-full": {"GPT-4o": (66.7, 2.50), "CLIP-Ground.": (60.3, 2.11), "PPG": (50.3, 4.27), "Heur": (67.5, 2.30), "Unveiler": (89.3, 1.87)},
    "6-9-partial": {"GPT-4o": (80.0, 1.81), "CLIP-Ground.": (67.2, 3.10), "PPG": (7.5, 6.00), "Heur": (67.5, 2.55), "Unveiler": (97.6, 1.43)},
    "6-9-full": {"GPT-4o": (60.0, 4.22), "CLIP-Ground.": (66.7, 4.20), "PPG": (4.4, 3.00), "Heur": (47.8, 3.43), "Unveiler": (90.0, 3.31)},
    "9-12-partial": {"GPT-4o": (66.7, 3.10), "CLIP-Ground.": (53.0, 4.38), "PPG": (4.4, 4.00), "Heur": (50.0, 3.40), "Unveiler": (92.6, 2.86)},
    "9-12-full": {"GPT-4o": (26.7, 3.00), "CLIP-Ground.": (20.0, 4.67), "PPG": None, "Heur": (20.0, 3.17), "Unveiler": (53.8, 3.71)},
}
"""The paper's Table II (completion %, mean steps; 30 episodes per cell, YCB/KIT objects, at
most 6 attempts): the columns this project has a counterpart for. PPG at 9-12 full is '-'."""

PAPER_COLUMNS = ("Heur", "PPG", "Unveiler")
UNVEILER = "SRE IL + PPO"
"""The grid's row that stands for the paper's full method (the SRE after IL and PPO)."""
ORDERINGS = ((UNVEILER, "Heur"), ("Heur", "PPG"), (UNVEILER, "PPG"))
"""The paper's orderings this grid can test (Unveiler > heuristic > PPG). VLM and CLIP are
not in it: no GPT-4o endpoint and no CLIP weights can be reached here, and the offline stand-ins
ground nothing (baselines/README.md)."""
SEPARATION_POINTS = 25.0
"""The benchmark separates methods when the heuristic completes at least this many points less
than the best method at 9-12 objects."""


def experiment_records(experiment: Experiment, cap: int | None = None) -> dict[str, dict[str, list[EpisodeRecord]]]:
    """method name -> condition name -> the method's records under the experiment's ``out``,
    seen at ``cap`` (default the spec's ``max_steps``): per case the last record stored (a rerun
    supersedes what it replaces in the append-only store), only those run at ``cap`` or more
    (cut to ``cap`` with :meth:`EpisodeRecord.at_cap`), the first ``episodes`` cases of each
    condition by case name, played with the experiment's gripper. An error record counts as a
    failed episode, as in every report."""
    cap = cap or experiment.max_steps
    gripper = experiment.gripper or tier_gripper(experiment.tier)
    found: dict[str, dict[str, list[EpisodeRecord]]] = {}
    for method in experiment.methods:
        store = EpisodeStore(store_path(experiment.out / "episodes", method.policy))
        last: dict[tuple[Hashable, ...], EpisodeRecord] = {}
        for record in store.read() if store.exists() else []:
            # A store may hold records of another gripper for the same cases (records before
            # there were several were played with the compact one).
            if record.max_steps >= cap and record.info.get("gripper", "compact") == gripper and record.info.get("masks", "true") == "true":
                last[case_identity(record)] = record
        by_condition: dict[str, list[EpisodeRecord]] = {}
        for key in sorted(last, key=lambda k: (str(k[0]), str(k[1]))):
            by_condition.setdefault(str(key[0]), []).append(last[key].at_cap(cap))
        found[method.name] = {c: rs[: experiment.episodes] for c, rs in by_condition.items()}
    return found


def _completion(records: Sequence[EpisodeRecord]) -> str:
    return f"{100 * sum(r.success for r in records) / len(records):.1f}" if records else "-"


def _steps(records: Sequence[EpisodeRecord]) -> str:
    return f"{sum(r.n_steps for r in records) / len(records):.2f}" if records else "-"


def grid_table(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]]) -> str:
    """Completion % / mean steps of every method per condition (``records`` as
    :func:`experiment_records` gives them, at one cap), with the paper's Table II columns
    beside them and each cell's episode count."""
    methods = list(records)
    header = ["objects", "occlusion", *(f"{m} % / steps" for m in methods), *(f"paper {c} % / steps" for c in PAPER_COLUMNS), "episodes"]
    rows = []
    for condition in (c for c in GRID if any(records[m].get(c.name) for m in methods)):  # conditions not run are left out
        cells, counts = [], set()
        for method in methods:
            group = records[method].get(condition.name, [])
            counts.add(len(group))
            cells.append(f"{_completion(group)} / {_steps(group)}")
        paper = PAPER_TABLE_II[condition.name]
        paper_cells = ["-" if paper[c] is None else f"{paper[c][0]:.1f} / {paper[c][1]:.2f}" for c in PAPER_COLUMNS]  # type: ignore[index]
        rows.append([density_label(condition.n_objects), condition.occlusion, *cells, *paper_cells, "/".join(str(n) for n in sorted(counts))])
    return markdown_table(header, rows)


def ordering_lines(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]], alpha: float = ALPHA) -> list[str]:
    """One line per (ordering, condition): what the paired test says about "A > B"."""
    lines = []
    for better, worse in ORDERINGS:
        if better not in records or worse not in records:
            continue
        held = 0
        tested = 0
        parts = []
        for condition in GRID:
            a, b = records[better].get(condition.name, []), records[worse].get(condition.name, [])
            if not a or not b:
                continue
            result = compare(a, b, better, worse)
            tested += 1
            if result.mcnemar_p < alpha and result.completion_diff > 0:
                held += 1
                word = "holds"
            elif result.mcnemar_p < alpha:
                word = "reversed"
            else:
                word = "not significant"
            parts.append(
                f"{condition.name}: {word} ({100 * result.completion_a:.1f} vs {100 * result.completion_b:.1f} %, "
                f"b={result.discordant_a}, c={result.discordant_b}, p {format_p(result.mcnemar_p)}, n={result.n})"
            )
        lines.append(f"- **{better} > {worse}** holds in {held} of {tested} conditions: " + "; ".join(parts) + ".")
    return lines


def separation_lines(records: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]], alpha: float = ALPHA) -> list[str]:
    """At 9-12 objects: the best method, how far the heuristic falls below it, and the test."""
    lines = []
    for condition in (c for c in GRID if c.n_objects == (9, 12)):
        groups = {m: list(rs.get(condition.name, [])) for m, rs in records.items()}
        groups = {m: g for m, g in groups.items() if g}
        if "Heur" not in groups or len(groups) < 2:
            continue
        best = max(groups, key=lambda m: (sum(r.success for r in groups[m]) / len(groups[m]), -sum(r.n_steps for r in groups[m])))
        result = compare(groups[best], groups["Heur"], best, "Heur")
        gap = 100 * (result.completion_a - result.completion_b)
        verdict = "separates" if gap >= SEPARATION_POINTS else "does not separate by 25 points"
        lines.append(
            f"- {condition.name}: best {best} {100 * result.completion_a:.1f} %, Heur {100 * result.completion_b:.1f} %: "
            f"{gap:.1f} points ({verdict}; McNemar p {format_p(result.mcnemar_p)}, {'significant' if result.mcnemar_p < alpha else 'not significant'} at {alpha:g})."
        )
    return lines


def scene_table(cases: str | os.PathLike[str], episodes: int) -> str:
    """Per condition of a case folder: the share of seeds that generated a scene (the failed
    seeds are in each condition's failed-seeds file), the acceptance rate (scenes / attempts,
    a failed seed counting all its attempts),
    the mean object count and the target's mean visible fraction, over the first ``episodes``
    case files."""
    rows = []
    for condition in GRID:
        folder = Path(cases) / condition.name
        if not folder.is_dir():
            continue
        stats = case_statistics(folder, episodes)
        failed = len(failed_seeds(folder))
        tried = stats["cases"] + failed
        if stats["acceptance_rate"]:  # a seed that gave up spent all its attempts (SceneSpec.max_attempts)
            attempts = stats["cases"] / stats["acceptance_rate"] + failed * SceneSpec().max_attempts
            stats["acceptance_rate"] = stats["cases"] / attempts
        rows.append(
            [
                condition.name,
                str(stats["cases"]),
                f"{stats['cases']} / {tried} ({100 * stats['cases'] / tried:.1f} %)" if tried else "-",
                "-" if stats["acceptance_rate"] is None else f"{stats['acceptance_rate']:.2f}",
                "-" if stats["mean_objects"] is None else f"{stats['mean_objects']:.1f}",
                "-" if stats["mean_visible_fraction"] is None else f"{stats['mean_visible_fraction']:.2f}",
            ]
        )
    header = ["condition", "cases", "seeds that generated", "acceptance (scenes / attempts)", "mean objects", "mean visible fraction"]
    return markdown_table(header, rows)


def benchmark_report(spec_paths: Sequence[str | os.PathLike[str]], command: str, cap: int | None = None) -> str:
    """The markdown report over the tiers' experiment specs (each already run)."""
    sections = [
        "# The benchmark at the paper's protocol, per object tier",
        "",
        f"Made by `{command}` from the episode stores the specs' runs wrote. Every comparison pairs two methods on the same",
        "cases: exact McNemar on completion, paired bootstrap on steps (`unveiler.eval.paired`); 'holds' means the",
        f"first method completes more and the test rejects equality at {ALPHA:g}.",
    ]
    for path in spec_paths:
        experiment = load_experiment(path)
        at = cap or experiment.max_steps
        records = experiment_records(experiment, at)
        sections += [
            "",
            f"## {experiment.tier} tier (`{portable_path(path)}`, at most {at} attempts)",
            "",
            grid_table(records),
            "",
            "Paper columns: the paper's Table II (YCB/KIT objects, 30 episodes per cell); not the same objects or simulator.",
        ]
        for extra in experiment.extra_caps if cap is None else ():
            sections += ["", f"At most {extra} attempts, the same episodes (run at the largest cap):", "", grid_table(experiment_records(experiment, extra))]
        sections += [
            "",
            "### The cases",
            "",
            scene_table(shipped_cases(experiment.tier), experiment.episodes),
            "",
            "### The paper's orderings, tested",
            "",
            f"Exact McNemar tests on the paired cases, one per ordering and condition, at {ALPHA:g} each and not corrected for",
            f"multiple comparisons ({len(ORDERINGS) * len(records[next(iter(records))])} tests here): read a single 'holds' near the threshold with that in mind.",
            "",
            *ordering_lines(records),
            "",
            "### Does the benchmark separate methods? (9-12 objects)",
            "",
            "The best method is chosen after seeing the results (highest completion), then tested against Heur.",
            "",
            *separation_lines(records),
        ]
    return "\n".join(sections) + "\n"
