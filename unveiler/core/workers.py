"""Worker processes that each own a piece of state (a simulator) for their lifetime.

``WorkerPool(setup, processes)`` starts ``processes`` workers; each calls ``setup()`` once and
keeps what it returns (e.g. a ``ClutterEnv``) in its own scope, then runs tasks one at a time
as ``work(state, task)`` and sends the result back to the parent. Nothing is kept in module
globals. The parent hands a worker its next task only when the last one is back, so it knows
which task a worker was running when it died: that task gets an error result, a fresh worker
takes the slot when a task is left for it, and the other tasks go on. An exception in a task
is that task's error result.

With ``processes=0`` the tasks run in the calling process, on one state built there.

Results are yielded as tasks finish, so a caller can write each one before the next arrives.

Workers start from a fork server (``multiprocessing``'s ``forkserver`` method), not by forking
the caller: a process forked after torch ran a parallel operation inherits a thread pool whose
threads it does not have, and the child's first parallel operation deadlocks (measured: an
evaluation started from a test session that had run a decoder in-process hung in its worker).
The server is started once, clean, with torch, pybullet and the simulator imported but nothing
run (:func:`_context`), so each worker still starts in well under a second.
"""

from __future__ import annotations

import functools
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from types import TracebackType
from typing import Any, Generic, TypeVar


@functools.lru_cache(maxsize=1)
def _context() -> Any:
    """The ``forkserver`` start method (module docstring), its server preloading the heavy
    imports every worker needs, so that they are done once; where the platform has no fork
    server (Windows, macOS builds without it), ``spawn``."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["numpy", "torch", "pybullet", "unveiler.sim"])
    return context


S = TypeVar("S")
T = TypeVar("T")
R = TypeVar("R")

WORKER_DIED = "the worker process died while running this task"
_JOIN_S = 5.0  # how long a closing worker may take to finish before it is terminated


@dataclass(frozen=True)
class TaskResult(Generic[R]):
    """One finished task: ``value`` when it succeeded, else ``error`` (a one-line description).

    Attributes:
        index: the task's position in the sequence given to :meth:`WorkerPool.results`.
        value: what ``work`` returned (None on error).
        error: ``"ExceptionType: message"`` of the task's exception, :data:`WORKER_DIED` (with
            the exit code) when its process died, or None on success.
    """

    index: int
    value: R | None
    error: str | None = None


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _serve(connection: Connection, setup: Callable[[], Any], initializer: Callable[[], None] | None, teardown: Callable[[Any], None] | None) -> None:
    """A worker's life: build the state, answer ``(index, work, task)`` messages until ``None``
    or the parent goes away, then tear the state down."""
    if initializer is not None:
        initializer()
    state: Any = None
    setup_error: str | None = None
    try:
        state = setup()
    except Exception as exc:  # noqa: BLE001 - reported as every task's error, not a dead worker
        setup_error = f"worker setup failed: {_describe(exc)}"
    try:
        while True:
            try:
                message = connection.recv()
            except EOFError:
                return
            if message is None:
                return
            index, work, task = message
            reply: tuple[int, Any, str | None]
            if setup_error is not None:
                reply = (index, None, setup_error)
            else:
                try:
                    reply = (index, work(state, task), None)
                except Exception as exc:  # noqa: BLE001 - one failed task must not end the worker
                    reply = (index, None, _describe(exc))
            try:
                connection.send(reply)
            except OSError:
                return  # the parent is gone
            except Exception as exc:  # noqa: BLE001 - pickling fails before anything is written to the pipe
                connection.send((index, None, f"the task's result could not be sent back: {_describe(exc)}"))
    finally:
        if teardown is not None and setup_error is None:
            teardown(state)
        connection.close()


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, process: BaseProcess, connection: Connection) -> None:
        self.process = process
        self.connection = connection
        self.task: int | None = None  # index of the task it is running

    def stop(self, graceful: bool) -> None:
        if graceful and self.process.is_alive():
            try:
                self.connection.send(None)
            except OSError:
                pass
            self.process.join(_JOIN_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(_JOIN_S)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


class WorkerPool(Generic[S]):
    """Processes that each build ``setup()`` once and run tasks on it (see the module docstring).

    Args:
        setup: builds a worker's state, called once in each worker (a module-level function, so
            that it pickles under every start method). An exception here becomes the error of
            every task that worker is given.
        processes: worker processes; 0 runs the tasks in the calling process.
        initializer: called first in each worker process (not with ``processes=0``), e.g. to
            give each worker one torch thread.
        teardown: called with the state when a worker stops (e.g. ``ClutterEnv.close``).

    Use as a context manager (``with WorkerPool(...) as pool:``); the workers stop on exit and
    can be reused for several :meth:`results` calls before that.
    """

    def __init__(
        self,
        setup: Callable[[], S],
        processes: int,
        *,
        initializer: Callable[[], None] | None = None,
        teardown: Callable[[S], None] | None = None,
    ) -> None:
        if processes < 0:
            raise ValueError(f"processes must be >= 0, got {processes}")
        self.setup = setup
        self.processes = processes
        self.initializer = initializer
        self.teardown = teardown
        self._workers: list[_Worker] = []
        self._local: tuple[S | None, str | None] | None = None  # (state, setup error) with processes=0

    def __enter__(self) -> WorkerPool[S]:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def start(self) -> None:
        """Start every worker process now rather than at the first :meth:`results` call, e.g.
        before this process starts a torch thread pool that forked workers would inherit."""
        while len(self._workers) < self.processes:
            self._workers.append(self._start())

    def close(self) -> None:
        """Stop every worker (a worker still running a task is terminated) and tear down the
        in-process state."""
        workers, self._workers = self._workers, []
        for worker in workers:
            worker.stop(graceful=worker.task is None)
        if self._local is not None:
            state, error = self._local
            self._local = None
            if error is None and self.teardown is not None:
                self.teardown(state)  # type: ignore[arg-type]  # set by setup() when there was no error

    def results(self, work: Callable[[S, T], R], tasks: Sequence[T]) -> Iterator[TaskResult[R]]:
        """Run ``work(state, task)`` for every task; yields a :class:`TaskResult` per task as it
        finishes (in completion order). ``work`` must be a module-level function with workers.
        Stopping the iteration early terminates the workers still running tasks."""
        if self.processes == 0:
            yield from self._run_here(work, tasks)
        else:
            yield from self._run_in_workers(work, tasks)

    def _run_here(self, work: Callable[[S, T], R], tasks: Sequence[T]) -> Iterator[TaskResult[R]]:
        if not tasks:
            return  # nothing to run (e.g. a fully resumed run): no state is built for it
        if self._local is None:
            try:
                self._local = (self.setup(), None)
            except Exception as exc:  # noqa: BLE001
                self._local = (None, f"worker setup failed: {_describe(exc)}")
        state, setup_error = self._local
        for index, task in enumerate(tasks):
            if setup_error is not None:
                yield TaskResult(index, None, setup_error)
                continue
            try:
                value = work(state, task)  # type: ignore[arg-type]  # set by setup() when there was no error
            except Exception as exc:  # noqa: BLE001 - one failed task must not stop the rest
                yield TaskResult(index, None, _describe(exc))
                continue
            yield TaskResult(index, value)

    def _start(self) -> _Worker:
        context = _context()
        parent_end, child_end = context.Pipe()
        process = context.Process(target=_serve, args=(child_end, self.setup, self.initializer, self.teardown), name="unveiler-worker")
        process.start()
        child_end.close()  # the child holds the only copy: its death reads as end-of-file here
        return _Worker(process, parent_end)

    def _replace(self, worker: _Worker) -> _Worker:
        worker.stop(graceful=False)
        fresh = self._start()
        self._workers[self._workers.index(worker)] = fresh
        return fresh

    def _run_in_workers(self, work: Callable[[S, T], R], tasks: Sequence[T]) -> Iterator[TaskResult[R]]:
        queue = deque(range(len(tasks)))
        while len(self._workers) < min(self.processes, len(tasks)):
            self._workers.append(self._start())

        def hand_out(worker: _Worker) -> None:
            """Give ``worker`` the next task (a worker that cannot take it is replaced first)."""
            if not queue:
                return
            if not worker.process.is_alive():
                worker = self._replace(worker)
            index = queue.popleft()
            try:
                worker.connection.send((index, work, tasks[index]))
            except (BrokenPipeError, ConnectionResetError):
                queue.appendleft(index)
                hand_out(self._replace(worker))
                return
            worker.task = index

        try:
            for worker in list(self._workers):
                hand_out(worker)
            while True:
                busy = [(w, index) for w in self._workers if (index := w.task) is not None]
                if not busy:
                    return
                ready = set(wait([w.connection for w, _ in busy] + [w.process.sentinel for w, _ in busy]))
                for worker, index in busy:
                    if worker.connection not in ready and worker.process.sentinel not in ready:
                        continue
                    worker.task = None
                    try:
                        if not worker.connection.poll():
                            raise EOFError  # dead, and its pipe held open by some child of its own
                        got, value, error = worker.connection.recv()
                    except (EOFError, OSError):
                        worker.process.join(_JOIN_S)  # its pipe closed as it exited: reap it for the exit code
                        code = worker.process.exitcode
                        # Stopped, not replaced: hand_out starts a fresh one only if a task is left for it.
                        worker.stop(graceful=False)
                        yield TaskResult(index, None, f"{WORKER_DIED} (exit code {code})")
                    else:
                        yield TaskResult(got, value, error)
                    hand_out(worker)
        finally:
            # The caller stopped early or was interrupted: workers still running a task are
            # stopped (the next results() call starts fresh ones).
            for worker in [w for w in self._workers if w.task is not None]:
                worker.stop(graceful=False)
                self._workers.remove(worker)
