"""The evaluation protocol: which episodes an evaluation runs, and the figures made from them.

One evaluation is a list of policies (selector + executor pairs) on the grid's shipped case
files. With the error decomposition on, it adds for every executor the runs the decomposition
needs (:mod:`unveiler.eval.decomposition`): the oracle selector in front of it (eps_exec) and
the noisy oracle at each injection rate (Delta). Every episode is one job whose record is
appended to its policy's episode store, ``out/episodes/<policy>.jsonl.gz`` (every condition in
one compressed file), so a rerun of the same command resumes, and a policy evaluated twice on
the same cases is run once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from unveiler.core.geometry import gripper_for
from unveiler.core.options import format_component, mask_secrets
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.core.registry import Kind, check_component, make_executor, make_selector, needs_env
from unveiler.core.workers import WorkerPool
from unveiler.eval.conditions import Condition
from unveiler.eval.decomposition import BoundCheck, DeltaEstimate, check_bound, estimate_delta
from unveiler.eval.metrics import Summary, summarise
from unveiler.eval.rollouts import Job, case_files, run_jobs, store_path
from unveiler.perception.segmentation import check_mask_source

DEFAULT_DELTA_RATES = (0.25, 0.5)

FILE_OPTIONS = ("weights", "model_dir")
"""Component options that name a file or folder which must exist before an evaluation starts."""


def _no_state() -> None:
    """The state of the worker that builds components to check them: none."""
    return None


def _build_segmenter(_: None, masks: str) -> None:
    """Worker task of :meth:`EvalPlan._check_builds`: build the segmenter ``masks`` names (as
    ``ClutterEnv(masks=)`` does) and drop it."""
    from unveiler.perception.segmentation import make_segmenter

    make_segmenter() if masks == "segmenter" else make_segmenter(masks)


def _build_component(state: None, component: tuple[Kind, str, dict[str, Any]]) -> bool:
    """Build one component (``(kind, spec, options)``) in the checking worker and drop it;
    raises what building it raises."""
    kind, spec, options = component
    (make_selector if kind == "selector" else make_executor)(spec, **options)
    return True


def missing_file_option(kind: str, spec: str, options: Mapping[str, Any]) -> str | None:
    """What is wrong with a :data:`FILE_OPTIONS` option of component ``spec`` (None: nothing):
    a value that is not a path, or one that names neither an existing file or folder (from the
    working directory) nor, as a bare file name, a weights file shipped with the package."""
    for key in FILE_OPTIONS:
        value = options.get(key)
        if value is None:
            continue
        if not isinstance(value, str) or not value.strip():
            return f"{kind} {spec!r}: option {key} must be a file path, got {value!r}"
        path = Path(value)
        shipped = Path(str(resources.files("unveiler.assets") / "weights")) / path.name
        if not path.exists() and not (path.name == value and shipped.exists()):
            return f"{kind} {spec!r}: option {key}={value!r} names nothing: no such path from {Path.cwd()}, and no shipped weights file of that name"
    return None


def oracle_policy(executor: PolicySpec, fallback: bool) -> PolicySpec:
    """The oracle selector in front of ``executor``'s executor."""
    return PolicySpec("oracle", executor.executor, {}, dict(executor.executor_config), fallback=fallback)


def noisy_policy(executor: PolicySpec, rate: float, fallback: bool, seed: int = 0) -> PolicySpec:
    """The oracle with wrong picks injected at ``rate`` in front of ``executor``'s executor."""
    return PolicySpec("noisy", executor.executor, {"base": "oracle", "rate": float(rate), "seed": int(seed)}, dict(executor.executor_config), fallback=fallback)


def _executor_key(policy: PolicySpec) -> tuple[str, tuple]:
    return policy.executor, tuple(sorted(policy.executor_config.items()))


@dataclass(frozen=True)
class EvalPlan:
    """What an evaluation runs.

    Attributes:
        policies: the evaluated pairs, in report order.
        conditions: the grid cells.
        episodes: episodes per condition (the first N case files of each).
        max_steps: the protocol's step cap: every figure of the report is at this cap (6 by
            default on the command line: the paper's protocol).
        cases: the folder holding one sub-folder of case files per condition.
        decomposition: also run what the error decomposition needs.
        delta_rates: injection rates of the noisy oracle (p = 0 is the oracle pair).
        fallback: the policies' executor fallback (FactorisedPolicy).
        extra_caps: more step caps to report completion at (e.g. ``(15,)``): the episodes are
            run once, at :attr:`run_cap` (the largest cap), and the figures at every other cap
            are derived by truncation (:meth:`~unveiler.core.records.EpisodeRecord.at_cap`).
        gripper: the name of the gripper preset every episode is played with
            (:data:`unveiler.core.geometry.GRIPPERS`; a tier's is
            :func:`unveiler.eval.cases.tier_gripper`); the executors plan for it
            (:meth:`~unveiler.core.policy_spec.PolicySpec.build` passes them the env's).
        outcomes: a folder where each episode that is played also writes its executed
            push-grasps as labelled examples (:mod:`unveiler.training.outcomes`'s shards,
            ``<outcomes>/<policy path name>/episode-<case>.npz``), for training the decoder's
            success head on what evaluations executed; None (default) writes none.
        masks: where every episode's masks and target index come from: ``"true"`` (the
            simulator's, default) or a segmenter (``"segmenter"``, ``"learned"``, ``"depth"``:
            :data:`~unveiler.perception.segmentation.MASK_SOURCES`), which segments the
            rendered RGB-D and matches the target on its masks (perception in the loop).
    """

    policies: tuple[PolicySpec, ...]
    conditions: tuple[Condition, ...]
    episodes: int
    max_steps: int
    cases: Path
    decomposition: bool = True
    delta_rates: tuple[float, ...] = DEFAULT_DELTA_RATES
    fallback: bool = True
    extra_caps: tuple[int, ...] = ()
    gripper: str = "compact"
    outcomes: Path | None = None
    masks: str = "true"

    def __post_init__(self) -> None:
        gripper_for(self.gripper)  # an unknown name fails here, naming the known ones
        check_mask_source(self.masks)
        if not self.policies:
            raise ValueError("an evaluation needs at least one policy")
        for cap in (self.max_steps, *self.extra_caps):
            if isinstance(cap, bool) or not isinstance(cap, int) or cap < 1:
                raise ValueError(f"step caps must be integers >= 1, got max_steps {self.max_steps!r} and extra caps {self.extra_caps!r}")
        if self.max_steps in self.extra_caps or len(set(self.extra_caps)) != len(self.extra_caps):
            raise ValueError(f"extra caps must be distinct and differ from max_steps {self.max_steps}, got {list(self.extra_caps)}")
        if self.episodes < 1:
            raise ValueError(f"episodes per condition must be >= 1, got {self.episodes}")
        if self.decomposition and (not self.delta_rates or any(not 0 < r <= 1 for r in self.delta_rates)):
            raise ValueError(f"delta rates must lie in (0, 1], got {self.delta_rates}")

    @property
    def run_cap(self) -> int:
        """The step cap the episodes run at: the largest of ``max_steps`` and ``extra_caps``
        (the episode stores hold records at this cap; the other caps are derived on load)."""
        return max(self.caps)

    @property
    def caps(self) -> tuple[int, ...]:
        """Every reported step cap: ``max_steps`` first, then the extra caps in order."""
        return (self.max_steps, *self.extra_caps)

    def executors(self) -> list[PolicySpec]:
        """One policy per distinct executor (name and options), in first-seen order."""
        seen: dict[tuple, PolicySpec] = {}
        for policy in self.policies:
            seen.setdefault(_executor_key(policy), policy)
        return list(seen.values())

    def support_policies(self) -> list[PolicySpec]:
        """The decomposition's runs: oracle and noisy oracle per executor."""
        if not self.decomposition:
            return []
        runs = []
        for executor in self.executors():
            runs.append(oracle_policy(executor, self.fallback))
            runs += [noisy_policy(executor, rate, self.fallback) for rate in self.delta_rates]
        return runs

    def all_policies(self) -> list[PolicySpec]:
        labels, out = set(), []
        for policy in [*self.policies, *self.support_policies()]:
            if policy.label not in labels:
                labels.add(policy.label)
                out.append(policy)
        return out

    def check_components(self, build: bool = False) -> None:
        """Raise a ValueError naming the policy when one of its components is unknown, fails to
        import or does not take its options, or when an option naming a weights file or model
        folder (:data:`FILE_OPTIONS`) names nothing (neither a path nor a shipped weights file),
        before any episode runs (otherwise every episode of it would end in the same error
        record). Without ``build`` nothing is built: no weights are loaded, no environment is
        needed. With it, every distinct component that does not read the simulator
        (``needs_env``) is also built once, in a short-lived worker process (so that this
        process starts no torch threads its evaluation workers would inherit), and an
        exception there (a bad option value, a damaged checkpoint, ...) is the ValueError."""
        self._check_bindings()
        if build:
            self._check_builds()

    def _check_bindings(self) -> None:
        for policy in self.all_policies():
            components: tuple[tuple[Kind, str, dict[str, Any]], ...] = (
                ("selector", policy.selector, policy.selector_config),
                ("executor", policy.executor, policy.executor_config),
            )
            for kind, spec, options in components:
                try:
                    check_component(kind, spec, **options)
                except (KeyError, TypeError, ValueError, ImportError) as exc:
                    message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
                    raise ValueError(f"policy {policy.label!r}: {message}") from None
                missing = missing_file_option(kind, spec, options)
                if missing is not None:
                    raise ValueError(f"policy {policy.label!r}: {missing}")

    def _check_builds(self) -> None:
        if self.masks != "true":  # perception in the loop: its segmenter must load (weights) before any episode
            with WorkerPool(_no_state, processes=1) as pool:
                for built_segmenter in pool.results(_build_segmenter, [self.masks]):
                    if built_segmenter.error is not None:
                        raise ValueError(f"masks {self.masks!r}: the segmenter cannot be built: {built_segmenter.error}")
        todo: dict[str, tuple[PolicySpec, Kind, str, dict[str, Any]]] = {}
        for policy in self.all_policies():
            components: tuple[tuple[Kind, str, dict[str, Any]], ...] = (
                ("selector", policy.selector, policy.selector_config),
                ("executor", policy.executor, policy.executor_config),
            )
            for kind, spec, options in components:
                if not needs_env(kind, spec):
                    todo.setdefault(repr((kind, spec, sorted(options.items()))), (policy, kind, spec, dict(options)))
        if not todo:
            return
        built = list(todo.values())
        with WorkerPool(_no_state, processes=1) as pool:
            for result in pool.results(_build_component, [(kind, spec, options) for _, kind, spec, options in built]):
                if result.error is not None:
                    policy, kind, spec, _ = built[result.index]
                    error = mask_secrets(result.error, policy.secrets())
                    raise ValueError(f"policy {policy.label!r}: {kind} {spec!r} cannot be built: {error}")

    def case_paths(self) -> list[Path]:
        """The case files the plan plays, condition by condition, in case order; raises
        FileNotFoundError / ValueError when a condition's folder has too few of them."""
        paths = []
        for condition in self.conditions:
            files = case_files(self.cases / condition.name)
            if len(files) < self.episodes:
                raise ValueError(f"{self.cases / condition.name} has {len(files)} case files, fewer than the {self.episodes} episodes asked for")
            paths += files[: self.episodes]
        return paths

    def check_cases(self) -> None:
        """Load every case file the plan plays (:meth:`SceneCase.load`, which validates it) and
        raise a ValueError naming the first one that cannot be read or is not a valid case,
        before any episode runs."""
        from unveiler.sim.scenes import SceneCase

        for path in self.case_paths():
            try:
                SceneCase.load(path)
            except Exception as exc:  # noqa: BLE001 - any failure to load a case is a configuration error
                raise ValueError(f"case file {path} cannot be played: {exc}") from None

    def check(self, build: bool = False) -> None:
        """:meth:`check_components` (``build`` as there) and :meth:`check_cases`: what an
        evaluation checks before its first episode; a configuration error is a ValueError (or
        FileNotFoundError) here, never an error record per episode."""
        self.check_components(build=build)
        self.check_cases()

    def jobs(self, out: Path) -> list[Job]:
        """Every episode of the plan, policy by policy, condition by condition, in case order,
        at :attr:`run_cap` with the plan's gripper; each policy's records go to
        ``out/episodes/<policy path name>.jsonl.gz``."""
        jobs = []
        cases = self.case_paths()
        for policy in self.all_policies():
            store = store_path(out / "episodes", policy)
            for case in cases:
                outcomes = None if self.outcomes is None else str(Path(self.outcomes) / policy.path_name)
                jobs.append(Job(policy, case, store, self.run_cap, {"condition": case.parent.name}, gripper=self.gripper, masks=self.masks, outcomes=outcomes))
        return jobs


@dataclass
class EvalResult:
    """The figures of an evaluation.

    Attributes:
        plan: what was run.
        summaries: (policy label, condition name) -> Summary, for every policy run, at the
            plan's ``max_steps``.
        deltas: (executor label, condition name) -> Delta estimate.
        bounds: (policy label, condition name) -> bound check (evaluated policies only).
        records: (policy label, condition name) -> the episode records at ``max_steps``
            (derived from the run's records when they were run at a larger cap).
        wall_s: seconds this run took (resumed episodes cost nothing).
        cap_records, cap_summaries: extra cap -> the same two mappings at that cap.
    """

    plan: EvalPlan
    summaries: dict[tuple[str, str], Summary] = field(default_factory=dict)
    deltas: dict[tuple[str, str], DeltaEstimate] = field(default_factory=dict)
    bounds: dict[tuple[str, str], BoundCheck] = field(default_factory=dict)
    records: dict[tuple[str, str], list[EpisodeRecord]] = field(default_factory=dict)
    wall_s: float = 0.0
    cap_records: dict[int, dict[tuple[str, str], list[EpisodeRecord]]] = field(default_factory=dict)
    cap_summaries: dict[int, dict[tuple[str, str], Summary]] = field(default_factory=dict)

    def records_at(self, cap: int) -> dict[tuple[str, str], list[EpisodeRecord]]:
        """(policy label, condition name) -> the records at step cap ``cap`` (one of the plan's caps)."""
        if cap == self.plan.max_steps:
            return self.records
        if cap not in self.cap_records:
            raise KeyError(f"step cap {cap} is not one of this evaluation's caps {list(self.plan.caps)}")
        return self.cap_records[cap]

    def summaries_at(self, cap: int) -> dict[tuple[str, str], Summary]:
        """(policy label, condition name) -> the Summary at step cap ``cap`` (one of the plan's caps)."""
        if cap == self.plan.max_steps:
            return self.summaries
        if cap not in self.cap_summaries:
            raise KeyError(f"step cap {cap} is not one of this evaluation's caps {list(self.plan.caps)}")
        return self.cap_summaries[cap]


def executor_label(policy: PolicySpec) -> str:
    """The executor part of ``policy``'s label (``analytic[variant=sample]``)."""
    return format_component(policy.executor, policy.executor_config)


def analyse(plan: EvalPlan, records: Sequence[EpisodeRecord]) -> EvalResult:
    """Summaries, Delta estimates and bound checks from the records of ``plan``'s jobs (run at
    ``plan.run_cap``, or at ``plan.max_steps``): every figure at ``plan.max_steps``, and
    completion and the rest at each extra cap, each record cut to the cap it is counted at
    (:meth:`~unveiler.core.records.EpisodeRecord.at_cap`; a record run at a smaller cap than
    one asked for raises ValueError)."""
    result = EvalResult(plan)
    for cap in plan.caps:
        grouped = result.records if cap == plan.max_steps else result.cap_records.setdefault(cap, {})
        for record in records:
            key = (str(record.info.get("policy")), str(record.info.get("condition")))
            grouped.setdefault(key, []).append(record.at_cap(cap))
        summaries = result.summaries if cap == plan.max_steps else result.cap_summaries.setdefault(cap, {})
        for policy in plan.all_policies():
            for condition in plan.conditions:
                summaries[(policy.label, condition.name)] = summarise(grouped.get((policy.label, condition.name), []))
    if not plan.decomposition:
        return result
    for executor in plan.executors():
        oracle = oracle_policy(executor, plan.fallback)
        for condition in plan.conditions:
            by_rate: dict[float, Any] = {0.0: result.records.get((oracle.label, condition.name), [])}
            for rate in plan.delta_rates:
                by_rate[rate] = result.records.get((noisy_policy(executor, rate, plan.fallback).label, condition.name), [])
            try:
                result.deltas[(executor_label(executor), condition.name)] = estimate_delta(by_rate)
            except ValueError:
                continue
    for policy in plan.policies:
        oracle = oracle_policy(policy, plan.fallback)
        for condition in plan.conditions:
            delta = result.deltas.get((executor_label(policy), condition.name))
            if delta is None:
                continue
            result.bounds[(policy.label, condition.name)] = check_bound(
                result.summaries[(policy.label, condition.name)], result.summaries[(oracle.label, condition.name)], delta, plan.max_steps
            )
    return result


def evaluate(plan: EvalPlan, out: str | Path, workers: int = 1, backend: str = "local", progress: bool = True, keep_errors: bool = False) -> EvalResult:
    """Check ``plan`` (:meth:`EvalPlan.check`: a configuration error raises here, before any
    episode, and writes nothing), then run (or resume) every job of it under ``out`` and
    analyse the records. ``keep_errors``: take stored error records as finished
    (:func:`~unveiler.eval.rollouts.run_jobs`); by default their episodes run again."""
    import time

    start = time.perf_counter()
    plan.check()
    records = run_jobs(plan.jobs(Path(out)), workers=workers, progress=progress, backend=backend, keep_errors=keep_errors)
    result = analyse(plan, records)
    result.wall_s = time.perf_counter() - start
    return result
