"""Generating case files: one folder per grid condition. The shipped evaluation cases take
their seeds from the evaluation split (disjoint from training seeds by construction); tuning
cases (``split="val"``, seen objects) come from the validation split, so that a setting chosen
on them has not looked at the evaluation scenes."""

from __future__ import annotations

import concurrent.futures as futures
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from unveiler.core.records import write_text_atomic
from unveiler.core.seeding import as_split, split_seed
from unveiler.eval.conditions import GRID, Condition

CASE_SPLITS = ("eval", "val")


TIERS = ("compact", "household")
"""The object scales of the benchmark (DESIGN section 6): ``compact`` (the first release's
4-8 cm library) and ``household`` (5-20 cm across, up to 25 cm tall; :mod:`unveiler.sim.household`)."""


def check_tier(tier: str) -> str:
    if tier not in TIERS:
        raise ValueError(f"tier must be one of {TIERS}, got {tier!r}")
    return tier


def tier_object_set(tier: str, split: str = "unseen") -> str:
    """The SceneSpec object-set name of a tier's ``split`` (``"seen"``, ``"unseen"``, ``"all"``):
    ``"unseen"`` for the compact tier, ``"household-unseen"`` for the household one."""
    return split if check_tier(tier) == "compact" else f"household-{split}"


TIER_GRIPPERS = {"compact": "compact", "household": "household"}
"""Tier -> the name of the :data:`~unveiler.core.geometry.GRIPPERS` preset its episodes are played with."""


def tier_gripper(tier: str) -> str:
    """The name of the gripper preset a tier plays with (:data:`TIER_GRIPPERS`; the spec is
    ``unveiler.core.geometry.gripper_for(tier_gripper(tier))``): the compact tier's 4-8 cm
    objects the compact ``GripperSpec()``, the household tier's the household-scale one."""
    return TIER_GRIPPERS[check_tier(tier)]


def shipped_cases(tier: str = "compact") -> Path:
    """The folder of evaluation case files that ships with the package, one subfolder per grid
    condition: ``unveiler/assets/cases`` for the compact tier, ``unveiler/assets/cases/household``
    for the household one."""
    from importlib import resources

    root = Path(str(resources.files("unveiler.assets") / "cases"))
    return root if check_tier(tier) == "compact" else root / "household"


def describe_cases(folder: str | os.PathLike[str]) -> str:
    """How a report names the cases it ran on: the shipped ones by tier, others by their folder."""
    for tier in TIERS:
        if Path(folder) == shipped_cases(tier):
            return f"the shipped unseen-object cases of the {tier} tier ({Path(folder).relative_to(shipped_cases().parents[2]).as_posix()})"
    return f"the cases in {folder}"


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


FAILED_SEEDS = "failed-seeds.json"
"""A condition folder's record of the seeds whose scene generation gave up (seed -> reason)."""


def _generate(condition: Condition, seed: int, path: Path, object_set: str) -> tuple[Path, int | str]:
    """Generate and save one case: (path, attempts it took), or (path, the reason) when no scene
    met the spec in its attempts."""
    from unveiler.sim.scenes import SceneError, SceneSpec, generate_scene

    try:
        case = generate_scene(SceneSpec(condition.n_objects, condition.occlusion, object_set), seed)
    except SceneError as exc:
        return path, str(exc)
    case.save(path)
    return path, case.attempts


def failed_seeds(folder: str | os.PathLike[str]) -> dict[int, str]:
    """The seeds of a condition folder whose generation gave up (seed -> reason), from its
    :data:`FAILED_SEEDS` file ({} when there is none)."""
    path = Path(folder) / FAILED_SEEDS
    if not path.is_file():
        return {}
    try:
        return {int(seed): str(reason) for seed, reason in json.loads(path.read_text(encoding="utf-8")).items()}
    except (OSError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: not a JSON object of seed -> reason ({exc})") from None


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
    (scenes accepted / attempts) over the cases generated in this call.

    Seed i of a condition is tried in order from ``first_index``. A seed for which no scene meets
    the spec in its attempts is recorded in the condition's :data:`FAILED_SEEDS` file (so the
    share of seeds that generate is measured, and a rerun does not try it again) and the next
    seed takes its place: one hard seed never stops the run. More failed seeds than
    ``max(per_condition, 10)`` in a condition stop it with a RuntimeError naming the condition
    (its spec cannot be met reliably)."""
    if split not in CASE_SPLITS:
        raise ValueError(f"case split must be one of {CASE_SPLITS}, got {split!r} (training scenes are for demonstrations)")
    seed_split = as_split(split)
    root = Path(folder)
    for condition in conditions:
        if condition not in GRID:
            raise ValueError(f"condition {condition.name} is not in the evaluation grid {[c.name for c in GRID]}")
    failed = {c.name: failed_seeds(root / c.name) for c in conditions}
    next_index = {c.name: first_index for c in conditions}
    needed = {c.name: per_condition for c in conditions}

    def next_job(condition: Condition) -> tuple[Condition, int, Path, str] | None:
        """The condition's next seed without a case file or a recorded failure, if it needs one."""
        while needed[condition.name] > 0:
            if next_index[condition.name] >= 10_000:
                raise RuntimeError(f"{condition.name}: its 10,000 seeds of the split are used up ({len(failed[condition.name])} gave up)")
            # Each condition owns 10,000 seeds of the split, fixed by its place in GRID.
            seed = split_seed(seed_split, 10_000 * GRID.index(condition) + next_index[condition.name])
            next_index[condition.name] += 1
            if seed in failed[condition.name]:
                continue
            needed[condition.name] -= 1
            path = root / condition.name / f"case-{seed}.json"
            if not path.exists():
                return (condition, seed, path, object_set)
        return None

    jobs = []
    for condition in conditions:
        while (job := next_job(condition)) is not None:
            jobs.append(job)
    attempts: dict[str, list[int]] = {}

    def finished(job: tuple[Condition, int, Path, str], outcome: int | str) -> tuple[Condition, int, Path, str] | None:
        condition, seed = job[0], job[1]
        if isinstance(outcome, int):
            attempts.setdefault(condition.name, []).append(outcome)
            return None
        failed[condition.name][seed] = outcome
        if len(failed[condition.name]) > max(per_condition, 10):
            raise RuntimeError(
                f"{condition.name}: {len(failed[condition.name])} seeds gave up (listed in {root / condition.name / FAILED_SEEDS}); "
                f"the spec cannot be met reliably with object set {object_set!r}"
            )
        write_text_atomic(root / condition.name / FAILED_SEEDS, json.dumps({str(k): v for k, v in sorted(failed[condition.name].items())}, indent=1))
        needed[condition.name] += 1
        return next_job(condition)

    with tqdm(total=len(jobs), desc="cases", unit="case") as bar:
        if workers <= 1:
            queue = list(jobs)
            while queue:
                job = queue.pop(0)
                replacement = finished(job, _generate(*job)[1])
                if replacement is not None:
                    queue.append(replacement)
                bar.update()
        else:
            with futures.ProcessPoolExecutor(max_workers=workers) as pool:
                pending = {pool.submit(_generate, *job): job for job in jobs}
                while pending:
                    done, _ = futures.wait(pending, return_when=futures.FIRST_COMPLETED)
                    for future in done:
                        job = pending.pop(future)
                        replacement = finished(job, future.result()[1])
                        if replacement is not None:
                            pending[pool.submit(_generate, *replacement)] = replacement
                            bar.total += 1
                        bar.update()
    return {name: len(tries) / sum(tries) for name, tries in attempts.items()}


def case_statistics(folder: str | os.PathLike[str], n: int | None = None) -> dict[str, Any]:
    """Figures of the first ``n`` case files of a folder: the readable ones' count
    (``cases``), acceptance rate (cases / attempts recorded in the files), the most attempts one
    case took, the rejected attempts' reasons (reason -> count), mean object count and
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
    rejections: dict[str, int] = {}
    for case in cases:
        for reason, count in case.rejections.items():
            rejections[reason] = rejections.get(reason, 0) + count
    return {
        "cases": len(cases),
        "acceptance_rate": len(cases) / attempts if attempts else None,
        "max_attempts": max((c.attempts for c in cases), default=None),
        "rejections": dict(sorted(rejections.items())),
        "mean_objects": sum(len(c.objects) for c in cases) / len(cases) if cases else None,
        "mean_visible_fraction": sum(c.visible_fraction for c in cases) / len(cases) if cases else None,
        "unreadable": unreadable,
    }
