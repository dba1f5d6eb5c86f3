"""Reading demonstration shards (numpy only, no torch): what the learners and the held-out
selection report (:mod:`unveiler.eval.selection`) both use.

A collection folder (:mod:`unveiler.training.demonstrations` writes it) holds one
``episode-<seed>.npz`` per episode: fixed-size arrays stacked over the kept steps, the
variable-size ones (masks, target reference crops, teacher probabilities, acceptable sets)
concatenated with offsets, and a JSON ``meta`` entry (seed, occlusion level, counts).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.types import Observation

DEMONSTRATION_SOURCES = ("teacher", "learner")
"""``Demonstration.explore`` of the rows of ``unveiler collect`` shards (teacher demonstrations,
DAgger labels): selection labels, unlike exploration outcomes."""


@dataclass(frozen=True)
class Demonstration:
    """One kept step, as the learners read it.

    Attributes:
        heightmap: (H, W) float32, metres above the table.
        masks: (N, H, W) bool, the visible objects.
        target_reference: (h, w) float32 top-down depth crop of the target.
        target_prior_px: (2,) float32 (row, col) of the target prior.
        target_index: the target's mask, None when it is hidden.
        label: the teacher's chosen object; teacher_probs: (N,) its distribution.
        acceptable: (K,) int32, the oracle's acceptable set (empty when not labelled).
        grasp_pixel: (2,) int32 (row, col), grasp_bin: rotation bin, grasp_aperture: metres,
            the executed (or, for DAgger, the teacher's) push-grasp.
        outcome: the step's outcome value, or ``"dagger"``.
        seed: the episode seed; step: the step index in the episode.
        result: what the executed push-grasp did (:data:`unveiler.training.outcomes.RESULTS`);
            in a demonstration shard (success-filtered) ``"lifted_named"``, for DAgger labels
            (never executed) ``""``.
        grasped_mask: the mask index lifted, -1 for none (or unknown).
        explore: which part of the exploration policy chose the push-grasp (``"top"``,
            ``"sampled"``, ``"analytic"``; ``"policy"`` for an attempt recorded from another
            policy), ``"teacher"`` in a demonstration shard, ``"learner"`` for a DAgger label
            (:data:`DEMONSTRATION_SOURCES`).
    """

    heightmap: np.ndarray
    masks: np.ndarray
    target_reference: np.ndarray
    target_prior_px: np.ndarray
    target_index: int | None
    label: int
    teacher_probs: np.ndarray
    acceptable: np.ndarray
    grasp_pixel: np.ndarray
    grasp_bin: int
    grasp_aperture: float
    outcome: str
    seed: int
    step: int
    result: str = "lifted_named"
    grasped_mask: int = -1
    explore: str = "teacher"


def shard_meta(path: Path) -> dict[str, Any] | None:
    """The metadata of a finished shard, or None when it is missing or unreadable."""
    try:
        with np.load(path) as data:
            meta: dict[str, Any] = json.loads(str(data["meta"]))
            return meta
    except (OSError, ValueError, KeyError):
        return None


def iter_shard(path: str | os.PathLike[str]) -> Iterator[Demonstration]:
    """The demonstrations of one shard, in step order."""
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        if "label" not in data:
            return
        offsets = {k: data[f"{k}_offsets"] for k in ("masks", "teacher_probs", "acceptable")}
        ref_ends = np.cumsum([0] + [int(h * w) for h, w in data["reference_shapes"]])
        has_results = "result" in data
        for i in range(len(data["label"])):
            h, w = data["reference_shapes"][i]
            target = int(data["target_index"][i])
            outcome = str(data["outcome"][i])
            yield Demonstration(
                heightmap=data["heightmap"][i],
                masks=data["masks"][offsets["masks"][i] : offsets["masks"][i + 1]],
                target_reference=data["target_reference"][ref_ends[i] : ref_ends[i + 1]].reshape(h, w),
                target_prior_px=data["target_prior_px"][i],
                target_index=None if target < 0 else target,
                label=int(data["label"][i]),
                teacher_probs=data["teacher_probs"][offsets["teacher_probs"][i] : offsets["teacher_probs"][i + 1]],
                acceptable=data["acceptable"][offsets["acceptable"][i] : offsets["acceptable"][i + 1]],
                grasp_pixel=data["grasp_pixel"][i],
                grasp_bin=int(data["grasp_bin"][i]),
                grasp_aperture=float(data["grasp_aperture"][i]),
                outcome=outcome,
                seed=int(meta["seed"]),
                step=int(data["step"][i]),
                result=str(data["result"][i]) if has_results else ("" if outcome == "dagger" else "lifted_named"),
                grasped_mask=int(data["grasped_mask"][i]) if has_results else (int(data["label"][i]) if outcome != "dagger" else -1),
                explore=str(data["explore"][i]) if has_results else ("learner" if outcome == "dagger" else "teacher"),
            )


def load_demonstrations(folder: str | os.PathLike[str]) -> list[Demonstration]:
    """Every demonstration of a collection folder, in seed and step order."""
    paths = sorted(Path(folder).glob("episode-*.npz"), key=lambda p: int(p.stem.split("-")[1]))
    if not paths:
        raise FileNotFoundError(f"no episode-*.npz shards in {folder}")
    return [d for p in paths for d in iter_shard(p)]


def split_by_scene(demos: Sequence[Demonstration], val_fraction: float, seed: int) -> tuple[list[Demonstration], list[Demonstration]]:
    """Training and validation demonstrations with no episode (scene) in both: a share
    ``val_fraction`` of the episode seeds (at least one), drawn with ``seed``, is held out."""
    seeds = sorted({d.seed for d in demos})
    rng = np.random.default_rng(seed)
    held = set(rng.choice(seeds, size=max(1, round(val_fraction * len(seeds))), replace=False).tolist())
    return [d for d in demos if d.seed not in held], [d for d in demos if d.seed in held]


def as_observation(d: Demonstration) -> Observation:
    """The selector's input of a demonstration (heightmap, masks, reference, prior, target)."""
    row, col = d.target_prior_px
    return Observation(d.heightmap, d.masks, d.target_reference, (float(row), float(col)), d.target_index)
