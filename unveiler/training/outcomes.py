"""Executed push-grasps as labelled examples (``unveiler collect-outcomes``): what the
decoder's success head learns from (issue 19; the grasp-success maps of VPG and of Kiatos et
al.'s push-grasping).

An example is one push-grasp the simulator carried out: the observation it was planned on, the
object it was meant for, the rotation bin, the start pixel, the aperture, and what happened
(:data:`RESULTS`). Imitation demonstrations keep only the attempts that lifted the selected
object; here every executed attempt is kept, the misses are the point.

**Exploration** (:class:`Explorer`, on training- or validation-split scenes of seen objects): at
each step an object is chosen, the oracle's best-ranked acceptable one with probability
``1 - random_object`` and otherwise any visible object at random (the joint decision scores
objects that are not acceptable too, so the head must know them), and then a push-grasp for it:

- ``top``: the decoder's argmax (what the planner would execute);
- ``sampled``: drawn from the decoder's checked ranking map at ``temperature`` (near misses of
  the argmax, the negatives an argmax-only collection never sees);
- ``analytic``: the grasp-pose heuristic (the analytic executor's ``sample`` variant, the
  paper's Algorithm 2), whose attempts succeed more often and carry the positives.

When the chosen plan has no valid push-grasp the analytic planner is asked, then the other
objects in the oracle's order. The shards are those of :mod:`unveiler.training.demonstrations`
(one ``episode-<seed>.npz`` per episode, written to a temporary file and renamed, so a stopped
collection resumes at the first missing episode), with three more per-step fields: ``result``
(:data:`RESULTS`), ``grasped_mask`` (the mask index that was lifted, -1 for none) and
``explore`` (which of the three chose the push-grasp). ``manifest.json`` holds the
configuration, the counts per result and per mode, and the throughput in executed attempts per
hour.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from unveiler.core.geometry import GRIPPERS, gripper_for
from unveiler.core.options import parse_component
from unveiler.core.protocols import reset_component
from unveiler.core.records import StepRecord, to_jsonable, write_text_atomic
from unveiler.core.registry import make_executor, make_selector
from unveiler.core.runner import run_episode
from unveiler.core.seeding import as_split, split_seed
from unveiler.core.types import Decision, ExecutionPlan, Observation, Outcome, Selection, Timings
from unveiler.training.demonstrations import RESULTS as RESULTS  # the attempt labels live beside pack_step (no import cycle); named here too
from unveiler.training.demonstrations import SPLITS, pack_attempt, run_episodes, save_shard
from unveiler.training.demonstrations import attempt_result as attempt_result

if TYPE_CHECKING:
    from unveiler.sim.env import ClutterEnv

PROGRESS_OUTCOMES = (Outcome.TARGET_RETRIEVED.value, Outcome.OBSTACLE_REMOVED.value)
"""Outcomes that moved the episode toward the target: the target-conditioned decoder's success
(it names no object, so "the named object" means one that had to go)."""

MODES = ("top", "sampled", "analytic")


@dataclass(frozen=True)
class ExploreConfig:
    """What to explore. Each field's ``help`` is also the ``unveiler collect-outcomes`` flag's
    text; episode i uses the seed ``split_seed(split, first_episode + i)``."""

    split: str = field(default="train", metadata={"help": "seed split (train or val; evaluation seeds are never used)", "choices": SPLITS})
    episodes: int = field(default=200, metadata={"help": "episodes to run"})
    first_episode: int = field(default=0, metadata={"help": "index of the first episode in the split's seed sequence"})
    n_objects: tuple[int, int] = field(default=(2, 12), metadata={"help": "the object-count range (N uniform in [LO, HI])", "metavar": ("LO", "HI")})
    occlusions: tuple[str, ...] = field(default=("none", "partial", "full"), metadata={"help": "target occlusion levels, one drawn uniformly per episode"})
    object_set: str = field(default="seen", metadata={"help": "the object set: seen (compact tier) or household-seen"})
    max_steps: int = field(default=10, metadata={"help": "step cap per episode"})
    decoder: str = field(default="fcn", metadata={"help": "the decoder whose top and sampled candidates are executed (an executor name with options)"})
    random_object: float = field(default=0.3, metadata={"help": "probability of aiming at a random visible object instead of the oracle's choice"})
    top: float = field(default=0.4, metadata={"help": "probability of executing the decoder's argmax"})
    sampled: float = field(default=0.35, metadata={"help": "probability of executing a start sampled from the decoder's map (the rest: analytic)"})
    temperature: float = field(default=1.0, metadata={"help": "softmax temperature of the sampled starts"})
    gripper: str = field(
        default="compact",
        metadata={
            "help": "the gripper preset the simulator and the executors use (compact for seen, household for household-seen)",
            "choices": tuple(GRIPPERS),
        },
    )

    def __post_init__(self) -> None:
        if not isinstance(self.gripper, str) or self.gripper not in GRIPPERS:
            raise ValueError(f"ExploreConfig.gripper must be one of {tuple(GRIPPERS)}, got {self.gripper!r}")
        if self.split not in SPLITS:
            raise ValueError(f"ExploreConfig.split must be 'train' or 'val' (evaluation seeds are never used), got {self.split!r}")
        if self.episodes < 1 or self.first_episode < 0:
            raise ValueError("ExploreConfig.episodes must be >= 1 and first_episode >= 0")
        for name in ("random_object", "top", "sampled"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ExploreConfig.{name} must be a probability in [0, 1], got {getattr(self, name)!r}")
        if self.top + self.sampled > 1.0 + 1e-9:
            raise ValueError(f"ExploreConfig.top + sampled must be at most 1, got {self.top} + {self.sampled}")
        if not self.temperature > 0:
            raise ValueError(f"ExploreConfig.temperature must be positive, got {self.temperature!r}")
        if not 1 <= self.max_steps <= 50:
            raise ValueError(f"ExploreConfig.max_steps must be in [1, 50], got {self.max_steps}")
        parse_component(self.decoder)  # a malformed name fails here, not in every worker

    def seeds(self) -> list[int]:
        split = as_split(self.split)
        return [split_seed(split, self.first_episode + i) for i in range(self.episodes)]


class Explorer:
    """The exploration policy of the module docstring; ``modes`` maps id(observation) to the
    mode that chose its push-grasp until the step hook takes it."""

    def __init__(self, env: ClutterEnv, config: ExploreConfig, seed: int) -> None:
        self.config = config
        self.rng = np.random.default_rng([seed, 23])
        self.oracle = make_selector("oracle", env=env)
        name, options = parse_component(config.decoder)
        # Any: the decoder's plan_objects, sample and note_executed are the fcn executor's, checked below.
        gripper = gripper_for(config.gripper)
        self.decoder: Any = make_executor(name, **{"gripper": gripper, **options})
        if not callable(getattr(self.decoder, "sample", None)):
            raise ValueError(f"the exploration decoder {config.decoder!r} cannot sample push-grasps (it needs the fcn executor's sample method)")
        self.analytic = make_executor("analytic", variant="sample", seed=seed, gripper=gripper)
        self.modes: dict[int, str] = {}

    def reset(self) -> None:
        for component in (self.oracle, self.decoder, self.analytic):
            reset_component(component)
        self.modes.clear()

    def act(self, obs: Observation) -> Decision:
        start = time.perf_counter()
        oracle = self.oracle.select(obs)
        draw = self.rng.random()
        aimed = int(self.rng.integers(obs.n_objects)) if draw < self.config.random_object else oracle.index
        order = [aimed, *(int(i) for i in np.argsort(-oracle.probs, kind="stable") if int(i) != aimed)]
        selected = time.perf_counter()
        mode_draw = self.rng.random()
        mode = "top" if mode_draw < self.config.top else "sampled" if mode_draw < self.config.top + self.config.sampled else "analytic"
        for index in order:
            plan, used = self._plan(obs, index, mode)
            if plan.is_valid:
                break
        if plan.is_valid and used != "analytic" and callable(getattr(self.decoder, "note_executed", None)):
            self.decoder.note_executed(obs, plan)
        self.modes[id(obs)] = used
        probs = np.zeros(obs.n_objects)
        probs[index] = 1.0
        selection = Selection(probs, index, info={"explore": used, "oracle_choice": oracle.index, "aimed": aimed})
        return Decision(selection=selection, plan=plan, timings=Timings(selector_s=selected - start, executor_s=time.perf_counter() - selected))

    def _plan(self, obs: Observation, index: int, mode: str) -> tuple[ExecutionPlan, str]:
        """A plan for object ``index`` in ``mode``; the analytic planner when that has none."""
        if mode == "top":
            plan = self.decoder.plan_objects(obs, [index])[0]
        elif mode == "sampled":
            plan = self.decoder.sample(obs, index, self.rng, self.config.temperature)
        else:
            plan = ExecutionPlan.no_valid_action("analytic")
        if plan.is_valid:
            return plan, mode
        return self.analytic.plan(obs, index), "analytic"


def explore_episode(env: ClutterEnv, config: ExploreConfig, seed: int, folder: Path) -> dict[str, Any]:
    """Run one exploration episode on ``env`` and write its shard; returns the episode's counts."""
    from unveiler.sim import SceneSpec

    rng = np.random.default_rng([seed, 17])
    occlusion = str(rng.choice(config.occlusions))
    lo = max(config.n_objects[0], 2 if occlusion != "none" else 1)
    spec = SceneSpec((lo, config.n_objects[1]), occlusion, config.object_set)
    explorer = Explorer(env, config, seed)
    kept: list[dict[str, np.ndarray]] = []

    def keep(obs: Observation, decision: Decision, step: StepRecord) -> None:
        arrays = pack_attempt(obs, decision, step, explorer.modes.pop(id(obs), "policy"))
        if arrays is not None:
            kept.append(arrays)

    start = time.perf_counter()
    record = run_episode(explorer, env, config.max_steps, seed=seed, options={"scene": spec, "max_steps": config.max_steps}, on_step=keep)
    meta = {
        "seed": seed,
        "occlusion": occlusion,
        "n_objects": list(spec.n_objects),
        "object_set": config.object_set,
        "steps": record.n_steps,
        "kept": len(kept),
        "results": dict(Counter(str(a["result"]) for a in kept)),
        "modes": dict(Counter(str(a["explore"]) for a in kept)),
        "success": record.success,
        "error": record.error,
        "seconds": time.perf_counter() - start,
    }
    save_shard(folder / f"episode-{seed}.npz", kept, meta)
    return meta


def _explore_in_worker(env: ClutterEnv, task: tuple[ExploreConfig, int, Path]) -> dict[str, Any]:
    return explore_episode(env, *task)


def collect_outcomes(config: ExploreConfig, folder: str | os.PathLike[str], workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Explore (or resume exploring) into ``folder``; returns the manifest."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / "manifest.json"
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        if previous.get("kind") != "outcomes":
            raise ValueError(f"{folder} holds a {previous.get('kind', 'demonstration')!r} collection, not exploration outcomes; use another folder")
        if previous.get("config", {}).get("object_set") != config.object_set:
            raise ValueError(f"{folder} holds outcomes on {previous['config'].get('object_set')!r}; use another folder for {config.object_set!r}")
        # Only how many episodes may change on resume: every other field shapes the shards.
        free = ("episodes", "first_episode")
        saved = {k: v for k, v in {**to_jsonable(asdict(ExploreConfig())), **previous.get("config", {})}.items() if k not in free}
        wanted = {k: v for k, v in to_jsonable(asdict(config)).items() if k not in free}
        changed = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
        if changed:
            raise ValueError(f"{folder} was collected with other settings ({', '.join(changed)}); use another folder (only --episodes may change on resume)")
        if previous.get("config", {}).get("gripper", "compact") != config.gripper:
            raise ValueError(
                f"{folder} holds outcomes with the {previous['config'].get('gripper', 'compact')!r} gripper; use another folder for {config.gripper!r}"
            )
    seeds = config.seeds()
    metas, todo, wall = run_episodes(_explore_in_worker, config, seeds, folder, config.gripper, workers, progress, "exploration")
    new_attempts = sum(metas[s]["kept"] for s in todo)
    episodes = [metas[s] for s in seeds]
    results: Counter[str] = Counter()
    modes: Counter[str] = Counter()
    for m in episodes:
        results.update(m.get("results", {}))
        modes.update(m.get("modes", {}))
    manifest = {
        "schema": 1,
        "kind": "outcomes",
        "config": asdict(config),
        "seeds": seeds,
        "episodes": len(episodes),
        "steps": sum(m["steps"] for m in episodes),
        "attempts": sum(m["kept"] for m in episodes),
        "results": dict(sorted(results.items())),
        "modes": dict(sorted(modes.items())),
        "errors": sum(m.get("error") is not None for m in episodes),
        "throughput": {
            "workers": workers,
            "episodes_this_run": len(todo),
            "wall_s_this_run": round(wall, 1),
            "executed_attempts_per_hour": round(3600 * new_attempts / wall, 1) if todo and wall > 0 else None,
        },
    }
    write_text_atomic(manifest_path, json.dumps(to_jsonable(manifest), indent=1))
    return manifest
