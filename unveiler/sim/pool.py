"""Worker processes that each own one simulator for their lifetime: the pool behind evaluations
(:func:`unveiler.eval.rollouts.run_jobs`) and demonstration collection
(:func:`unveiler.training.demonstrations.collect`)."""

from __future__ import annotations

import functools

from unveiler.core.geometry import GripperSpec
from unveiler.core.workers import WorkerPool
from unveiler.perception.segmentation import check_mask_source
from unveiler.sim.env import ClutterEnv


def one_torch_thread() -> None:
    """A worker process's initializer: the workers already use every core between them, so each
    runs torch (a learned component) on one thread rather than oversubscribing the CPU."""
    import torch

    torch.set_num_threads(1)


def simulator_pool(workers: int, gripper: GripperSpec | None = None, masks: str = "true") -> WorkerPool[ClutterEnv]:
    """A :class:`~unveiler.core.workers.WorkerPool` whose tasks run as ``work(env, task)`` on a
    ``ClutterEnv`` built once per worker (and closed when the pool closes): ``workers`` processes
    with one torch thread each, or with ``workers <= 1`` this process on one simulator (its torch
    threads left as they are). Every env has the gripper ``gripper`` (default the compact
    ``GripperSpec()``; :data:`unveiler.core.geometry.GRIPPERS`) and takes its masks from
    ``masks`` (``ClutterEnv(masks=)``: the simulator's, or a segmenter's). The simulator is built at the
    first task, so a run with nothing left to do builds none."""
    if gripper is not None and not isinstance(gripper, GripperSpec):
        raise TypeError(f"simulator_pool gripper must be a GripperSpec or None, got {type(gripper).__name__}")
    check_mask_source(masks)
    processes = workers if workers > 1 else 0
    # A partial of the class pickles under every start method (the spec is a frozen dataclass).
    setup = functools.partial(ClutterEnv, gripper=gripper or GripperSpec(), masks=masks)
    return WorkerPool(setup, processes, initializer=one_torch_thread if processes else None, teardown=ClutterEnv.close)
