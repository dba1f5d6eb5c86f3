"""Run policies over scene case files in worker processes, resumably.

Each job is one (policy, case file) pair and writes one episode record JSON (atomically). A
job whose record already exists is not run again, so an interrupted run resumes where it
stopped. Every worker process owns one simulator (a ``ClutterEnv``) for its lifetime; a job
that fails, or a worker that dies, costs that job an error record and nothing else.
"""

from __future__ import annotations

import concurrent.futures as futures
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from tqdm import tqdm

from unveiler.core.options import format_component, parse_component
from unveiler.core.policy import FactorisedPolicy
from unveiler.core.records import EpisodeRecord, RecordError
from unveiler.core.registry import make_executor, make_selector
from unveiler.core.runner import DEFAULT_MAX_STEPS, run_episode


PRIVILEGED_SELECTORS = ("oracle", "noisy")
"""Selectors built with the environment (they read the simulator's ground truth)."""


@dataclass(frozen=True)
class PolicySpec:
    """A selector + executor pair by registry name (picklable, built inside a worker).

    ``fallback`` is FactorisedPolicy's: try the next most probable object when the executor
    finds no push-grasp for the chosen one. The privileged selectors (``oracle``, ``noisy``)
    get the worker's env.
    """

    selector: str
    executor: str
    selector_config: dict[str, Any] = field(default_factory=dict)
    executor_config: dict[str, Any] = field(default_factory=dict)
    fallback: bool = True

    @property
    def label(self) -> str:
        return f"{format_component(self.selector, self.selector_config)}+{format_component(self.executor, self.executor_config)}"

    @classmethod
    def parse(cls, text: str, fallback: bool = True) -> "PolicySpec":
        """``selector+executor``, each optionally with constructor options in brackets:
        ``heuristic+analytic[variant=sample]``, ``sre+fcn[collision_check=false]``. Values
        are read as true/false, integers, numbers, else strings."""
        selector, sep, executor = text.partition("+")
        if not sep or not selector or not executor:
            raise ValueError(f"a policy is named selector+executor, e.g. 'heuristic+analytic', got {text!r}")
        selector, selector_config = parse_component(selector, text)
        executor, executor_config = parse_component(executor, text)
        return cls(selector, executor, selector_config, executor_config, fallback=fallback)

    def build(self, env) -> FactorisedPolicy:
        config = dict(self.selector_config)
        if self.selector in PRIVILEGED_SELECTORS:
            config["env"] = env
        return FactorisedPolicy(make_selector(self.selector, **config), make_executor(self.executor, **self.executor_config), fallback=self.fallback)


@dataclass(frozen=True)
class Job:
    """One episode to run: a policy on a case file, written to ``output``."""

    policy: PolicySpec
    case: Path
    output: Path
    max_steps: int = DEFAULT_MAX_STEPS
    info: dict[str, Any] = field(default_factory=dict)


def play_job(job: Job, on_step: Callable | None = None) -> EpisodeRecord:
    """Run one job in this process (one simulator per process) and return its record."""
    from unveiler.sim.env import process_env

    env = process_env()
    env.max_steps = job.max_steps
    policy = job.policy.build(env)
    meta = {"policy": job.policy.label, "fallback": job.policy.fallback, "case": job.case.name, **job.info}
    record = run_episode(
        policy, env, job.max_steps, options={"case": job.case}, episode_id=f"{job.policy.label}/{job.case.stem}", info=meta, on_step=on_step
    )
    return record


def run_job(job: Job, on_step: Callable | None = None) -> EpisodeRecord:
    """Run one job in this process and save its record."""
    record = play_job(job, on_step)
    record.save(job.output)
    return record


def _failed(job: Job, error: str) -> EpisodeRecord:
    record = EpisodeRecord(f"{job.policy.label}/{job.case.stem}", None, job.max_steps, (), error=error, info={"policy": job.policy.label, "case": job.case.name, **job.info})
    record.save(job.output)
    return record


def _one_thread_per_worker() -> None:
    """Worker processes already use every core between them: one torch thread each, so that
    learned components do not oversubscribe the CPU."""
    import torch

    torch.set_num_threads(1)


def _run_isolated(job: Job) -> EpisodeRecord:
    """Run one job alone in a fresh worker, so a job that kills its process is identified."""
    with futures.ProcessPoolExecutor(max_workers=1) as pool:
        try:
            return pool.submit(run_job, job).result()
        except futures.process.BrokenProcessPool:
            return _failed(job, "the worker process died during this episode")
        except Exception as exc:  # noqa: BLE001
            return _failed(job, f"{type(exc).__name__}: {exc}")


def load_finished(job: Job) -> EpisodeRecord | None:
    """The job's record when a previous run finished it (an unreadable file counts as not run)."""
    if not job.output.exists():
        return None
    try:
        return EpisodeRecord.load(job.output)
    except RecordError:
        return None


BACKENDS = ("local", "ray")


def _ray_task(job: Job) -> EpisodeRecord:
    _one_thread_per_worker()
    return play_job(job)


def _run_on_ray(jobs: Sequence[Job], todo: Sequence[int], records: list, workers: int, bar) -> None:
    """Each job a Ray task (one CPU each); the driver writes the records, so the workers need
    the package and the case files but not the output folder. Joins a running Ray instance
    (``ray.init(address=...)`` before calling, or RAY_ADDRESS), else starts a local one with
    ``workers`` CPUs and stops it afterwards."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("the ray backend needs Ray: pip install 'unveiler[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        pending = {task.remote(jobs[i]): i for i in todo}
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ref)
            try:
                records[i] = ray.get(ref)
                records[i].save(jobs[i].output)
            except Exception as exc:  # noqa: BLE001 - a failed task or a dead worker costs its job only
                records[i] = _failed(jobs[i], f"{type(exc).__name__}: {exc}")
            bar.update()
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True, backend: str = "local") -> list[EpisodeRecord]:
    """Run every job not already finished; returns the records in job order.

    ``backend``: ``"local"`` (this process, or a pool of ``workers`` processes) or ``"ray"``
    (Ray tasks; the extra ``unveiler[ray]``)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    records: list[EpisodeRecord | None] = [load_finished(j) for j in jobs]
    todo = [i for i, r in enumerate(records) if r is None]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="episodes", disable=not progress, unit="ep")
    if backend == "ray":
        _run_on_ray(jobs, todo, records, workers, bar)
    elif workers <= 1:
        for i in todo:
            try:
                records[i] = run_job(jobs[i])
            except Exception as exc:  # noqa: BLE001 - one failed job must not stop the rest
                records[i] = _failed(jobs[i], f"{type(exc).__name__}: {exc}")
            bar.update()
    else:
        with futures.ProcessPoolExecutor(max_workers=workers, initializer=_one_thread_per_worker) as pool:
            pending = {pool.submit(run_job, jobs[i]): i for i in todo}
            for future in futures.as_completed(pending):
                i = pending[future]
                try:
                    records[i] = future.result()
                except futures.process.BrokenProcessPool:
                    continue  # a worker died: its unfinished jobs are rerun one by one below
                except Exception as exc:  # noqa: BLE001
                    records[i] = _failed(jobs[i], f"{type(exc).__name__}: {exc}")
                bar.update()
        for i in (i for i in todo if records[i] is None):
            records[i] = _run_isolated(jobs[i])
            bar.update()
    bar.close()
    return [r for r in records if r is not None]


def case_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The case files of a folder, in seed order."""
    files = sorted(Path(folder).glob("case-*.json"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        raise FileNotFoundError(f"no case-*.json files in {folder}")
    return files
