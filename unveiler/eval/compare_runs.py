"""Two evaluation folders side by side: the same policies on the same cases under two settings
(e.g. the simulator's masks against a segmenter's, ``unveiler eval --masks``), compared with
paired tests.

It reads the episode stores that ``unveiler eval`` or ``unveiler experiment`` wrote
(``<folder>/episodes/*.jsonl.gz``) and runs nothing. For each policy label and condition found
in both folders, the records are paired by case (:func:`unveiler.eval.paired.compare`: the exact
McNemar test on completion, the paired bootstrap on steps), at one step cap. Per case the last
record stored counts (a rerun supersedes what it replaces); a store may hold records of several
settings (grippers, mask sources), and each folder is read under the setting it is named with.
"""

from __future__ import annotations

import os
from collections.abc import Hashable, Sequence
from pathlib import Path

from unveiler.core.episode_store import EpisodeStore
from unveiler.core.records import EpisodeRecord
from unveiler.eval.paired import ALPHA, case_identity, compare, format_p
from unveiler.eval.rollouts import STORE_SUFFIX
from unveiler.eval.tables import markdown_table, pct


def folder_records(folder: str | os.PathLike[str], cap: int, masks: str = "true", gripper: str = "compact") -> dict[tuple[str, str], list[EpisodeRecord]]:
    """(policy label, condition) -> the records in ``folder``'s stores played with ``masks`` and
    ``gripper`` at ``cap`` steps or more, cut to ``cap``, in case order."""
    stores = sorted((Path(folder) / "episodes").glob(f"*{STORE_SUFFIX}"))
    if not stores:
        raise FileNotFoundError(f"{folder}: no episode stores (episodes/*{STORE_SUFFIX}); is it the --out of an unveiler eval?")
    last: dict[tuple[str, Hashable], EpisodeRecord] = {}
    for path in stores:
        for record in EpisodeStore(path).read():
            info = record.info
            if record.max_steps >= cap and info.get("masks", "true") == masks and info.get("gripper", "compact") == gripper:
                last[(str(info.get("policy")), case_identity(record))] = record
    found: dict[tuple[str, str], list[EpisodeRecord]] = {}
    for (label, _), record in sorted(last.items(), key=lambda item: (item[0][0], str(item[0][1]))):
        found.setdefault((label, str(record.info.get("condition"))), []).append(record.at_cap(cap))
    return found


def compare_runs(
    a: str | os.PathLike[str],
    b: str | os.PathLike[str],
    cap: int,
    masks: Sequence[str] = ("true", "true"),
    names: Sequence[str] = ("A", "B"),
    gripper: str = "compact",
    alpha: float = ALPHA,
) -> tuple[str, list[dict[str, object]]]:
    """The markdown table of every (policy, condition) both folders hold, and its rows as data:
    the discordant cases, completion in each, the paired difference and McNemar's p, mean
    steps in each."""
    left, right = folder_records(a, cap, masks[0], gripper), folder_records(b, cap, masks[1], gripper)
    shared = sorted(set(left) & set(right))
    if not shared:
        raise ValueError(f"{a} and {b} share no policy and condition at cap {cap} (with masks {masks[0]!r} and {masks[1]!r})")
    rows, data = [], []
    for label, condition in shared:
        result = compare(left[(label, condition)], right[(label, condition)], names[0], names[1])
        verdict = (
            "no significant difference" if not result.mcnemar_p < alpha else (f"{names[0]} better" if result.completion_diff > 0 else f"{names[1]} better")
        )
        rows.append(
            [
                label,
                condition,
                result.n,
                f"{result.discordant_a} / {result.discordant_b}",
                f"{pct(result.completion_a)} %",
                f"{pct(result.completion_b)} %",
                f"{100 * result.completion_diff:+.1f}",
                format_p(result.mcnemar_p),
                verdict,
                f"{result.steps_a:.2f} / {result.steps_b:.2f}",
            ]
        )
        data.append(
            {
                "policy": label,
                "condition": condition,
                "pairs": result.n,
                "only_a": result.discordant_a,
                "only_b": result.discordant_b,
                "completion_a": result.completion_a,
                "completion_b": result.completion_b,
                "completion_diff": result.completion_diff,
                "mcnemar_p": result.mcnemar_p,
                "steps_a": result.steps_a,
                "steps_b": result.steps_b,
            }
        )
    header = [
        "policy",
        "condition",
        "paired cases",
        f"completed only by {names[0]} / only by {names[1]}",
        f"completion {names[0]}",
        f"completion {names[1]}",
        "difference (points)",
        "McNemar p",
        "verdict",
        "steps",
    ]
    return markdown_table(header, rows), data
