"""Run policies over scene case files in worker processes, resumably.

Each job is one (policy, case file) pair; its episode record is appended to the job's episode
store (:class:`~unveiler.core.episode_store.EpisodeStore`, one compressed append-only file per
policy, ``out/episodes/<policy>.jsonl.gz`` in an evaluation). A job whose record the store
already holds is not run again, so an interrupted run resumes where it stopped; a record counts
for a job only when its episode id, case file, condition, step cap and executor fallback are the
job's. Only this (the parent) process writes, holding each store's writer lock for the run (a
second run on the same stores is refused): workers send their records back, and each is on disk
before the next arrives. A store is compacted to one gzip member once it holds every record its
jobs need.

Every worker process owns one simulator (a ``ClutterEnv``) for its lifetime, built in its own
scope (:func:`unveiler.sim.pool.simulator_pool`); the step cap of each episode is passed to
``reset``. A job that fails, or a worker that dies, costs that job an error record and nothing else.
"""

from __future__ import annotations

import os
from collections import Counter, deque
from collections.abc import Callable, Hashable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from unveiler.core.episode_store import STORE_SUFFIX, EpisodeStore
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.core.runner import DEFAULT_MAX_STEPS, run_episode

if TYPE_CHECKING:
    from unveiler.sim.env import ClutterEnv


@dataclass(frozen=True)
class Job:
    """One episode to run: a policy on a case file, its record appended to the episode store
    file ``store`` (see :func:`store_path`)."""

    policy: PolicySpec
    case: Path
    store: Path
    max_steps: int = DEFAULT_MAX_STEPS
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def episode_id(self) -> str:
        return f"{self.policy.label}/{self.case.stem}"

    @property
    def key(self) -> tuple[Hashable, ...]:
        """What a stored record must match to count as this job's (:func:`record_key`)."""
        return (self.episode_id, self.case.name, self.info.get("condition"), self.max_steps, self.policy.fallback)

    @property
    def meta(self) -> dict[str, Any]:
        """The ``info`` of this job's record: the policy label, its executor fallback, the case
        file name, and the job's own ``info`` (e.g. the condition)."""
        return {"policy": self.policy.label, "fallback": self.policy.fallback, "case": self.case.name, **self.info}


def record_key(record: EpisodeRecord) -> tuple[Hashable, ...]:
    """The :attr:`Job.key` of the job that produced ``record``: its episode id, case file name,
    condition, step cap and executor fallback (so neither another case's record nor one run under
    another cap, or with the fallback on where the job has it off, is taken for a job)."""
    return (record.episode_id, record.info.get("case"), record.info.get("condition"), record.max_steps, record.info.get("fallback"))


def store_path(folder: str | os.PathLike[str], policy: PolicySpec) -> Path:
    """The episode store of ``policy`` in ``folder``: ``folder/<policy path name>.jsonl.gz``."""
    return Path(folder) / f"{policy.path_name}{STORE_SUFFIX}"


def _new_env() -> ClutterEnv:
    from unveiler.sim.env import ClutterEnv

    return ClutterEnv()


def play_job(job: Job, env: ClutterEnv, on_step: Callable[..., None] | None = None) -> EpisodeRecord:
    """Run one job on ``env`` (under the job's step cap) and return its record; writes nothing."""
    policy = job.policy.build(env)
    return run_episode(
        policy, env, job.max_steps, options={"case": job.case, "max_steps": job.max_steps}, episode_id=job.episode_id, info=job.meta, on_step=on_step
    )


def _failed(job: Job, error: str) -> EpisodeRecord:
    """The record of a job that produced none (an exception outside the episode, a dead worker)."""
    return EpisodeRecord(job.episode_id, None, job.max_steps, (), error=error, info=job.meta)


def load_finished(job: Job) -> EpisodeRecord | None:
    """The job's record when its store holds one (the last appended, if several match)."""
    return EpisodeStore(job.store).index(record_key).get(job.key)


class RunStores:
    """The episode stores of a run: what they hold already, and the run's writes to them.

    Opening one takes every store's writer lock for the run's life
    (:meth:`~unveiler.core.episode_store.EpisodeStore.writing`; a store another run is writing
    raises :class:`~unveiler.core.episode_store.StoreBusyError` before anything runs); use it as a
    context manager, the locks go on leaving it. ``finished`` maps a job key to its stored record.
    A store whose jobs all have records is compacted (one gzip member, the records in job order)
    when it has more than one member.
    """

    def __init__(self, jobs: Sequence[Job], progress: bool) -> None:
        self.stores = {path: EpisodeStore(path) for path in dict.fromkeys(j.store for j in jobs)}
        self.position = {j.key: i for i, j in reversed(list(enumerate(jobs)))}
        self.finished: dict[Hashable, EpisodeRecord] = {}
        self._locks = ExitStack()
        try:
            for store in self.stores.values():
                self._locks.enter_context(store.writing())
            members: dict[Path, int] = {}
            for path, store in self.stores.items():
                contents = store.scan()
                if contents.dropped_bytes and progress:
                    tqdm.write(f"{path}: {contents.dropped_bytes} bytes of an interrupted write are dropped (their episodes run again)")
                members[path] = contents.members
                by_key = {record_key(r): r for r in contents.records}
                self.finished.update({j.key: by_key[j.key] for j in jobs if j.store == path and j.key in by_key})
            self.remaining = Counter(jobs[i].store for i in self.position.values() if jobs[i].key not in self.finished)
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
        last = len(self.position)
        store.compact(order=lambda r: self.position.get(record_key(r), last))


def _play_in_worker(env: ClutterEnv, job: Job) -> EpisodeRecord:
    return play_job(job, env)


BACKENDS = ("local", "ray")


class _RayEpisodes:
    """A Ray actor: one simulator for its lifetime, playing the jobs it is given."""

    def __init__(self) -> None:
        from unveiler.sim.pool import one_torch_thread

        one_torch_thread()
        self.env = _new_env()

    def play(self, job: Job) -> EpisodeRecord:
        return play_job(job, self.env)


def _run_on_ray(jobs: Sequence[Job], todo: Sequence[int], workers: int, finish: Callable[[int, EpisodeRecord], None]) -> None:
    """Each worker a Ray actor (one CPU each) owning a simulator, given one job at a time; the
    driver writes the records, so the workers need the package and the case files but not the
    output folder. Joins a running Ray instance (``ray.init(address=...)`` before calling, or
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
            hand_out(actor_class.remote())
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i, actor = pending.pop(ref)
            try:
                record = ray.get(ref)
            except ray.exceptions.RayActorError as exc:  # the actor's process died: a fresh one takes its place
                record, actor = _failed(jobs[i], f"the worker process died while running this episode ({type(exc).__name__})"), actor_class.remote()
            except Exception as exc:  # noqa: BLE001 - a failed task costs its job only
                cause = getattr(exc, "cause", None) or exc
                record = _failed(jobs[i], f"{type(cause).__name__}: {cause}")
            finish(i, record)
            hand_out(actor)
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True, backend: str = "local") -> list[EpisodeRecord]:
    """Run every job its store does not hold a record for; returns the records in job order
    (a job listed twice is run once).

    ``workers``: processes (1: this process); ``backend``: ``"local"`` (this process, or a pool
    of ``workers`` processes) or ``"ray"`` (Ray actors; the extra ``unveiler[ray]``). Each record
    is appended to its store as soon as it is back, so an interrupt loses no finished episode."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    with RunStores(jobs, progress) as stores:
        todo = [i for i in sorted(set(stores.position.values())) if jobs[i].key not in stores.finished]
        bar = tqdm(total=len(stores.position), initial=len(stores.position) - len(todo), desc="episodes", disable=not progress, unit="ep")

        def finish(i: int, record: EpisodeRecord) -> None:
            stores.add(jobs[i], record)
            bar.update()

        try:
            if backend == "ray":
                _run_on_ray(jobs, todo, workers, finish)
            else:
                from unveiler.sim.pool import simulator_pool

                with simulator_pool(workers) as pool:
                    for result in pool.results(_play_in_worker, [jobs[i] for i in todo]):
                        i = todo[result.index]
                        finish(i, result.value if result.value is not None else _failed(jobs[i], str(result.error)))
        finally:
            bar.close()
        return [stores.finished[job.key] for job in jobs if job.key in stores.finished]


def case_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The case files of a folder, in seed order."""
    files = sorted(Path(folder).glob("case-*.json"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        raise FileNotFoundError(f"no case-*.json files in {folder}")
    return files
