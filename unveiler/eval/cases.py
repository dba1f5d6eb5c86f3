"""Generating case files: one folder per grid condition. The shipped evaluation cases take
their seeds from the evaluation split (disjoint from training seeds by construction); tuning
cases (``split="val"``, seen objects) come from the validation split, so that a setting chosen
on them has not looked at the evaluation scenes."""

from __future__ import annotations

import concurrent.futures as futures
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from unveiler.core.seeding import as_split, split_seed
from unveiler.eval.conditions import GRID, Condition

CASE_SPLITS = ("eval", "val")


def shipped_cases() -> Path:
    """The folder of evaluation case files that ships with the package (``unveiler/assets/cases``,
    one subfolder per grid condition)."""
    from importlib import resources

    return Path(str(resources.files("unveiler.assets") / "cases"))


def describe_cases(folder: str | os.PathLike[str]) -> str:
    """How a report names the cases it ran on: the shipped ones by name, others by their folder."""
    return "the shipped unseen-object cases (unveiler/assets/cases)" if Path(folder) == shipped_cases() else f"the cases in {folder}"


def condition_case_files(folder: str | os.PathLike[str], conditions: Sequence[Condition], per_condition: int) -> list[Path]:
    """The first ``per_condition`` case files (by file name) of each condition's subfolder of
    ``folder``, condition after condition; a condition without case files is a FileNotFoundError."""
    files: list[Path] = []
    for condition in conditions:
        found = sorted((Path(folder) / condition.name).glob("*.json"))[:per_condition]
        if not found:
            raise FileNotFoundError(f"no case files in {Path(folder) / condition.name}")
        files += found
    return files


def _generate(condition: Condition, seed: int, path: Path, object_set: str) -> tuple[Path, int]:
    from unveiler.sim.scenes import SceneSpec, generate_scene

    case = generate_scene(SceneSpec(condition.n_objects, condition.occlusion, object_set), seed)
    case.save(path)
    return path, case.attempts


def generate_grid_cases(
    folder: str | os.PathLike[str],
    per_condition: int,
    conditions: Sequence[Condition] = GRID,
    object_set: str = "unseen",
    workers: int = 1,
    first_index: int = 0,
    split: str = "eval",
) -> dict[str, float]:
    """Write ``per_condition`` case files for each condition under ``folder/<condition>/``
    (existing files are kept, so a run resumes). ``split``: the seed split, ``"eval"`` (the
    shipped cases) or ``"val"`` (tuning cases). Returns each condition's acceptance rate
    (scenes accepted / attempts) over the cases generated in this call."""
    if split not in CASE_SPLITS:
        raise ValueError(f"case split must be one of {CASE_SPLITS}, got {split!r} (training scenes are for demonstrations)")
    seed_split = as_split(split)
    root = Path(folder)
    jobs = []
    for condition in conditions:
        if condition not in GRID:
            raise ValueError(f"condition {condition.name} is not in the evaluation grid {[c.name for c in GRID]}")
        for i in range(first_index, first_index + per_condition):
            # Each condition owns 10,000 seeds of the split, fixed by its place in GRID.
            seed = split_seed(seed_split, 10_000 * GRID.index(condition) + i)
            path = root / condition.name / f"case-{seed}.json"
            if not path.exists():
                jobs.append((condition, seed, path, object_set))
    attempts: dict[str, list[int]] = {}
    with tqdm(total=len(jobs), desc="cases", unit="case") as bar:
        if workers <= 1:
            results = (_generate(*job) for job in jobs)
            for job, (_, tries) in zip(jobs, results):
                attempts.setdefault(job[0].name, []).append(tries)
                bar.update()
        else:
            with futures.ProcessPoolExecutor(max_workers=workers) as pool:
                pending = {pool.submit(_generate, *job): job for job in jobs}
                for future in futures.as_completed(pending):
                    _, tries = future.result()
                    attempts.setdefault(pending[future][0].name, []).append(tries)
                    bar.update()
    return {name: len(tries) / sum(tries) for name, tries in attempts.items()}


def case_statistics(folder: str | os.PathLike[str], n: int | None = None) -> dict[str, Any]:
    """Figures of the first ``n`` case files of a folder: the readable ones' count
    (``cases``), acceptance rate (cases / attempts recorded in the files), mean object count and
    mean visible fraction of the target (None when no case is readable), and ``unreadable``:
    "file: reason" for each file that does not load (:meth:`SceneCase.load`), so that one bad
    case file costs its own row of the report, not the report. A missing folder counts as no
    cases, named in ``unreadable``."""
    from unveiler.eval.rollouts import case_files
    from unveiler.sim.scenes import SceneCase, SceneError

    cases, unreadable = [], []
    try:
        files = case_files(folder)[:n]
    except (OSError, ValueError) as exc:
        files, unreadable = [], [f"{folder}: {exc}"]
    for path in files:
        try:
            cases.append(SceneCase.load(path))
        except SceneError as exc:
            unreadable.append(str(exc))
    attempts = sum(c.attempts for c in cases)
    return {
        "cases": len(cases),
        "acceptance_rate": len(cases) / attempts if attempts else None,
        "mean_objects": sum(len(c.objects) for c in cases) / len(cases) if cases else None,
        "mean_visible_fraction": sum(c.visible_fraction for c in cases) / len(cases) if cases else None,
        "unreadable": unreadable,
    }
