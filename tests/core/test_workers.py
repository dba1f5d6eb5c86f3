import os

import pytest

from unveiler.core.workers import WORKER_DIED, WorkerPool


class Counter:
    """A worker's state: counts the tasks it ran, so a test sees that it was built once."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.calls = 0


def count(state: Counter, task: str) -> tuple[int, int, str]:
    state.calls += 1
    if task == "raise":
        raise RuntimeError("bad task")
    if task == "die":
        os._exit(3)
    return state.pid, state.calls, task


def broken_setup() -> Counter:
    raise OSError("no simulator")


def run(pool, tasks):
    return sorted(pool.results(count, tasks), key=lambda r: r.index)


def test_each_worker_builds_its_state_once_and_keeps_it():
    tasks = [f"t{i}" for i in range(8)]
    with WorkerPool(Counter, 2) as pool:
        results = run(pool, tasks)
        assert [r.value[2] for r in results] == tasks and all(r.error is None for r in results)
        by_pid: dict[int, list[int]] = {}
        for r in results:
            by_pid.setdefault(r.value[0], []).append(r.value[1])
        assert len(by_pid) <= 2 and os.getpid() not in by_pid
        assert all(sorted(calls) == list(range(1, len(calls) + 1)) for calls in by_pid.values())
        again = run(pool, ["u"])  # the same workers serve a second batch
        assert again[0].value[0] in by_pid and again[0].value[1] > 1


def test_a_failed_task_and_a_dead_worker_cost_their_task_only():
    with WorkerPool(Counter, 2) as pool:
        results = run(pool, ["a", "raise", "b", "die", "c", "d"])
    assert results[1].error == "RuntimeError: bad task"
    assert results[3].error == f"{WORKER_DIED} (exit code 3)"
    assert [r.value[2] for i, r in enumerate(results) if i not in (1, 3)] == ["a", "b", "c", "d"]


def test_in_process_mode_runs_here_on_one_state():
    with WorkerPool(Counter, 0) as pool:
        results = run(pool, ["a", "raise", "b"])
    assert [r.value for r in results if r.error is None] == [(os.getpid(), 1, "a"), (os.getpid(), 3, "b")]
    assert results[1].error == "RuntimeError: bad task"


@pytest.mark.parametrize("processes", [0, 1])
def test_a_failed_setup_is_every_task_error(processes):
    with WorkerPool(broken_setup, processes) as pool:
        results = list(pool.results(count, ["a", "b"]))
    assert [r.error for r in results] == ["worker setup failed: OSError: no simulator"] * 2


def test_stopping_early_stops_the_busy_workers():
    with WorkerPool(Counter, 2) as pool:
        results = pool.results(count, ["a", "b", "c"])
        assert next(results).error is None
        results.close()  # the caller stops iterating: workers still on a task are stopped
        assert all(w.task is None and w.process.is_alive() for w in pool._workers) and len(pool._workers) <= 1
        assert [r.value[2] for r in run(pool, ["d", "e"])] == ["d", "e"]  # fresh workers take their place


class Built:
    """Counts the states built in this process (``processes=0``)."""

    count = 0

    def __init__(self) -> None:
        Built.count += 1


def test_no_state_is_built_without_tasks(monkeypatch):
    monkeypatch.setattr(Built, "count", 0)
    with WorkerPool(Built, 0) as pool:
        assert list(pool.results(count, [])) == [] and Built.count == 0  # e.g. a fully resumed run
    with WorkerPool(Counter, 2) as pool:
        assert list(pool.results(count, [])) == [] and pool._workers == []


def test_a_dead_worker_is_replaced_only_when_a_task_is_left_for_it():
    with WorkerPool(Counter, 1) as pool:
        (result,) = run(pool, ["die"])
        assert result.error == f"{WORKER_DIED} (exit code 3)"
        assert not any(w.process.is_alive() for w in pool._workers)  # no fresh worker started for nothing
        results = run(pool, ["a", "die", "b"])  # a fresh worker takes the slot for the next tasks
        assert results[0].value[2] == "a" and results[1].error is not None and results[2].value[2] == "b"
