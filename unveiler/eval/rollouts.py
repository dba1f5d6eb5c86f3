"""Run policies over scene case files in worker processes, resumably.

Each job is one (policy, case file) pair; its episode record is appended to the job's episode
store (:class:`~unveiler.core.episode_store.EpisodeStore`, one compressed append-only file per
policy, ``out/episodes/<policy>.jsonl.gz`` in an evaluation). A job whose record the store
already holds is not run again, so an interrupted run resumes where it stopped; a record counts
for a job only when its episode id, case file, condition, step cap, executor fallback and
gripper are the job's. Only this (the parent) process writes, holding each store's writer lock
for the run (a second run on the same stores is refused): workers send their records back, and
each is on disk before the next arrives. A store is compacted to one gzip member once it holds every record its
jobs need (a record superseded by a rerun of its job is dropped then).

A stored record counts only when it is valid (its schema and types,
:meth:`~unveiler.core.records.EpisodeRecord.from_dict`) and agrees with its job
(:func:`record_problem`: episode id, policy label, case file name and sha256, condition, seed,
step cap, fallback, gripper, mask source and segmenter weights); an invalid line or a mismatching record is moved to
``<store>.rejected.jsonl.gz`` beside the store and its episode runs again. An error record (a
fault during the episode) is run again too unless ``keep_errors``. :class:`RunSummary` counts
what ran again and why; :func:`run_jobs` prints it and returns it with the records.

Every worker process owns one simulator (a ``ClutterEnv``) for its lifetime, built in its own
scope with the jobs' gripper (:func:`unveiler.sim.pool.simulator_pool`; jobs of several grippers
run one gripper after the other); the step cap of each episode is passed to ``reset``. A job that fails, or a worker that dies, costs that job an error record and nothing else.
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from collections import Counter, deque
from collections.abc import Callable, Hashable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from unveiler.core.episode_store import STORE_SUFFIX, EpisodeStore
from unveiler.core.geometry import gripper_for
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord, RecordError
from unveiler.core.runner import DEFAULT_MAX_STEPS, run_episode
from unveiler.perception.segmentation import check_mask_source, mask_source_settings, mask_source_weights

if TYPE_CHECKING:
    from unveiler.sim.env import ClutterEnv


@dataclass(frozen=True)
class Job:
    """One episode to run: a policy on a case file with the gripper preset ``gripper`` (a name of
    :data:`unveiler.core.geometry.GRIPPERS`), its record appended to the episode store file
    ``store`` (see :func:`store_path`)."""

    policy: PolicySpec
    case: Path
    store: Path
    max_steps: int = DEFAULT_MAX_STEPS
    info: dict[str, Any] = field(default_factory=dict)
    gripper: str = "compact"
    masks: str = "true"
    """Where the observations' masks come from (``ClutterEnv(masks=)``: ``"true"``, the
    simulator's; a segmenter name: perception in the loop); part of :attr:`key`."""
    outcomes: str | None = None
    """A folder where :func:`play_job` also writes the episode's executed push-grasps as an
    outcome shard (``episode-<case stem>.npz``, :mod:`unveiler.training.outcomes`); not part
    of the job's :attr:`key`: a record counts for the job whether or not a shard was written."""

    def __post_init__(self) -> None:
        gripper_for(self.gripper)  # an unknown name fails here, naming the known ones
        check_mask_source(self.masks)

    @property
    def episode_id(self) -> str:
        return f"{self.policy.label}/{self.case.stem}"

    @property
    def key(self) -> tuple[Hashable, ...]:
        """What a stored record must match to count as this job's (:func:`record_key`)."""
        return (
            self.episode_id,
            self.case.name,
            self.info.get("condition"),
            self.max_steps,
            self.policy.fallback,
            self.gripper,
            self.masks,
            mask_source_weights(self.masks),
            _settings_key(mask_source_settings(self.masks)),
        )

    @property
    def meta(self) -> dict[str, Any]:
        """The ``info`` of this job's record: the policy label, its executor fallback, the case
        file name, the job's own ``info`` (e.g. the condition), the gripper's name, the mask
        source, for a learned segmenter's masks the sha256 of its weights, and for any
        segmenter's masks its post-processing and the target matcher's settings."""
        meta = {
            "policy": self.policy.label,
            "fallback": self.policy.fallback,
            "case": self.case.name,
            **self.info,
            "gripper": self.gripper,
            "masks": self.masks,
        }
        weights = mask_source_weights(self.masks)
        if weights is not None:
            meta["segmenter_sha256"] = weights
        perception = mask_source_settings(self.masks)
        if perception is not None:
            meta["perception"] = perception
        return meta


def _settings_key(settings: dict[str, Any] | None) -> str | None:
    """A hashable, order-free form of a settings dict (None stays None)."""
    return None if settings is None else json.dumps(settings, sort_keys=True)


def record_key(record: EpisodeRecord) -> tuple[Hashable, ...]:
    """The :attr:`Job.key` of the job that produced ``record``: its episode id, case file name,
    condition, step cap, executor fallback and gripper (so neither another case's record nor one
    run under another cap, with the fallback on where the job has it off, or with another
    gripper, mask source, segmenter weights or segmenter and matcher settings, is taken for a job). A record without a gripper (written before there
    were several) was played with the compact one, one without a mask source with the
    simulator's masks."""
    return (
        record.episode_id,
        record.info.get("case"),
        record.info.get("condition"),
        record.max_steps,
        record.info.get("fallback"),
        record.info.get("gripper", "compact"),
        record.info.get("masks", "true"),
        record.info.get("segmenter_sha256"),
        _settings_key(record.info.get("perception")),
    )


PERCEPTION_FIELDS = 2
"""The last fields of :func:`record_key`: the segmenter's weights and the perception settings."""


def prune_superseded(path: str | os.PathLike[str], dry_run: bool = False) -> tuple[int, int]:
    """Drop from one episode store the records that a later record of the same job under other
    segmenter weights or perception settings supersedes (:func:`record_key` without its last
    :data:`PERCEPTION_FIELDS` fields): after a segmenter or matcher default changed and a run
    played every episode again, the store holds both, and only the last is read
    (``compare-runs``, ``benchmark-report``). Records of other cases, caps, grippers or mask
    sources are kept. Returns (kept, dropped); ``dry_run`` counts without writing."""
    store = EpisodeStore(path)
    with store.writing():
        records = store.scan(strict=True).records
        jobs = [record_key(r)[:-PERCEPTION_FIELDS] for r in records]
        last = {job: i for i, job in enumerate(jobs)}
        kept = [r for i, (r, job) in enumerate(zip(records, jobs)) if last[job] == i]
        if len(kept) < len(records) and not dry_run:
            store.rewrite(kept)
    return len(kept), len(records) - len(kept)


def case_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 (hex) of a case file's bytes: kept in a record's ``info["case_sha256"]``, so a
    record is only taken for the case file it was played on."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def record_problem(job: Job, record: EpisodeRecord, case_hash: str | None) -> str | None:
    """Why ``record`` cannot be ``job``'s record, or None when it can: its episode id, policy
    label, case file name, condition, step cap, fallback, gripper or seed differ from the job's,
    or its ``info["case_sha256"]`` differs from ``case_hash`` (the job's case file now; None: the
    file cannot be read). A record without a case hash (written before they were kept) is taken
    on the other fields; one without a gripper (written before there were several) was played
    with the compact one."""
    meta = job.meta
    expected: tuple[tuple[str, Any, Any], ...] = (
        ("episode_id", job.episode_id, record.episode_id),
        ("policy", meta["policy"], record.info.get("policy")),
        ("case", meta["case"], record.info.get("case")),
        ("condition", meta.get("condition"), record.info.get("condition")),
        ("max_steps", job.max_steps, record.max_steps),
        ("fallback", job.policy.fallback, record.info.get("fallback")),
        ("gripper", job.gripper, record.info.get("gripper", "compact")),
        ("masks", job.masks, record.info.get("masks", "true")),
        ("segmenter_sha256", mask_source_weights(job.masks), record.info.get("segmenter_sha256")),
        ("perception", meta.get("perception"), record.info.get("perception")),
        ("seed", None, record.seed),
    )
    for name, want, got in expected:
        if want != got:
            return f"{name} {got!r} is not the job's {want!r}"
    stored = record.info.get("case_sha256")
    if stored is not None and stored != case_hash:
        return f"case_sha256 {stored!r} is not that of {job.case} now ({case_hash!r})"
    return None


def store_path(folder: str | os.PathLike[str], policy: PolicySpec) -> Path:
    """The episode store of ``policy`` in ``folder``: ``folder/<policy path name>.jsonl.gz``
    (:attr:`~unveiler.core.policy_spec.PolicySpec.path_name`: one safe file name, so the store
    lies in ``folder`` whatever the label holds)."""
    return Path(folder) / f"{policy.path_name}{STORE_SUFFIX}"


def _new_env(gripper: str = "compact", masks: str = "true") -> ClutterEnv:
    from unveiler.sim.env import ClutterEnv

    return ClutterEnv(gripper=gripper_for(gripper), masks=masks)


def play_job(job: Job, env: ClutterEnv, on_step: Callable[..., None] | None = None) -> EpisodeRecord:
    """Run one job on ``env`` (under the job's step cap) and return its record, the sha256 of
    the case file it played in ``info["case_sha256"]``; writes nothing. A ValueError when
    ``env``'s gripper is not the job's (its episode would be played with another hand)."""
    spec = getattr(env, "gripper_spec", None)
    if spec is not None and spec != gripper_for(job.gripper):
        raise ValueError(f"{job.episode_id} is played with the {job.gripper} gripper, but the simulator has {spec}")
    source = getattr(env, "mask_source", "true")
    if source != job.masks:
        raise ValueError(f"{job.episode_id} is played with masks from {job.masks!r}, but the simulator's come from {source!r}")
    policy = job.policy.build(env)
    meta = dict(job.meta)
    try:
        meta["case_sha256"] = case_sha256(job.case)
    except OSError:
        pass  # the episode's reset reports the unreadable case
    if job.outcomes is None:
        return run_episode(
            policy, env, job.max_steps, options={"case": job.case, "max_steps": job.max_steps}, episode_id=job.episode_id, info=meta, on_step=on_step
        )
    from unveiler.training.demonstrations import save_shard
    from unveiler.training.outcomes import pack_attempt

    attempts: list[dict[str, Any]] = []

    def keep(obs: Any, decision: Any, step: Any) -> None:
        packed = pack_attempt(obs, decision, step)
        if packed is not None:
            attempts.append(packed)
        if on_step is not None:
            on_step(obs, decision, step)

    record = run_episode(policy, env, job.max_steps, options={"case": job.case, "max_steps": job.max_steps}, episode_id=job.episode_id, info=meta, on_step=keep)
    folder = Path(job.outcomes)
    folder.mkdir(parents=True, exist_ok=True)
    scene = case_scene_id(job.case)
    shard_meta = {"seed": scene, "case": job.case.name, "policy": job.policy.label, "gripper": job.gripper, "kept": len(attempts), "steps": record.n_steps}
    save_shard(folder / f"episode-{scene}.npz", attempts, shard_meta)
    return record


def case_scene_id(case: Path) -> int:
    """A number naming the scene of case file ``case`` for outcome shards (they are split into
    training and validation by it): the seed in a shipped case's name (``case-<seed>.json``),
    else the CRC-32 of the file name."""
    tail = case.stem.rsplit("-", 1)[-1]
    return int(tail) if tail.isdigit() else zlib.crc32(case.name.encode("utf-8"))


def _failed(job: Job, error: str) -> EpisodeRecord:
    """The record of a job that produced none (an exception outside the episode, a dead worker)."""
    return EpisodeRecord(job.episode_id, None, job.max_steps, (), error=error, info=job.meta)


def load_finished(job: Job) -> EpisodeRecord | None:
    """The job's record when its store holds a valid one that agrees with the job
    (:func:`record_problem`; the last appended, if several match), else None. Never raises on a
    damaged record or store: an unreadable store, or one with invalid lines, reads as what is
    valid in it (nothing for a folder at its path)."""
    try:
        records = EpisodeStore(job.store).scan(strict=False).records
    except RecordError:
        return None
    try:
        case_hash: str | None = case_sha256(job.case)
    except OSError:
        case_hash = None
    found = [r for r in records if record_key(r) == job.key and record_problem(job, r, case_hash) is None]
    return found[-1] if found else None


@dataclass
class RunSummary:
    """What a run found in its stores and what it ran again, and why.

    Attributes:
        jobs: distinct jobs of the run.
        resumed: jobs whose stored record was taken (not run again).
        rerun: jobs run, by reason: ``"no record"`` (never run, cut off, or its line was
            invalid), ``"error record"`` (a fault during the episode, without ``keep_errors``),
            ``"mismatching record"`` (:func:`record_problem`).
        invalid_lines: lines of the stores that were not valid records, moved aside.
        set_aside: the files the invalid and mismatching lines were moved to.
        notes: one line per store-level repair (a cut-off append dropped, a folder moved away).
    """

    jobs: int = 0
    resumed: int = 0
    rerun: Counter[str] = field(default_factory=Counter)
    invalid_lines: int = 0
    set_aside: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def line(self) -> str:
        """The summary as one line, e.g. ``4 episodes: 1 resumed, 3 run (2 no record, 1 error record)``."""
        reasons = ", ".join(f"{n} {why}" for why, n in sorted(self.rerun.items()) if n)
        text = f"{self.jobs} episodes: {self.resumed} resumed, {sum(self.rerun.values())} run" + (f" ({reasons})" if reasons else "")
        if self.invalid_lines:
            text += f"; {self.invalid_lines} invalid stored lines"
        if self.set_aside:
            text += f"; set aside in {', '.join(str(p) for p in self.set_aside)}"
        return text


class RunRecords(list[EpisodeRecord]):
    """The records :func:`run_jobs` returns (a list, in job order), with the run's
    :class:`RunSummary` as ``summary``."""

    def __init__(self, records: Sequence[EpisodeRecord], summary: RunSummary) -> None:
        super().__init__(records)
        self.summary = summary


def _unique_beside(path: Path, suffix: str) -> Path:
    """``path`` with ``suffix`` appended to its name, numbered when that name is taken."""
    candidate, number = path.with_name(path.name + suffix), 1
    while candidate.exists():
        candidate, number = path.with_name(f"{path.name}{suffix}-{number}"), number + 1
    return candidate


class RunStores:
    """The episode stores of a run: what they hold already, and the run's writes to them.

    Opening one takes every store's writer lock for the run's life
    (:meth:`~unveiler.core.episode_store.EpisodeStore.writing`; a store another run is writing
    raises :class:`~unveiler.core.episode_store.StoreBusyError` before anything runs); use it as a
    context manager, the locks go on leaving it. ``finished`` maps a job key to its stored record.
    A store whose jobs all have records is compacted (one gzip member, the records in job order)
    when it has more than one member.

    Every stored record is checked (module docstring): invalid lines and records that claim a
    job's key but disagree with it are moved to the store's ``.rejected.jsonl.gz`` file and the
    store rewritten without them; error records are not taken unless ``keep_errors``. A folder at
    a store's path is renamed ``<name>.rejected-folder`` (reported). ``summary`` says what was
    found (:class:`RunSummary`).
    """

    def __init__(self, jobs: Sequence[Job], progress: bool, keep_errors: bool = False) -> None:
        self.stores = {path: EpisodeStore(path) for path in dict.fromkeys(j.store for j in jobs)}
        self.position = {j.key: i for i, j in reversed(list(enumerate(jobs)))}
        self.finished: dict[Hashable, EpisodeRecord] = {}
        self.summary = RunSummary(jobs=len(self.position))
        self._locks = ExitStack()
        try:
            for store in self.stores.values():
                self._locks.enter_context(store.writing())
            members: dict[Path, int] = {}
            why: dict[Hashable, str] = {}
            hashes: dict[Path, str | None] = {}
            for path, store in self.stores.items():
                if path.is_dir():
                    moved = _unique_beside(path, ".rejected-folder")
                    path.rename(moved)
                    self.summary.notes.append(f"{path} was a folder, not an episode store: moved to {moved}")
                contents = store.scan(strict=False)
                if contents.dropped_bytes:
                    self.summary.notes.append(f"{path}: {contents.dropped_bytes} bytes of an interrupted write are dropped (their episodes run again)")
                mine = {j.key: j for j in jobs if j.store == path}
                kept: list[EpisodeRecord] = []
                aside = [line.line for line in contents.rejected]
                by_key: dict[Hashable, EpisodeRecord] = {}
                for record in contents.records:
                    job = mine.get(record_key(record))
                    if job is not None:
                        if job.case not in hashes:
                            try:
                                hashes[job.case] = case_sha256(job.case)
                            except OSError:
                                hashes[job.case] = None
                        problem = record_problem(job, record, hashes[job.case])
                        if problem is not None:
                            aside.append(record.to_json().encode("utf-8"))
                            why[job.key] = "mismatching record"
                            self.summary.notes.append(f"{path}: the record of {job.episode_id} is set aside: {problem}")
                            continue
                        by_key[job.key] = record
                    kept.append(record)
                self.summary.invalid_lines += len(contents.rejected)
                self.summary.notes += [line.reason for line in contents.rejected]
                if aside:
                    self.summary.set_aside.append(store.set_aside(aside))
                    store.rewrite(kept)
                members[path] = 1 if aside else contents.members
                for key, record in by_key.items():
                    if record.error is not None and not keep_errors:
                        why[key] = "error record"
                    else:
                        self.finished[key] = record
            todo = [jobs[i] for i in self.position.values() if jobs[i].key not in self.finished]
            self.summary.resumed = self.summary.jobs - len(todo)
            self.summary.rerun.update(why.get(j.key, "no record") for j in todo)
            if progress:
                for note in self.summary.notes:
                    tqdm.write(note)
            self.remaining = Counter(job.store for job in todo)
            for path, store in self.stores.items():
                if self.remaining[path] == 0 and members[path] > 1:
                    self._compact(store)
        except BaseException:
            self._locks.close()
            raise

    def __enter__(self) -> RunStores:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Release the stores' writer locks."""
        self._locks.close()

    def add(self, job: Job, record: EpisodeRecord) -> None:
        """Append ``record`` to its job's store (on disk when this returns)."""
        store = self.stores[job.store]
        store.append([record])
        self.finished[job.key] = record
        self.remaining[job.store] -= 1
        if self.remaining[job.store] == 0:
            self._compact(store)

    def _compact(self, store: EpisodeStore) -> None:
        """One gzip member: the records of no job of this run first, as they are, then the
        run's in job order; of a job's records only the one the run took (a rerun supersedes an
        error record) is kept. The run's records stay last because readers that take a case's
        last record (``compare-runs``, ``benchmark-report``) must read this run's, not those of
        other settings stored beside them (another segmenter's, another gripper's)."""
        kept: list[EpisodeRecord] = []
        seen: set[Hashable] = set()
        for record in store.scan(strict=False).records:
            key = record_key(record)
            if key not in self.finished:
                kept.append(record)
            elif key not in seen:
                seen.add(key)
                kept.append(self.finished[key])
        kept.sort(key=lambda r: self.position.get(record_key(r), -1))  # stable: the others keep their order
        store.rewrite(kept)


def _play_in_worker(env: ClutterEnv, job: Job) -> EpisodeRecord:
    return play_job(job, env)


BACKENDS = ("local", "ray")


class _RayEpisodes:
    """A Ray actor: one simulator (with the gripper preset ``gripper``) for its lifetime,
    playing the jobs it is given."""

    def __init__(self, gripper: str = "compact", masks: str = "true") -> None:
        from unveiler.sim.pool import one_torch_thread

        one_torch_thread()
        self.env = _new_env(gripper, masks)

    def play(self, job: Job) -> EpisodeRecord:
        return play_job(job, self.env)


def _run_on_ray(
    jobs: Sequence[Job], todo: Sequence[int], workers: int, finish: Callable[[int, EpisodeRecord], None], gripper: str = "compact", masks: str = "true"
) -> None:
    """Each worker a Ray actor (one CPU each) owning a simulator with the ``gripper`` preset
    (every job of ``todo`` is played with it), given one job at a time; the driver writes the
    records, so the workers need the package and the case files but not the output folder. Joins a running Ray instance (``ray.init(address=...)`` before calling, or
    RAY_ADDRESS), else starts a local one with ``workers`` CPUs and stops it afterwards."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("the ray backend needs Ray: pip install 'unveiler[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    try:
        actor_class = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_RayEpisodes)
        queue = deque(todo)
        pending: dict[Any, tuple[int, Any]] = {}

        def hand_out(actor: Any) -> None:
            if queue:
                i = queue.popleft()
                pending[actor.play.remote(jobs[i])] = (i, actor)

        for _ in range(min(max(1, workers), len(todo))):
            hand_out(actor_class.remote(gripper, masks))
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i, actor = pending.pop(ref)
            try:
                record = ray.get(ref)
            except ray.exceptions.RayActorError as exc:  # the actor's process died: a fresh one takes its place
                record, actor = (
                    _failed(jobs[i], f"the worker process died while running this episode ({type(exc).__name__})"),
                    actor_class.remote(gripper, masks),
                )
            except Exception as exc:  # noqa: BLE001 - a failed task costs its job only
                cause = getattr(exc, "cause", None) or exc
                record = _failed(jobs[i], f"{type(cause).__name__}: {cause}")
            finish(i, record)
            hand_out(actor)
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True, backend: str = "local", keep_errors: bool = False) -> RunRecords:
    """Run every job its store does not hold a valid, agreeing record for (module docstring);
    returns the records in job order (a job listed twice is run once), with the run's
    :class:`RunSummary` as ``.summary`` (printed with ``progress``).

    ``workers``: processes (1: this process); ``backend``: ``"local"`` (this process, or a pool
    of ``workers`` processes) or ``"ray"`` (Ray actors; the extra ``unveiler[ray]``); the jobs
    of each gripper preset and mask source (:attr:`Job.gripper`, :attr:`Job.masks`) run on
    simulators with them, one setting after the other;
    ``keep_errors``: take stored error records as finished instead of running their episodes
    again. Each record is appended to its store as soon as it is back, so an interrupt loses no
    finished episode."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    with RunStores(jobs, progress, keep_errors=keep_errors) as stores:
        summary = stores.summary
        if progress and (summary.resumed or summary.invalid_lines or set(summary.rerun) - {"no record"}):
            tqdm.write(summary.line())
        todo = [i for i in sorted(set(stores.position.values())) if jobs[i].key not in stores.finished]
        bar = tqdm(total=len(stores.position), initial=len(stores.position) - len(todo), desc="episodes", disable=not progress, unit="ep")

        def finish(i: int, record: EpisodeRecord) -> None:
            stores.add(jobs[i], record)
            bar.update()

        by_setting: dict[tuple[str, str], list[int]] = {}
        for i in todo:
            by_setting.setdefault((jobs[i].gripper, jobs[i].masks), []).append(i)
        try:
            for (gripper, masks), group in by_setting.items():
                if backend == "ray":
                    _run_on_ray(jobs, group, workers, finish, gripper, masks)
                    continue
                from unveiler.sim.pool import simulator_pool

                with simulator_pool(workers, gripper_for(gripper), masks) as pool:
                    for result in pool.results(_play_in_worker, [jobs[i] for i in group]):
                        i = group[result.index]
                        finish(i, result.value if result.value is not None else _failed(jobs[i], str(result.error)))
        finally:
            bar.close()
        return RunRecords([stores.finished[job.key] for job in jobs if job.key in stores.finished], stores.summary)


def case_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The case files of a folder, in seed order."""
    files = sorted(Path(folder).glob("case-*.json"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        raise FileNotFoundError(f"no case-*.json files in {folder}")
    return files
