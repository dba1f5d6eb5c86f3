"""Seeding helpers: every stochastic function takes an ``np.random.Generator`` (DESIGN section 3).

Episode seeds of the train, validation and evaluation splits come from disjoint integer ranges,
so no evaluation episode can replay a training scene, by construction rather than by chance.
"""

from __future__ import annotations

import random
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from unveiler.core.types import Observation

Split = Literal["train", "val", "eval"]

SPLIT_OFFSETS: dict[Split, int] = {"train": 0, "val": 1_000_000_000, "eval": 2_000_000_000}
"""First seed of each split; each split owns the next 10**9 integers."""

SPLIT_SIZE = 1_000_000_000


def make_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A Generator from an int seed (or the Generator itself). ``None`` is refused: results must
    be reproducible, so the caller picks the seed."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer or np.random.Generator, got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    return np.random.default_rng(int(seed))


def as_split(name: str) -> Split:
    """``name`` as a :data:`Split`, for a split that arrives as text (a flag, a config field);
    a ValueError lists the splits."""
    for split in SPLIT_OFFSETS:
        if name == split:
            return split
    raise ValueError(f"split must be one of {sorted(SPLIT_OFFSETS)}, got {name!r}")


def split_seed(split: Split, index: int) -> int:
    """Seed of episode ``index`` (0-based) of ``split``: disjoint across splits."""
    split = as_split(split)  # checked at run time too: a caller without type checking may pass any text
    if not 0 <= int(index) < SPLIT_SIZE:
        raise ValueError(f"episode index must be in [0, {SPLIT_SIZE}), got {index}")
    return SPLIT_OFFSETS[split] + int(index)


def split_of_seed(seed: int) -> str:
    """The split an episode seed belongs to."""
    for split, offset in SPLIT_OFFSETS.items():
        if offset <= seed < offset + SPLIT_SIZE:
            return split
    raise ValueError(f"seed {seed} belongs to no split (splits cover [0, {3 * SPLIT_SIZE}))")


def seed_everything(seed: int) -> None:
    """Seed Python's ``random`` and torch (when installed) for code we do not control.

    Project code never reads global random state; this is for third-party code and torch's
    weight initialisation in training scripts.
    """
    make_rng(seed)  # validates
    random.seed(seed)
    try:
        import torch
    except ImportError:
        return
    torch.manual_seed(seed)


@contextmanager
def torch_state_kept(threads: int | None = None) -> Iterator[None]:
    """A block that may seed torch's global random generator (weight initialisation, dropout)
    and, with ``threads``, runs torch on that many intra-op threads; on leaving it both are as
    they were. Library code that builds or trains networks runs inside one, so that what it
    draws depends on its own seed and the process's torch settings stay the caller's."""
    import torch

    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    previous = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        if threads is None:
            yield
            return
        torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(previous)


def observation_rng(seed: int, obs: Observation, *extra: int) -> np.random.Generator:
    """A Generator that depends only on ``seed``, the observation's heightmap and masks, and
    ``extra`` integers: a component drawing from it gives the same answer for the same state
    whatever ran before it (episode order, worker process)."""
    digest = zlib.crc32(obs.masks.tobytes(), zlib.crc32(obs.heightmap.tobytes()))
    return np.random.default_rng([int(seed), digest, *(int(e) for e in extra)])
