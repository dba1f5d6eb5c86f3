"""Demonstrations for imitation learning (``unveiler collect``; the paper's Section IV-C).

A teacher selector and the grasp-pose heuristic (the analytic executor's ``"sample"`` variant,
the paper's Algorithm 2) run in simulation over scenes with N uniform in [2, 12] objects and
every occlusion level. Only successful manipulation attempts are kept (the paper's filter):
steps whose push-grasp lifted exactly one object and that object was the one selected.

Each kept step stores the selector's inputs (heightmap, masks, target reference, prior), the
teacher's label and probabilities, the oracle's acceptable set, and for the decoder the
executed push-grasp (pixel, rotation bin, aperture) and its outcome. One shard per episode
(``episode-<seed>.npz``, written to a temporary file and renamed), so an interrupted
collection resumes at the first missing episode; ``manifest.json`` holds the configuration,
the seeds, the counts and the measured throughput.

DAgger (``learner``, e.g. ``"sre+fcn"``): the learner acts and the teacher labels the states it
visits. Before each step the teacher's decision on the same observation is recorded; the
learner's push-grasp is what the simulator executes. The teacher's push-grasp is never tried,
so these labels cannot pass the success filter: every step where the teacher plans a valid
push-grasp is kept, with outcome ``"dagger"``.

Outcomes (``outcomes``, a folder): every push-grasp the simulator executes in a collection,
the teacher's (``explore`` ``"analytic"``) or the DAgger learner's (``"policy"``), successful
or not, is also written as a labelled attempt in the shard format of
:mod:`unveiler.training.outcomes` (``<outcomes>/episode-<seed>.npz``), for the decoder's
success head. The shard is written with the episode's demonstration shard, so a resumed
collection writes the outcome shards of the episodes it runs, not of those already done.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from unveiler.core.geometry import GRIPPERS, gripper_for
from unveiler.core.policy import FactorisedPolicy
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import StepRecord, atomic_path, to_jsonable, write_text_atomic
from unveiler.core.registry import make_executor, make_selector
from unveiler.core.runner import Policy, run_episode
from unveiler.core.seeding import as_split, split_seed
from unveiler.core.types import Decision, Observation, Outcome
from unveiler.training.data import shard_meta

if TYPE_CHECKING:
    from unveiler.sim.env import ClutterEnv

SUCCESSFUL = (Outcome.TARGET_RETRIEVED, Outcome.OBSTACLE_REMOVED, Outcome.WRONG_OBJECT_REMOVED)
TEACHERS = ("heuristic", "oracle")
SPLITS = ("train", "val")
_VARIABLE_SIZE = ("masks", "teacher_probs", "acceptable")


@dataclass(frozen=True)
class DemoConfig:
    """What to collect. Each field's ``help`` says what it is (also the ``unveiler collect``
    flag's text); episode i uses the seed ``split_seed(split, first_episode + i)``."""

    teacher: str = field(default="heuristic", metadata={"help": "heuristic (the paper's) or oracle (privileged, stronger)", "choices": TEACHERS})
    split: str = field(default="train", metadata={"help": "seed split (disjoint seed ranges, disjoint scenes)", "choices": SPLITS})
    episodes: int = field(default=200, metadata={"help": "episodes to run"})
    first_episode: int = field(default=0, metadata={"help": "index of the first episode in the split's seed sequence"})
    n_objects: tuple[int, int] = field(default=(2, 12), metadata={"help": "the object-count range (N uniform in [LO, HI])", "metavar": ("LO", "HI")})
    occlusions: tuple[str, ...] = field(default=("none", "partial", "full"), metadata={"help": "target occlusion levels, one drawn uniformly per episode"})
    object_set: str = field(default="seen", metadata={"help": "the object set (seen for training; the unseen set is for evaluation)"})
    max_steps: int = field(default=15, metadata={"help": "step cap per episode"})
    executor: dict[str, Any] = field(
        default_factory=lambda: {"variant": "sample"},
        metadata={
            "help": "an option of the teacher's analytic executor (variant=sample is the paper's Algorithm 2, variant=clearance)",
            "flag": "--executor-opt",
        },
    )
    learner: str | None = field(default=None, metadata={"help": "DAgger: this selector+executor acts (e.g. sre+fcn) while the teacher labels"})
    outcomes: str | None = field(
        default=None,
        metadata={
            "help": "also write every executed push-grasp (kept or not) as an outcome shard (collect-outcomes' format) in this folder",
            "metavar": "DIR",
        },
    )
    gripper: str = field(
        default="compact",
        metadata={
            "help": "the gripper preset the simulator and the executors use (compact for the compact objects, household for household-*)",
            "choices": tuple(GRIPPERS),
        },
    )

    def __post_init__(self) -> None:
        if not isinstance(self.gripper, str) or self.gripper not in GRIPPERS:
            raise ValueError(f"DemoConfig.gripper must be one of {tuple(GRIPPERS)}, got {self.gripper!r}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"DemoConfig.teacher must be one of {TEACHERS}, got {self.teacher!r}")
        if self.split not in SPLITS:
            raise ValueError(f"DemoConfig.split must be 'train' or 'val' (evaluation seeds are never used), got {self.split!r}")
        if self.episodes < 1 or self.first_episode < 0:
            raise ValueError("DemoConfig.episodes must be >= 1 and first_episode >= 0")
        if self.learner is not None:
            PolicySpec.parse(self.learner)  # a malformed name fails here, not in a worker

    def seeds(self) -> list[int]:
        split = as_split(self.split)
        return [split_seed(split, self.first_episode + i) for i in range(self.episodes)]


def pack_step(obs: Observation, decision: Decision, acceptable: Sequence[int] | None, outcome: Outcome | str, step: int) -> dict[str, np.ndarray]:
    """One kept step as arrays (scalars as 0-d arrays, which :func:`save_shard` stacks)."""
    grasp = decision.plan.grasp
    if grasp is None or grasp.pixel is None or grasp.rotation_bin is None:
        raise ValueError(f"step {step}: a demonstration needs a push-grasp planned on the heightmap (with pixel and rotation bin), got {grasp!r}")
    return {
        "heightmap": obs.heightmap.astype(np.float32),
        "masks": obs.masks,
        "target_reference": obs.target_reference.astype(np.float32),
        "target_prior_px": np.asarray(obs.target_prior_px, dtype=np.float32),
        "target_index": np.array(-1 if obs.target_index is None else obs.target_index, dtype=np.int32),
        "label": np.array(decision.selection.index, dtype=np.int32),
        "teacher_probs": decision.selection.probs.astype(np.float32),
        "acceptable": np.asarray(acceptable if acceptable is not None else [], dtype=np.int32),
        "grasp_pixel": np.asarray(grasp.pixel, dtype=np.int32),
        "grasp_bin": np.array(grasp.rotation_bin, dtype=np.int32),
        "grasp_aperture": np.array(grasp.aperture, dtype=np.float64),
        "outcome": np.array(outcome.value if isinstance(outcome, Outcome) else str(outcome)),
        "step": np.array(step, dtype=np.int32),
    }


RESULTS = ("lifted_named", "lifted_other", "several_lifted", "missed", "collision", "target_lost")
"""What an executed push-grasp did: lifted the object it was meant for alone, lifted another
object alone, lifted several, lifted nothing (missed or slipped), collided (the primitive
aborted), or pushed the target off the table."""

_RESULT_OF_OUTCOME = {
    Outcome.MULTI_OBJECT_GRASP: "several_lifted",
    Outcome.GRASP_MISSED: "missed",
    Outcome.SLIPPED: "missed",
    Outcome.COLLISION: "collision",
    Outcome.TARGET_LOST: "target_lost",
}


def attempt_result(outcome: Outcome, grasped_mask: int | None, intended: int) -> str | None:
    """The :data:`RESULTS` entry of an executed attempt meant for mask ``intended``; None for a
    step that executed nothing (no valid action, simulator fault)."""
    if outcome.removed_an_object:
        return "lifted_named" if grasped_mask is not None and int(grasped_mask) == int(intended) else "lifted_other"
    return _RESULT_OF_OUTCOME.get(outcome)


def pack_attempt(obs: Observation, decision: Decision, step: StepRecord, explore: str = "policy") -> dict[str, np.ndarray] | None:
    """One executed step as shard arrays (:func:`~unveiler.training.demonstrations.pack_step`
    plus ``result``, ``grasped_mask`` and ``explore``), or None when it executed nothing or its
    plan has no pixel and rotation bin (an executor that plans off the heightmap)."""
    grasp = decision.plan.grasp
    if not step.executed or grasp is None or grasp.pixel is None or grasp.rotation_bin is None:
        return None
    # An environment that does not say which mask was lifted is taken at its outcome, as
    # StepRecord.removed_selected takes it.
    grasped = step.info.get("grasped_mask", decision.selection.index if step.outcome.removed_an_object else None)
    result = attempt_result(step.outcome, grasped, decision.selection.index)
    if result is None:
        return None
    arrays = pack_step(obs, decision, step.acceptable, step.outcome, step.step)
    arrays["result"] = np.array(result)
    arrays["grasped_mask"] = np.array(-1 if grasped is None else int(grasped), dtype=np.int32)
    arrays["explore"] = np.array(explore)
    return arrays


def save_shard(path: Path, steps: list[dict[str, np.ndarray]], meta: dict[str, Any]) -> None:
    """All kept steps of one episode in one .npz: fixed-size arrays stacked, variable-size ones
    (masks, reference crops, probabilities, acceptable sets) concatenated with offsets."""
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(to_jsonable(meta)))}
    if steps:
        keys = set(steps[0])
        odd = next((i for i, step in enumerate(steps) if set(step) != keys), None)
        if odd is not None:
            raise ValueError(f"step {odd} of the shard {path} has the fields {sorted(steps[odd])}, step 0 {sorted(keys)}: a shard's steps share one layout")
        for key in steps[0]:  # fixed-size per step: every key but the concatenated ones below
            if key not in _VARIABLE_SIZE and key != "target_reference":
                arrays[key] = np.stack([s[key] for s in steps])
        for key in _VARIABLE_SIZE:
            arrays[key] = np.concatenate([s[key] for s in steps])
            arrays[f"{key}_offsets"] = np.cumsum([0] + [len(s[key]) for s in steps])
        arrays["reference_shapes"] = np.array([s["target_reference"].shape for s in steps], dtype=np.int32)
        arrays["target_reference"] = np.concatenate([s["target_reference"].ravel() for s in steps])
    # an open file: given a path, numpy would append .npz to the temporary name
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        # allow_pickle is numpy's default, named so that mypy does not match the **arrays to it
        np.savez_compressed(handle, allow_pickle=True, **arrays)


class _LabelledLearner:
    """The learner's policy, asking the teacher for its decision on every observation first
    (the oracle teacher can only answer for the environment's current observation, i.e. before
    the step). ``labels`` maps id(observation) to the teacher's decision until the step's hook
    takes it."""

    def __init__(self, learner: FactorisedPolicy, teacher: FactorisedPolicy) -> None:
        self.learner, self.teacher = learner, teacher
        self.labels: dict[int, Decision] = {}

    def reset(self) -> None:
        self.learner.reset()
        self.teacher.reset()
        self.labels.clear()

    def act(self, obs: Observation) -> Decision:
        self.labels[id(obs)] = self.teacher.act(obs)
        return self.learner.act(obs)


def collect_episode(env: ClutterEnv, config: DemoConfig, seed: int, folder: Path) -> dict[str, Any]:
    """Run one teacher episode on ``env`` and write its shard; returns the episode's counts."""
    from unveiler.sim import SceneSpec

    rng = np.random.default_rng([seed, 17])
    occlusion = str(rng.choice(config.occlusions))
    lo = max(config.n_objects[0], 2 if occlusion != "none" else 1)
    spec = SceneSpec((lo, config.n_objects[1]), occlusion, config.object_set)
    executor = make_executor("analytic", seed=seed, **{"gripper": gripper_for(config.gripper), **config.executor})
    teacher = FactorisedPolicy(make_selector(config.teacher, env=env), executor, fallback=True)
    kept: list[dict[str, np.ndarray]] = []
    attempts: list[dict[str, np.ndarray]] = []
    policy: Policy
    if config.learner is None:
        policy = teacher

        def keep_demonstration(obs: Observation, decision: Decision, step: StepRecord) -> None:
            grasped = step.info.get("grasped_mask")
            if step.outcome in SUCCESSFUL and grasped == decision.selection.index:
                kept.append(pack_step(obs, decision, step.acceptable, step.outcome, step.step))

    else:
        learner = policy = _LabelledLearner(PolicySpec.parse(config.learner).build(env), teacher)

        def keep_demonstration(obs: Observation, decision: Decision, step: StepRecord) -> None:
            label = learner.labels.pop(id(obs), None)
            if label is not None and label.plan.is_valid:
                kept.append(pack_step(obs, label, step.acceptable, "dagger", step.step))

    def keep(obs: Observation, decision: Decision, step: StepRecord) -> None:
        keep_demonstration(obs, decision, step)
        if config.outcomes is not None:
            attempt = pack_attempt(obs, decision, step, explore="analytic" if config.learner is None else "policy")
            if attempt is not None:
                attempts.append(attempt)

    start = time.perf_counter()
    record = run_episode(policy, env, config.max_steps, seed=seed, options={"scene": spec, "max_steps": config.max_steps}, on_step=keep)
    meta = {
        "seed": seed,
        "occlusion": occlusion,
        "n_objects": list(spec.n_objects),
        "teacher": config.teacher,
        "learner": config.learner,
        "steps": record.n_steps,
        "kept": len(kept),
        "success": record.success,
        "error": record.error,
        "seconds": time.perf_counter() - start,
    }
    if config.outcomes is not None:
        outcome_meta = {
            "seed": seed,
            "policy": config.learner or f"{config.teacher}+analytic",
            "gripper": config.gripper,
            "kept": len(attempts),
            "steps": record.n_steps,
        }
        save_shard(Path(config.outcomes) / f"episode-{seed}.npz", attempts, outcome_meta)
    save_shard(folder / f"episode-{seed}.npz", kept, meta)
    return meta


def _collect_in_worker(env: ClutterEnv, task: tuple[DemoConfig, int, Path]) -> dict[str, Any]:
    return collect_episode(env, *task)


def run_episodes(
    work: Callable[[ClutterEnv, Any], dict[str, Any]], config: Any, seeds: Sequence[int], folder: Path, gripper: str, workers: int, progress: bool, desc: str
) -> tuple[dict[int, dict[str, Any]], list[int], float]:
    """The resumable loop of a collection: the shards already in ``folder`` (``episode-<seed>.npz``)
    are read back, every other seed runs as ``work(env, (config, seed, folder))`` (which writes
    its shard) on simulators with the ``gripper`` preset. One bad episode (or a dead worker)
    does not stop the collection: its shard is not written, so a rerun retries it. Returns the
    per-seed metadata, the seeds run now and their wall time in seconds."""
    metas: dict[int, dict[str, Any]] = {}
    for seed in seeds:
        meta = shard_meta(folder / f"episode-{seed}.npz")
        if meta is not None:
            metas[seed] = meta
    todo = [s for s in seeds if s not in metas]
    start = time.perf_counter()
    with tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc=desc, unit="ep", disable=not progress) as bar:
        # Each worker (or this process, with one worker) owns one simulator for the whole collection.
        from unveiler.sim.pool import simulator_pool

        with simulator_pool(workers, gripper_for(gripper)) as pool:
            for result in pool.results(work, [(config, seed, folder) for seed in todo]):
                seed = todo[result.index]
                metas[seed] = result.value if result.value is not None else {"seed": seed, "kept": 0, "steps": 0, "error": result.error}
                bar.update()
    return metas, todo, time.perf_counter() - start


def collect(config: DemoConfig, folder: str | os.PathLike[str], workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Collect (or resume collecting) demonstrations into ``folder``; returns the manifest."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / "manifest.json"
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        if previous.get("config", {}).get("teacher") not in (None, config.teacher):
            raise ValueError(f"{folder} holds {previous['config']['teacher']!r} demonstrations; use another folder for {config.teacher!r}")
        if previous.get("config", {}).get("gripper", "compact") != config.gripper:
            raise ValueError(
                f"{folder} holds demonstrations with the {previous['config'].get('gripper', 'compact')!r} gripper; use another folder for {config.gripper!r}"
            )
        if previous.get("config", {}).get("learner") != config.learner:
            raise ValueError(
                f"{folder} holds demonstrations with learner {previous['config'].get('learner')!r}; use another folder for learner {config.learner!r}"
            )
    seeds = config.seeds()
    metas, todo, wall = run_episodes(_collect_in_worker, config, seeds, folder, config.gripper, workers, progress, f"{config.teacher} demos")
    new_kept = sum(metas[s]["kept"] for s in todo)
    episodes = [metas[s] for s in seeds]
    by_level: dict[str, dict[str, int]] = {}
    for m in episodes:
        level = by_level.setdefault(m.get("occlusion", "?"), {"episodes": 0, "kept": 0})
        level["episodes"] += 1
        level["kept"] += m["kept"]
    manifest = {
        "schema": 1,
        "config": asdict(config),
        "seeds": seeds,
        "episodes": len(episodes),
        "steps": sum(m["steps"] for m in episodes),
        "kept": sum(m["kept"] for m in episodes),
        "errors": sum(m.get("error") is not None for m in episodes),
        "by_occlusion": by_level,
        "throughput": {
            "workers": workers,
            "episodes_this_run": len(todo),
            "wall_s_this_run": round(wall, 1),
            "labelled_decisions_per_hour": round(3600 * new_kept / wall, 1) if todo and wall > 0 else None,
        },
    }
    write_text_atomic(manifest_path, json.dumps(to_jsonable(manifest), indent=1))
    return manifest
