"""Training of the learned segmenter (:mod:`unveiler.perception.learned_segmenter`) on the
rendered collections of :mod:`unveiler.sim.segmentation_data`.

Inputs are what a segmenter is given at run time
(:func:`~unveiler.perception.segmentation.segmentation_input`: sampling gaps filled, cells no
camera saw at the table's height and marked unknown); a gap takes the label of its nearest
observed cell (:func:`fill_label_gaps`). Targets per heightmap cell: foreground (an instance label is there, however small) and
boundary (an instance cell with a cell of another instance among its 8 neighbours: a band two
cells wide along each contact), and for a network with a core head the core
(:func:`core_target`), and for one with a vote head each cell's offset to its object's
centre (:func:`vote_target`). Loss: binary cross-entropy of the foreground over every cell plus
``boundary_weight`` times that of the boundary over the foreground cells (with
``boundary_pos_weight`` on its positives, which are rare), plus ``core_weight`` times that of
the core over every cell, plus ``vote_weight`` times the smooth L1 error of the votes over
the foreground cells. Batches are random ``crop`` x
``crop`` windows (the network is fully convolutional; a crop costs a third of the full map),
turned by a random multiple of 90 degrees and mirrored (the votes' offsets turned and
mirrored with them, :func:`turn_votes`); the colour is withheld from
``color_dropout`` of the examples so that the network also works from depth alone.

Validation: whole shards (whole scenes) are held out (``val_fraction``, the last shards), and
after each epoch the instances of the full validation heightmaps are scored against the true
masks (precision and recall at IoU 0.5, pooled); the epoch with the best F1 is kept as
``best.safetensors``. Every epoch also writes ``last.safetensors`` and ``state.pt`` (network,
optimiser, epoch, history), so a rerun resumes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from unveiler.core.records import atomic_path, write_text_atomic
from unveiler.core.seeding import torch_state_kept
from unveiler.nn.checkpoints import save_checkpoint, seeded_network
from unveiler.perception.learned_segmenter import KIND, SegmenterNetConfig, build_network, instances_from_maps, network_inputs
from unveiler.perception.segmentation import mask_precision_recall, segmentation_input
from unveiler.sim.segmentation_data import load_segmentation_data


@dataclass(frozen=True)
class SegmenterTrainConfig:
    """Settings of :func:`train_segmenter` (module docstring)."""

    epochs: int = field(default=20, metadata={"help": "passes over the training examples"})
    batch_size: int = field(default=32, metadata={"help": "crops per gradient step"})
    lr: float = field(default=2e-3, metadata={"help": "the one-cycle schedule's peak learning rate (AdamW)"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay"})
    crop: int = field(default=64, metadata={"help": "side of the random training crops, cells"})
    val_fraction: float = field(default=0.1, metadata={"help": "share of each collection's shards (whole scenes) held out for validation"})
    boundary_weight: float = field(default=1.0, metadata={"help": "weight of the boundary loss"})
    boundary_pos_weight: float = field(default=3.0, metadata={"help": "weight of the boundary loss's positive cells"})
    color_dropout: float = field(default=0.2, metadata={"help": "share of examples trained without colour"})
    core_weight: float = field(default=1.0, metadata={"help": "weight of the core loss (a network with a core head)"})
    vote_weight: float = field(default=1.0, metadata={"help": "weight of the vote loss (a network with a vote head)"})
    seed: int = field(default=0, metadata={"help": "seeds the initialisation, the batches and the crops"})
    threads: int = field(default=2, metadata={"help": "torch threads"})
    network: SegmenterNetConfig = field(default_factory=SegmenterNetConfig)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "crop", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"SegmenterTrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.val_fraction < 1 or not 0 <= self.color_dropout <= 1:
            raise ValueError(f"SegmenterTrainConfig: val_fraction must be in (0, 1) and color_dropout in [0, 1], got {self.val_fraction}, {self.color_dropout}")
        if self.lr <= 0 or self.boundary_weight < 0 or self.boundary_pos_weight <= 0 or self.core_weight < 0 or self.vote_weight < 0:
            raise ValueError("SegmenterTrainConfig: lr and boundary_pos_weight must be positive, boundary_weight, core_weight and vote_weight non-negative")


def boundary_target(labels: np.ndarray) -> np.ndarray:
    """(..., H, W) bool: instance cells (label > 0) with a cell of another instance among
    their 8 neighbours."""
    instances = np.clip(labels, 0, None)
    pad = [(0, 0)] * (labels.ndim - 2) + [(1, 1), (1, 1)]
    padded = np.pad(instances, pad, mode="edge")
    h, w = labels.shape[-2:]
    out = np.zeros(labels.shape, bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                neighbour = padded[..., 1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
                out |= (instances > 0) & (neighbour > 0) & (neighbour != instances)
    return out


CORE_DEPTH = 2.0
"""Cells (L2 distance) a core cell lies from any cell of another instance or of the table."""


def core_target(labels: np.ndarray) -> np.ndarray:
    """(..., H, W) bool: the cells of each instance (labels > 0) at least :data:`CORE_DEPTH`
    from any cell outside it (another instance, the table; the map's edge does not count), or,
    where an instance is nowhere that deep (a sliver one or two cells wide), its deepest
    cells: every instance has a core, and cores of touching instances never touch (a core
    cell lies at least one cell from the other instance's core)."""
    labels = np.asarray(labels)
    flat = labels.reshape(-1, *labels.shape[-2:])
    out = np.zeros(flat.shape, dtype=bool)
    for k, lab in enumerate(flat):
        for value in np.unique(lab[lab > 0]):
            inside = lab == value
            # Padded with the instance itself so that the map's edge is no outside cell.
            padded = np.pad(inside, 1, mode="edge").astype(np.uint8)
            depth = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
            out[k] |= inside & (depth >= min(CORE_DEPTH, float(depth[inside].max())) - 1e-6)
    return out.reshape(labels.shape)


def vote_target(labels: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """(3, H, W) float32 votes of an (H, W) label map over (H, W) heights in metres: in each
    instance's cells the offset to its centre, the mean of its cells' rows, columns (in cells)
    and heights (metres); 0 elsewhere. The centre of the cells the camera saw, not of the whole
    object: a network can only point at what it can infer from the cells it is given."""
    out = np.zeros((3, *labels.shape), np.float32)
    inside = labels > 0
    if not inside.any():
        return out
    _, index = np.unique(labels[inside], return_inverse=True)
    index = index.ravel()
    rows, cols = np.nonzero(inside)
    counts = np.bincount(index).astype(np.float64)
    for k, values in enumerate((rows, cols, heights[inside])):
        values = np.asarray(values, np.float64)
        mean = np.bincount(index, weights=values) / counts
        out[k][inside] = mean[index] - values
    return out


def turn_votes(votes: np.ndarray, turns: int, flip: bool) -> np.ndarray:
    """(3, H, W) votes of a map turned by ``np.rot90(..., turns, axes=(-2, -1))`` and then, with
    ``flip``, mirrored along its last axis: the maps moved with the cells and their offsets
    turned with them (a quarter turn takes a (row, column) offset (dr, dc) to (-dc, dr), the
    mirror to (dr, -dc)); the height offset does not change."""
    rows, cols, height = (np.rot90(v, turns) for v in votes)
    for _ in range(turns % 4):
        rows, cols = -cols, rows
    if flip:
        rows, cols, height = rows[:, ::-1], -cols[:, ::-1], height[:, ::-1]
    return np.stack([rows, cols, height]).astype(np.float32)


def true_masks(labels: np.ndarray) -> np.ndarray:
    """(K, H, W) bool masks of the instances 1..K of an (H, W) label map."""
    values = np.unique(labels[labels > 0])
    return labels[None] == values[:, None, None]


def fill_label_gaps(labels: np.ndarray, heightmap: np.ndarray, observed: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """(H, W) labels with each sampling gap (a cell without a point that is not unknown: the
    segmenter reads it filled, :func:`~unveiler.perception.segmentation.segmentation_input`)
    labelled as the cell its filled height came from, so the targets agree with the input:
    the gaps are grown one ring at a time from the observed cells, each reached gap taking the
    label of its tallest already-known 3 x 3 neighbour, as
    :func:`~unveiler.perception.heightmap.fill_unseen` takes its height (ties: the first of the
    neighbours in row-major order)."""
    gaps = ~observed & ~unknown
    if not gaps.any() or not observed.any():
        return labels
    h, w = labels.shape
    work = np.pad(np.where(observed, heightmap, -np.inf).astype(np.float32), 1, constant_values=-np.inf)
    out = np.pad(labels, 1)
    todo = np.pad(gaps, 1)
    offsets = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while todo.any():
        best_h = np.full((h, w), -np.inf, np.float32)
        best_l = np.zeros((h, w), labels.dtype)
        for dr, dc in offsets:
            heights = work[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
            better = heights > best_h
            best_h[better] = heights[better]
            best_l[better] = out[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w][better]
        reached = todo[1:-1, 1:-1] & np.isfinite(best_h)
        if not reached.any():
            break
        work[1:-1, 1:-1][reached] = best_h[reached]
        out[1:-1, 1:-1][reached] = best_l[reached]
        todo[1:-1, 1:-1] &= ~reached
    result: np.ndarray = out[1:-1, 1:-1]
    return result


def _inputs(data: dict[str, np.ndarray], index: np.ndarray, scale: float, no_color: np.ndarray) -> np.ndarray:
    return np.stack([network_inputs(data["heights"][i], None if drop else data["color"][i], ~data["unknown"][i], scale) for i, drop in zip(index, no_color)])


def _batch(
    data: dict[str, np.ndarray], index: np.ndarray, config: SegmenterTrainConfig, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Inputs (B, 6, c, c), probability targets (B, T, c, c) of random crops (foreground,
    boundary, and the core for a network with a core head) and, for a network with a vote
    head, their vote targets (B, 3, c, c), else None."""
    x = _inputs(data, index, config.network.height_scale, rng.random(len(index)) < config.color_dropout)
    targets = np.stack([data[name][index] for name in config.network.outputs], axis=1)
    # The network's vote maps are the offsets in units of VOTE_SCALE_PX cells and height_scale metres.
    votes = data["votes"][index] / config.network.vote_scale[None] if config.network.vote_head else None
    h, w = targets.shape[-2:]
    c = min(config.crop, h, w)
    xs, ts, vs = [], [], []
    for k in range(len(index)):
        r, q = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
        turns, flip = int(rng.integers(4)), bool(rng.random() < 0.5)
        parts = [x[k, :, r : r + c, q : q + c], targets[k, :, r : r + c, q : q + c]]
        parts = [np.rot90(p, turns, axes=(-2, -1)) for p in parts]
        if flip:
            parts = [p[..., ::-1] for p in parts]
        xs.append(parts[0])
        ts.append(parts[1])
        if votes is not None:
            vs.append(turn_votes(votes[k, :, r : r + c, q : q + c], turns, flip))
    vote_batch = torch.from_numpy(np.stack(vs)) if vs else None
    return torch.from_numpy(np.ascontiguousarray(np.stack(xs))), torch.from_numpy(np.stack(ts).astype(np.float32)), vote_batch


def _loss(logits: torch.Tensor, targets: torch.Tensor, config: SegmenterTrainConfig, votes: torch.Tensor | None = None) -> torch.Tensor:
    fg, bd = targets[:, 0], targets[:, 1]
    fg_loss = F.binary_cross_entropy_with_logits(logits[:, 0], fg)
    per_cell = F.binary_cross_entropy_with_logits(logits[:, 1], bd, pos_weight=torch.tensor(config.boundary_pos_weight), reduction="none")
    bd_loss = (per_cell * fg).sum() / fg.sum().clamp(min=1.0)
    loss = fg_loss + config.boundary_weight * bd_loss
    count = targets.shape[1]
    if count > 2:
        loss = loss + config.core_weight * F.binary_cross_entropy_with_logits(logits[:, 2], targets[:, 2])
    if votes is not None:
        # beta 0.05: quadratic only within a cell across (5 mm in height), so that errors of a
        # few cells, the ones that decide a merge, weigh as much as the probabilities' losses.
        error = F.smooth_l1_loss(logits[:, count : count + 3], votes, reduction="none", beta=0.05).sum(dim=1)
        loss = loss + config.vote_weight * (error * fg).sum() / fg.sum().clamp(min=1.0)
    return loss


def evaluate_instances(
    network: torch.nn.Module, data: dict[str, np.ndarray], index: Sequence[int], config: SegmenterNetConfig, batch: int = 64
) -> dict[str, float]:
    """Pooled precision, recall and F1 at IoU 0.5 on the full heightmaps ``index`` (colour
    given) of a network built with ``config``, with fixed post-processing (foreground 0.5,
    boundary 0.5, seeds of 3 cells, objects of 8; with a core head, its cores above 0.5 as the
    seeds; with a vote head, pieces merged at :data:`EPOCH_VOTE_MERGE`): the epochs are
    compared on the network alone; the shipped post-processing settings are chosen afterwards
    on the same held-out views."""
    network.eval()
    tp, predicted, true = 0, 0, 0
    index = list(index)
    count = len(config.outputs)
    with torch.inference_mode():
        for start in range(0, len(index), batch):
            chunk = np.array(index[start : start + batch])
            logits = network(torch.from_numpy(_inputs(data, chunk, config.height_scale, np.zeros(len(chunk), bool))))
            probs = torch.sigmoid(logits[:, :count]).numpy()
            raw_votes = logits[:, count:].numpy()
            for k, i in enumerate(chunk):
                known = ~data["unknown"][i]
                fg, bd = probs[k, 0] * known, np.where(known, probs[k, 1], 1.0)
                core = probs[k, 2] * known if count > 2 else None
                votes = raw_votes[k] * config.vote_scale if config.vote_head else None
                masks = instances_from_maps(
                    fg,
                    bd,
                    0.5,
                    0.5,
                    3,
                    8,
                    heights=data["heights"][i],
                    core=core,
                    votes=votes,
                    vote_merge_px=EPOCH_VOTE_MERGE[0],
                    vote_merge_m=EPOCH_VOTE_MERGE[1],
                )
                score = mask_precision_recall(masks, true_masks(data["labels"][i]))
                tp, predicted, true = tp + int(score["true_positives"]), predicted + int(score["predicted"]), true + int(score["true"])
    precision, recall = tp / max(predicted, 1), tp / max(true, 1)
    return {"precision": precision, "recall": recall, "f1": 2 * precision * recall / max(precision + recall, 1e-9)}


EPOCH_VOTE_MERGE = (3.0, 0.02)
"""The vote agreement (cells across, metres in height) with which :func:`evaluate_instances`
merges pieces while choosing the epoch: fixed (segmenter-6 chose its epoch with it), while
``LearnedSegmenter``'s default agreement is chosen afterwards on held-out views."""


def _split(data: dict[str, Any], folders: Sequence[Path], fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation example indices, holding out the last shards of each folder."""
    shard_of = data["shard"]
    held = set()
    for folder_index in np.unique(shard_of[:, 0]):
        shards = np.unique(shard_of[shard_of[:, 0] == folder_index, 1])
        count = max(1, int(round(len(shards) * fraction)))
        held |= {(int(folder_index), int(s)) for s in shards[-count:]}
    is_val = np.array([(int(a), int(b)) in held for a, b in shard_of])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def load_training_data(folders: Sequence[str | Path], held_out_only: float | None = None, votes: bool = False) -> dict[str, Any]:
    """The collections in ``folders`` concatenated, with the targets and each example's
    (folder, shard) in ``"shard"``; with ``held_out_only`` (a validation fraction), only the
    views :func:`train_segmenter` holds out with it (the inputs and targets of the rest are
    not computed); with ``votes``, the vote head's targets in ``"votes"`` too ((N, 3, H, W)
    float32, three times the heights' memory, so only when a vote head trains)."""
    parts: dict[str, list[np.ndarray]] = {}
    for f, folder in enumerate(folders):
        loaded = load_segmentation_data(folder)
        for key in ("heightmap", "color", "observed", "labels", "views"):
            parts.setdefault(key, []).append(loaded[key])
        parts.setdefault("shard", []).append(np.stack([np.full(len(loaded["labels"]), f), loaded["shard_index"]], 1))
    data: dict[str, Any] = {k: np.concatenate(v) for k, v in parts.items()}
    if held_out_only is not None:
        held = _split(data, [Path(f) for f in folders], held_out_only)[1]
        data = {k: v[held] for k, v in data.items()}
    # The network is trained on what a segmenter is given (segmentation_input): gaps filled,
    # unseen cells at the table's height, and targets that agree with that.
    heights, unknown = zip(*(segmentation_input(h.astype(np.float32), o) for h, o in zip(data["heightmap"], data["observed"])))
    data["heights"], data["unknown"] = np.stack(heights), np.stack(unknown)
    data["labels"] = np.stack(
        [fill_label_gaps(lab, h.astype(np.float32), o, u) for lab, h, o, u in zip(data["labels"], data["heightmap"], data["observed"], data["unknown"])]
    )
    data["foreground"] = data["labels"] != 0
    data["boundary"] = boundary_target(data["labels"])
    data["core"] = core_target(data["labels"])
    if votes:
        data["votes"] = np.stack([vote_target(lab, h) for lab, h in zip(data["labels"], data["heights"])])
    return data


def train_segmenter(folders: Sequence[str | Path], out: str | Path, config: SegmenterTrainConfig, command: str = "", progress: bool = True) -> dict[str, Any]:
    """Train (or resume) a segmenter in ``out`` on the collections in ``folders``; returns the
    history and the best epoch's validation scores."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [Path(f) for f in folders]
    data = load_training_data(paths, votes=config.network.vote_head)
    train_index, val_index = _split(data, paths, config.val_fraction)
    if len(train_index) == 0 or len(val_index) == 0:
        raise ValueError(f"segmenter training needs examples in both splits; got {len(train_index)} train, {len(val_index)} validation (more shards?)")
    # The torch threads do not change what is learned; anything else (the epochs set the
    # one-cycle schedule's length too) makes another run.
    settings = {"config": {k: v for k, v in json.loads(json.dumps(asdict(config))).items() if k != "threads"}, "data": [str(f) for f in paths]}
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(data, train_index, val_index, paths, out, config, settings, command, progress)
    finally:
        torch.set_num_threads(previous_threads)


LATER_SETTINGS = {"vote_weight": 1.0}
"""Training settings added after runs were written, with the value those runs trained with."""
LATER_NETWORK_SETTINGS = {"vote_head": False}
"""The same for the network's configuration."""


def _with_later_defaults(stored: dict[str, Any]) -> dict[str, Any]:
    """A run's stored settings with the settings added since filled in as it trained, so that
    a run written before them still resumes."""
    config = {**LATER_SETTINGS, **stored["config"]}
    config["network"] = {**LATER_NETWORK_SETTINGS, **config.get("network", {})}
    return {**stored, "config": config}


def _train(
    data: dict[str, Any],
    train_index: np.ndarray,
    val_index: np.ndarray,
    folders: Sequence[Path],
    out: Path,
    config: SegmenterTrainConfig,
    settings: dict[str, Any],
    command: str,
    progress: bool,
) -> dict[str, Any]:
    network = seeded_network(lambda: build_network(config.network), config.seed)
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(train_index) / config.batch_size)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.lr, total_steps=config.epochs * steps_per_epoch)
    history: list[dict[str, Any]] = []
    start_epoch, best_f1 = 0, -1.0
    state_path = out / "state.pt"
    if state_path.exists():
        state = torch.load(state_path, weights_only=True)
        stored = _with_later_defaults(json.loads(state["settings"]))
        if stored != settings:
            changed = sorted(k for k in set(stored["config"]) | set(settings["config"]) if stored["config"].get(k) != settings["config"].get(k))
            what = ", ".join(changed) or "the data folders"
            raise ValueError(f"{state_path}: {out} holds a run with other settings ({what}); use another --out (the epochs set the learning-rate schedule)")
        network.load_state_dict(state["network"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, history = int(state["epoch"]), json.loads(state["history"])
        best_f1 = max((h["val"]["f1"] for h in history), default=-1.0)
    provenance = {"seed": config.seed, "data": [str(f) for f in folders], "train_command": command, "train_examples": int(len(train_index))}
    for epoch in range(start_epoch, config.epochs):
        began = time.time()
        rng = np.random.default_rng([config.seed, epoch])
        network.train()
        order = rng.permutation(train_index)
        losses = []
        with torch_state_kept():
            torch.manual_seed(config.seed * 1000 + epoch)
            for b in range(steps_per_epoch):
                x, targets, votes = _batch(data, order[b * config.batch_size : (b + 1) * config.batch_size], config, rng)
                loss = _loss(network(x), targets, config, votes)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                scheduler.step()
                losses.append(loss.item())
        val = evaluate_instances(network, data, val_index.tolist(), config.network)
        record = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "val": val, "wall_s": round(time.time() - began, 1)}
        history.append(record)
        if progress:
            print(
                f"epoch {epoch + 1}/{config.epochs}: loss {record['train_loss']:.4f}, val precision {val['precision']:.3f} recall {val['recall']:.3f} f1 {val['f1']:.3f}, {record['wall_s']} s",
                flush=True,
            )
        save_checkpoint(out / "last.safetensors", network, KIND, config.network.to_dict(), epoch=epoch + 1, val=val, **provenance)
        if val["f1"] > best_f1:
            best_f1 = val["f1"]
            save_checkpoint(out / "best.safetensors", network, KIND, config.network.to_dict(), epoch=epoch + 1, val=val, **provenance)
        state = {
            "network": network.state_dict(),
            "optimiser": optimiser.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": epoch + 1,
            "history": json.dumps(history),
            "settings": json.dumps(settings),
        }
        with atomic_path(state_path) as tmp:
            torch.save(state, tmp)
        write_text_atomic(out / "history.json", json.dumps({"command": command, **settings, "history": history}, indent=1))
    best = max(history, key=lambda h: h["val"]["f1"]) if history else None
    return {"history": history, "best": best, "train_examples": int(len(train_index)), "val_examples": int(len(val_index))}


VIEW_KINDS = {0: "rig", 1: "top", 2: "oblique"}
"""The camera kinds of :data:`unveiler.sim.segmentation_data.CAMERA_KINDS`, by code."""


def held_out_scores(weights: Sequence[str], folders: Sequence[str | Path], val_fraction: float = 0.1, whole: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Precision and recall at IoU 0.5 of several segmenters on the same held-out views, per
    collection and camera kind (rig, top, oblique) and pooled.

    Each of ``weights`` is a checkpoint (a path or the shipped file name), optionally with
    post-processing options in brackets, ``runs/s/best.safetensors[min_seed_px=8]``
    (:class:`~unveiler.perception.learned_segmenter.LearnedSegmenter`'s fields; without them
    its shipped defaults): so both weights and post-processing are compared on one set of
    views. The held-out views of a training collection in ``folders`` are those
    :func:`train_segmenter` holds out with ``val_fraction`` (the last shards of each folder, the
    same whatever other folders are given), so weights trained on different sets of
    collections are compared on views none of them trained on; every view of a collection in
    ``whole`` counts (one rendered for checking only, e.g. of a held-out object set or the
    validation split).

    Returns ``{"weights": [...], "rows": [{"collection", "camera", "views", "true", <weights>:
    {"precision", "recall", "predicted", "matched"}, ...}]}``; the last row per collection is
    its pool (``camera`` ``"all"``)."""
    from unveiler.core.options import parse_component
    from unveiler.perception.learned_segmenter import LearnedSegmenter  # the inference wrapper: its post-processing

    names = [str(w) for w in weights]
    segmenters = []
    for name in names:
        path, options = parse_component(name, f"segmenter {name!r}")
        try:
            segmenters.append(LearnedSegmenter(weights=path, **options))
        except TypeError as exc:  # an option LearnedSegmenter does not have
            raise ValueError(f"segmenter {name!r}: {exc}") from None
    paths = [Path(f) for f in folders] + [Path(f) for f in whole]
    if not paths or not weights:
        raise ValueError("held_out_scores needs at least one collection and one set of weights")
    rows: list[dict[str, Any]] = []
    for f, folder in enumerate(paths):
        data = load_training_data([folder], None if f >= len(folders) else val_fraction)
        index = np.arange(len(data["labels"]))
        groups: dict[str, list[int]] = {}
        for k in index.tolist():
            groups.setdefault(VIEW_KINDS.get(int(data["views"][k, 0]), "other"), []).append(k)
        groups["all"] = index.tolist()
        for camera, members in groups.items():
            row: dict[str, Any] = {"collection": folder.name, "camera": camera, "views": len(members), "true": 0}
            for name, segmenter in zip(names, segmenters):
                matched = predicted = true = 0
                for i in members:
                    masks = segmenter.segment(data["heights"][i], data["color"][i], data["unknown"][i])
                    score = mask_precision_recall(masks, true_masks(data["labels"][i]))
                    matched, predicted, true = matched + int(score["true_positives"]), predicted + int(score["predicted"]), true + int(score["true"])
                row["true"] = true
                row[name] = {"precision": matched / max(predicted, 1), "recall": matched / max(true, 1), "predicted": predicted, "matched": matched}
            rows.append(row)
    return {"weights": names, "rows": rows}


def held_out_table(result: dict[str, Any]) -> str:
    """:func:`held_out_scores`' result as a Markdown table (precision / recall per weights)."""
    names = result["weights"]
    lines = [
        "| collection | camera | views | true masks | " + " | ".join(f"{n} P / R" for n in names) + " |",
        "|---|---|---|---|" + "---|" * len(names),
    ]
    for row in result["rows"]:
        cells = " | ".join(f"{row[n]['precision']:.3f} / {row[n]['recall']:.3f}" for n in names)
        lines.append(f"| {row['collection']} | {row['camera']} | {row['views']} | {row['true']} | {cells} |")
    return "\n".join(lines) + "\n"
