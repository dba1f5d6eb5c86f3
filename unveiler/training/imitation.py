"""Imitation learning of the SRE and the action decoder from demonstrations
(``unveiler train sre|decoder``).

Reads top to bottom: load demonstrations, split them by scene (episode seed) into training and
validation, build the network from its named configuration, then per epoch train, validate,
record the curves and write a checkpoint. The run folder holds:

- ``state.pt``: model, optimiser, epoch and curves, rewritten atomically after every epoch and
  read with ``torch.load(weights_only=True)``; a run started again in the same folder resumes;
- ``sre-<config>.safetensors`` / ``fcn-<config>.safetensors``: the best validation epoch's weights with their
  configuration (what the selector / executor loads);
- ``curves.json`` and ``curves.png``: training loss and validation metrics per epoch;
- ``train_config.json``: this run's configuration and the data it read.

SRE loss: cross-entropy of the teacher's label over the valid objects (``multi_obstacle``:
binary cross-entropy against the oracle's acceptable set). Decoder loss: cross-entropy over the
pixels of the demonstrated rotation at the demonstrated start, an L1 aperture loss there, and
(``feasibility``) -log of the probability mass the map puts on feasible starts; with
``collision_mask`` the cross-entropy runs over the starts the executor's collision check lets
through (at the demonstrated aperture), as the argmax does at inference.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from unveiler.core.geometry import GRIPPERS, N_ROTATIONS, GripperSpec, bin_angle, gripper_for
from unveiler.core.records import atomic_path, write_text_atomic
from unveiler.core.seeding import SPLIT_OFFSETS, SPLIT_SIZE, torch_state_kept
from unveiler.core.types import Observation
from unveiler.executors.fcn import KIND as FCN_KIND
from unveiler.executors.fcn import FCNConfig, FCNNetwork, collision_free, fcn_config, rotated_inputs
from unveiler.nn.checkpoints import save_checkpoint
from unveiler.perception.rotation import rotated_scene, to_bin_frame
from unveiler.selectors.sre import KIND as SRE_KIND
from unveiler.selectors.sre import SREConfig, SRENetwork, sre_config, sre_inputs, stack_inputs
from unveiler.training.curves import plot_curves
from unveiler.training.data import DEMONSTRATION_SOURCES, Demonstration, as_observation, load_demonstrations, split_by_scene
from unveiler.training.outcomes import PROGRESS_OUTCOMES

COMPONENTS = ("sre", "decoder")
LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """How to train.

    Attributes:
        component: ``"sre"`` or ``"decoder"``.
        model: the component's named configuration (``"compact"`` or ``"paper"``).
        epochs, batch_size, lr, weight_decay: optimisation (Adam).
        model_options: fields of the component's config changed from the named one, e.g.
            ``{"binary_masks": True}`` for the SRE's binary-mask ablation or
            ``{"condition": "target"}`` for the target-conditioned decoder (PPG).
        other_bins: (decoder) rotations besides the demonstrated one that each demonstration
            runs through in training, its cross-entropy taken over the starts of all of them.
            With 0 (the authors' loss) each rotation's map is normalised on its own, so nothing
            trains the maps' levels against each other, yet inference takes the argmax over all
            16: measured on 150 validation decisions of the cubic decoder trained that way, the
            argmax over all rotations was a start the analytic planner finds feasible on 55 %,
            the argmax inside the demonstrated rotation on 71 %, and the chosen rotation was the
            demonstrated one on 17 %. With 3 (two seeds) the chosen rotation was the demonstrated
            one on 29 and 40 %, and with the shipped SRE on the tuning cases (100 per 9-12
            condition) SRE + FCN took 3.4-3.9 steps with 47-49 % grasp success against 4.4-5.3
            steps and 37-46 % for the per-rotation loss (two seeds each), completion 95 / 96 %
            for both seeds against 96 / 97 and 92 / 92 %. The shipped decoder uses 7 (10 epochs,
            cosine schedule): 99 / 99 %, 3.43 / 3.28 steps (reports/tuning). Training costs
            1 + other_bins times as much per epoch.
        lr_schedule: ``"constant"`` or ``"cosine"`` (per batch, from ``lr`` to 0 at the last
            epoch). At a constant rate the SRE's validation agreement with the oracle moved by
            up to 36 points from one epoch to the next (oracle-train + oracle-train2, 12
            epochs); the shipped SRE was trained with ``"cosine"``, its last three epochs
            within 8 points.
        val_fraction: fraction of episodes (scenes) held out for validation.
        seed: seeds the split, the initialisation, the batch order and the augmentation.
        threads: torch intra-op threads.
        augment: (SRE) train on a random one of the square workspace's 8 symmetries (rotations
            by 90 degrees and mirror images) of each scene: boundary and target distances, and
            so the teacher's choice, do not change under them. (Decoder) mirror half the
            demonstrations across their push axis (:func:`decoder_batch`); with cubic
            upsampling, validation loss 3.16 without and 2.99 with it (best of 8 epochs,
            oracle-train + oracle-train2). The shipped decoder is trained with it. With
            oracle-train3 added, 12 epochs and the cosine schedule the validation loss fell
            to 2.59 (a different validation set) but SRE + FCN completed 94 / 93 % of the
            tuning cases at 9-12 objects, partial / full, against 96 / 97 % for the shipped
            decoder (one seed each), so the shipped decoder keeps the smaller data.
        feasibility: (decoder) add a loss that moves probability onto start pixels where the
            analytic planner finds the push-grasp feasible (a training-time signal only). Off by
            default: 8 epochs with it on the shipped data left SRE + FCN at 12/20 episodes on
            6-9 partial and 9-12 full cases (the shipped weights, without it: 68 % and 52 % of 50).
        collision_mask: (decoder) train the cross-entropy over the starts whose fingers and palm
            descend free at the demonstrated aperture (the ``fcn`` executor's collision check),
            so that training ranks the same candidates inference chooses among. Measured on 50
            shipped cases per condition with SRE + FCN (collision check and memory on): 98, 98,
            96, 96, 96, 94 % completion over the grid (2-6 partial ... 9-12 full) against 98, 98,
            98, 100, 84, 94 % for the shipped decoder (trained without it on the same data):
            no clear difference, so the shipped weights stay. With ``feasibility`` as well:
            80 and 90 % at 9-12 partial and full; with the shipped data plus 1,645
            demonstrations of training episodes 1600-2799: 88 and 86 % (one seed each; all
            with the SRE shipped before the placed target). With the placed-target SRE on the
            100 cases of 9-12 objects (edge guard off): 93 and 91 % against 89 and 96 % for the
            shipped decoder.
        success_weight: (decoder with ``model_options={"success_head": True}``) weight of the
            binary cross-entropy of the success head at each executed attempt's (rotation,
            start) against what it did (:func:`success_label`). The imitation terms (cross-
            entropy and aperture) then use only the attempts that succeeded: demonstrations,
            and the successes among executed outcomes (:mod:`unveiler.training.outcomes`).
        gripper: (decoder) the gripper preset (:data:`unveiler.core.geometry.GRIPPERS`) the
            examples were executed with: apertures are learned as a fraction of its range, the
            collision masks use its fingers, and the checkpoint records it (an executor with
            another gripper refuses the weights).
        init: a checkpoint to start from (``unveiler train decoder --init fcn-compact.safetensors
            --model-opt success_head=true`` fine-tunes the shipped decoder with a new head).
    """

    # ``help`` is the ``unveiler train`` flag's text (unveiler/cli/config_flags.py); the notes above say more.
    component: str = field(default="sre", metadata={"help": "what to train", "choices": COMPONENTS})
    model: str = field(default="compact", metadata={"help": "the component's named configuration (compact or paper)"})
    epochs: int = field(default=8, metadata={"help": "passes over the training demonstrations"})
    batch_size: int = field(default=16, metadata={"help": "demonstrations per gradient step"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    weight_decay: float = field(default=1e-4, metadata={"help": "Adam weight decay"})
    val_fraction: float = field(default=0.15, metadata={"help": "fraction of episodes (scenes) held out for validation"})
    seed: int = field(default=0, metadata={"help": "seeds the split, the initialisation, the batch order and the augmentation"})
    threads: int = field(default=2, metadata={"help": "torch intra-op threads"})
    augment: bool = field(
        default=True, metadata={"help": "symmetry augmentation (SRE: the 8 symmetries of the workspace; decoder: mirroring across the push axis)"}
    )
    feasibility: bool = field(default=False, metadata={"help": "decoder: also learn where the analytic planner finds feasible starts"})
    collision_mask: bool = field(default=False, metadata={"help": "decoder: rank only the starts the executor's collision check lets through"})
    lr_schedule: str = field(default="constant", metadata={"help": "cosine: decay the learning rate to 0 over the epochs", "choices": LR_SCHEDULES})
    other_bins: int = field(default=0, metadata={"help": "decoder: rotations besides the demonstrated one in each cross-entropy (0: per-rotation loss)"})
    model_options: dict[str, Any] = field(
        default_factory=dict,
        metadata={"help": "a field of the model config, e.g. binary_masks=true (SRE ablation) or condition=target (PPG decoder)", "flag": "--model-opt"},
    )
    success_weight: float = field(default=1.0, metadata={"help": "decoder with success_head=true: weight of the success head's binary cross-entropy"})
    init: str = field(default="", metadata={"help": "start from these weights (fields they lack, e.g. a new success head, keep their initialisation)"})
    gripper: str = field(
        default="compact",
        metadata={"help": "decoder: the gripper preset its apertures and collision masks are for (compact, household)", "choices": ("compact", "household")},
    )

    def __post_init__(self) -> None:
        if self.component not in COMPONENTS:
            raise ValueError(f"TrainConfig.component must be one of {COMPONENTS}, got {self.component!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if not 0 <= self.other_bins < N_ROTATIONS:
            raise ValueError(f"TrainConfig.other_bins must be in [0, {N_ROTATIONS - 1}], got {self.other_bins}")
        if not isinstance(self.model_options, dict):
            raise ValueError(f"TrainConfig.model_options must be a dict of config fields, got {type(self.model_options).__name__}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"TrainConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.gripper not in GRIPPERS:
            raise ValueError(f"TrainConfig.gripper must be one of {sorted(GRIPPERS)}, got {self.gripper!r}")
        if not self.success_weight >= 0:
            raise ValueError(f"TrainConfig.success_weight must be >= 0, got {self.success_weight}")


def model_config_of(config: TrainConfig):
    """The component's model config: the named one with ``config.model_options`` applied; an
    unknown field is a ValueError that lists the known ones."""
    make, config_type = (sre_config, SREConfig) if config.component == "sre" else (fcn_config, FCNConfig)
    known = {f.name for f in fields(config_type)} - {"name"}
    unknown = sorted(set(config.model_options) - known)
    if unknown:
        raise ValueError(f"TrainConfig.model_options: unknown {config_type.__name__} field(s) {unknown}; known: {sorted(known)}")
    return make(config.model, **config.model_options)


def learning_rate(config: TrainConfig, progress_epochs: float) -> float:
    """The learning rate after ``progress_epochs`` (fractional) epochs of ``config.epochs``."""
    if config.lr_schedule == "constant":
        return config.lr
    return 0.5 * config.lr * (1.0 + math.cos(math.pi * min(1.0, progress_epochs / config.epochs)))


# -- SRE ---------------------------------------------------------------------------------------


def symmetric_view(d: Demonstration, k: int, mirror: bool) -> Demonstration:
    """``d`` with the scene turned by k * 90 degrees (and mirrored): heightmap, masks and the
    target reference move together; labels are per object, so they stay."""

    def turn(a: np.ndarray) -> np.ndarray:
        a = np.rot90(a, k, axes=(-2, -1))
        return np.ascontiguousarray(a[..., ::-1] if mirror else a)

    h, w = d.heightmap.shape
    r, c = d.target_prior_px
    for _ in range(k % 4):  # rot90 moves (r, c) to (w - 1 - c, r)
        r, c = (w - 1 - c), r
        h, w = w, h
    if mirror:
        c = w - 1 - c
    return replace(
        d, heightmap=turn(d.heightmap), masks=turn(d.masks), target_reference=turn(d.target_reference), target_prior_px=np.array([r, c], dtype=np.float32)
    )


def sre_batch(demos: Sequence[Demonstration], config, rng: np.random.Generator | None = None) -> tuple[torch.Tensor, ...]:
    """Padded batch: scene, target (B, 3, S, S), objects (B, N, 3, S, S), valid (B, N),
    labels (B,), acceptable (B, N) float. With ``rng``, each scene is a random symmetric view."""
    if rng is not None:
        demos = [symmetric_view(d, int(rng.integers(4)), bool(rng.integers(2))) for d in demos]
    scene, target, objects, valid = stack_inputs([sre_inputs(as_observation(d), config) for d in demos], config)
    acceptable = torch.zeros(valid.shape)
    for i, d in enumerate(demos):
        acceptable[i, d.acceptable] = 1.0
    labels = torch.tensor([d.label for d in demos])
    return scene, target, objects, valid, labels, acceptable


def sre_loss(network: SRENetwork, batch: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, dict[str, float]]:
    scene, target, objects, valid, labels, acceptable = batch
    logits, _ = network(scene, target, objects, valid)
    if network.config.multi_obstacle:
        loss = F.binary_cross_entropy_with_logits(logits.masked_fill(~valid, 0.0), acceptable, reduction="none")[valid].mean()
    else:
        loss = F.cross_entropy(logits, labels)
    choice = logits.argmax(dim=1)
    agrees = acceptable[torch.arange(len(choice)), choice]
    has_labels = acceptable.sum(dim=1) > 0
    return loss, {
        "top1_teacher": float((choice == labels).float().mean()),
        "top1_oracle": float(agrees[has_labels].mean()) if has_labels.any() else float("nan"),
    }


# -- decoder -----------------------------------------------------------------------------------


def _rotated_pixel(pixel: np.ndarray, rotation_bin: int, top: int, left: int, size: int) -> tuple[int, int]:
    """Where a heightmap pixel lands in the padded map turned to ``rotation_bin``'s frame
    (the same transform :func:`unveiler.perception.rotate_to_bin` applies)."""
    centre = ((size - 1) / 2.0, (size - 1) / 2.0)
    matrix = cv2.getRotationMatrix2D(centre, -math.degrees(bin_angle(rotation_bin)), 1.0)
    col, row = matrix @ np.array([pixel[1] + left, pixel[0] + top, 1.0])
    return int(np.clip(round(row), 0, size - 1)), int(np.clip(round(col), 0, size - 1))


def feasible_starts(obs: Observation, index: int, rotation_bin: int, planner) -> np.ndarray:
    """(P, P) bool in ``rotation_bin``'s frame: start pixels where the analytic planner finds a
    feasible push-grasp of object ``index`` (fingers descend free, stay on the table, ...)."""
    maps = planner.plan(obs, index).score_maps
    return to_bin_frame(np.isfinite(maps[rotation_bin]) if maps is not None else np.zeros(obs.shape, dtype=bool), rotation_bin)


def collision_free_starts(obs: Observation, rotation_bin: int, aperture: float, gripper: GripperSpec, descent_margin: float = 0.005) -> np.ndarray:
    """(P, P) bool in ``rotation_bin``'s frame: starts the ``fcn`` executor's collision filter
    (:func:`~unveiler.executors.fcn.collision_free`) lets through for a push-grasp of
    ``aperture`` metres (clipped to the gripper's limits)."""
    aperture = float(np.clip(aperture, gripper.aperture_min, gripper.aperture_max))
    return collision_free(rotated_scene(obs), rotation_bin, aperture, gripper, obs.pixel_size, descent_margin)


def contrast_bins(rotation_bin: int, n: int, rng: np.random.Generator | None) -> list[int]:
    """``n`` rotation bins other than ``rotation_bin``: random ones with ``rng``, else spread
    evenly around the circle (a fixed choice for validation)."""
    others = [k for k in range(N_ROTATIONS) if k != rotation_bin]
    if rng is not None:
        return [others[i] for i in rng.choice(len(others), size=n, replace=False)]
    return [(rotation_bin + round((j + 1) * N_ROTATIONS / (n + 1))) % N_ROTATIONS for j in range(n)]


def decoder_batch(
    demos: Sequence[Demonstration],
    config,
    gripper: GripperSpec,
    planner=None,
    collision_mask: bool = False,
    rng: np.random.Generator | None = None,
    other_bins: int = 0,
) -> tuple[torch.Tensor, ...]:
    """Scene and object inputs (B * (1 + other_bins), 1, P, P): per demonstration the
    demonstrated rotation first, then ``other_bins`` other rotations (:func:`contrast_bins`);
    target pixels (B, 2) in the demonstrated rotation's frame, aperture fractions (B,), with
    ``planner`` feasible-start masks (B, P, P), and with ``collision_mask`` the collision-free
    starts (B, P, P; the demonstrated start always in); both masks only with ``other_bins=0``.

    With ``rng`` (training augmentation) each demonstration is mirrored across its push axis
    with probability 1/2: in the bin's frame (push along +col) the rows are flipped, inputs,
    target and masks alike. The gripper is symmetric about the push axis, so the mirrored
    push-grasp does to the mirrored scene what the demonstrated one did (turning the scene by
    a multiple of 90 degrees would teach nothing new: the decoder already sees every scene in
    the frame of each of the 16 push directions). Flipping the other rotations' inputs too
    gives the mirrored scene in the frames of other rotations (bin j of the mirrored scene is
    bin 2k - j of the original, flipped), so they stay valid contrasts."""
    if other_bins and (planner is not None or collision_mask):
        raise ValueError("other_bins cannot be combined with feasibility or collision masks (they cover the demonstrated rotation only)")
    scenes, objects, targets, apertures, feasible, allowed = [], [], [], [], [], []
    labels = [success_label(d, config.condition) for d in demos]
    for d in demos:
        obs = as_observation(d)
        bins = [int(d.grasp_bin), *contrast_bins(int(d.grasp_bin), other_bins, rng)] if other_bins else [int(d.grasp_bin)]
        scene, obj, padding = rotated_inputs(obs, d.label, config, bins=bins)
        target = _rotated_pixel(d.grasp_pixel, d.grasp_bin, padding.top, padding.left, padding.size)
        feasible_mask = feasible_starts(obs, d.label, d.grasp_bin, planner) if planner is not None else None
        free_mask = collision_free_starts(obs, d.grasp_bin, d.grasp_aperture, gripper) if collision_mask else None
        if free_mask is not None:
            free_mask[target] = True
        if rng is not None and rng.random() < 0.5:
            scene, obj = scene.flip(-2), obj.flip(-2)
            target = (padding.size - 1 - target[0], target[1])
            feasible_mask, free_mask = (None if m is None else m[::-1].copy() for m in (feasible_mask, free_mask))
        scenes.append(scene)
        objects.append(obj)
        targets.append(target)
        apertures.append((d.grasp_aperture - gripper.aperture_min) / (gripper.aperture_max - gripper.aperture_min))
        if feasible_mask is not None:
            feasible.append(torch.from_numpy(feasible_mask))
        if free_mask is not None:
            allowed.append(torch.from_numpy(free_mask))
    masks = torch.stack(feasible) if feasible else torch.zeros(0)
    free_masks = torch.stack(allowed) if allowed else torch.zeros(0)
    success = torch.tensor([math.nan if label is None else float(label) for label in labels], dtype=torch.float32)
    return (
        torch.cat(scenes),
        torch.cat(objects),
        torch.tensor(targets),
        torch.tensor(apertures, dtype=torch.float32).clamp(0, 1),
        masks,
        free_masks,
        success,
    )


def success_label(d: Demonstration, condition: str) -> bool | None:
    """Whether example ``d``'s executed push-grasp succeeded, for a decoder conditioned on
    ``condition``: ``"object"``, it lifted the object it was meant for alone; ``"target"`` (PPG,
    which names no object), it lifted alone an object that had to go (target retrieved or an
    acceptable obstacle removed). None when it was never executed (DAgger labels)."""
    if not d.result:
        return None
    if condition == "object":
        return d.result == "lifted_named"
    if d.explore in DEMONSTRATION_SOURCES and d.outcome not in PROGRESS_OUTCOMES:
        # A demonstration that lifted its object but not one that had to go (a heuristic
        # teacher's wrong removal): imitated as before there were outcomes, not a negative.
        return None
    return d.outcome in PROGRESS_OUTCOMES


def decoder_loss(network: FCNNetwork, batch: tuple[torch.Tensor, ...], success_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """CE at the demonstrated start (over the collision-free starts, with those masks; over the
    starts of every rotation in the batch, with other rotations) + L1 aperture + (with
    feasibility masks) -log of the probability mass on feasible starts: the geometry teaches
    the map where fingers cannot go. The imitation terms cover the examples that succeeded
    (every demonstration; the successes among executed outcomes). With a success head,
    ``success_weight`` times the binary cross-entropy of its logit at each executed start
    against the outcome. Metrics: the argmax's pixel distance to the demonstrated start
    (within the demonstrated rotation's map), with other rotations how often the argmax over
    all of them lies in the demonstrated one, and the success head's BCE and accuracy."""
    scene, obj, targets, apertures, feasible, allowed, success = batch
    maps = network.maps(scene, obj)
    logits, aperture = maps.logits, maps.aperture
    b, p = targets.shape[0], logits.shape[-1]
    rotations = logits.shape[0] // b
    flat_index = targets[:, 0] * p + targets[:, 1]
    ranked = logits.reshape(b, -1)
    if allowed.numel():
        ranked = ranked.masked_fill(~allowed.reshape(b, -1), float("-inf"))
    known = ~torch.isnan(success)
    imitate = ~known | (success > 0.5)
    zero = logits.sum() * 0.0  # keeps the graph when a batch holds no example of a term
    ce = F.cross_entropy(ranked[imitate], flat_index[imitate]) if imitate.any() else zero
    if feasible.numel():
        flat = logits.reshape(b, -1)
        mask = feasible.reshape(b, -1)
        has = mask.any(dim=1)
        on_feasible = torch.logsumexp(flat.masked_fill(~mask, float("-inf")), dim=1) - torch.logsumexp(flat, dim=1)
        ce = ce - on_feasible[has].mean() if has.any() else ce
    predicted = aperture.reshape(b, -1)[torch.arange(b), flat_index]
    l1 = (predicted - apertures)[imitate].abs().mean() if imitate.any() else zero
    best = ranked[:, : p * p].argmax(dim=1)
    distance = torch.sqrt(((best // p - targets[:, 0]) ** 2 + (best % p - targets[:, 1]) ** 2).float())
    metrics = {"pixel_error": float(distance[imitate].mean()) if imitate.any() else float("nan"), "aperture_l1": float(l1.detach())}
    if rotations > 1:
        metrics["rotation_accuracy"] = float((ranked[imitate].argmax(dim=1) < p * p).float().mean()) if imitate.any() else float("nan")
    loss = ce + l1
    if maps.success is not None and known.any():
        at_start = maps.success.reshape(b, -1)[torch.arange(b), flat_index][known]
        bce = F.binary_cross_entropy_with_logits(at_start, success[known])
        loss = loss + success_weight * bce
        metrics["success_bce"] = float(bce.detach())
        metrics["success_accuracy"] = float(((at_start > 0).float() == success[known]).float().mean())
    return loss, metrics


def predicted_success(network: FCNNetwork, examples: Sequence[Demonstration], batch_size: int = 32) -> np.ndarray:
    """(N,) float64: the success head's probability for each example's executed push-grasp
    (its rotation bin and start pixel), ``network`` in eval mode."""
    if network.success is None:
        raise ValueError("the decoder has no success head (train it with --model-opt success_head=true)")
    gripper = GripperSpec()
    out: list[np.ndarray] = []
    with torch.inference_mode():
        for start in range(0, len(examples), batch_size):
            scene, obj, targets, *_ = decoder_batch(examples[start : start + batch_size], network.config, gripper)
            success = network.maps(scene, obj).success
            assert success is not None
            p = success.shape[-1]
            logit = success.reshape(len(targets), -1)[torch.arange(len(targets)), targets[:, 0] * p + targets[:, 1]]
            out.append(torch.sigmoid(logit).double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


# -- the loop ----------------------------------------------------------------------------------


def initialise_from(network: torch.nn.Module, path: str, kind: str) -> None:
    """Copy the tensors of checkpoint ``path`` (a bare name is a shipped file) into ``network``;
    tensors the file lacks (a head the checkpoint was trained without) keep their
    initialisation. A tensor of another shape, or a file of another kind, is a ValueError."""
    from safetensors.torch import load_file

    from unveiler.executors.fcn import default_weights as fcn_weights
    from unveiler.nn.checkpoints import checkpoint_path, read_metadata, verified
    from unveiler.selectors.sre import default_weights as sre_weights

    file = verified(checkpoint_path(path, fcn_weights() if kind == FCN_KIND else sre_weights()))
    if read_metadata(file).get("kind") != kind:
        raise ValueError(f"TrainConfig.init: {file} holds a {read_metadata(file).get('kind')!r} checkpoint, not {kind!r}")
    tensors = load_file(str(file))
    own = network.state_dict()
    wrong = sorted(name for name, t in tensors.items() if name in own and own[name].shape != t.shape)
    unknown = sorted(set(tensors) - set(own))
    if wrong or unknown:
        raise ValueError(f"TrainConfig.init: {file} does not fit the model (other shapes: {wrong[:3]}, not in the model: {unknown[:3]})")
    network.load_state_dict(tensors, strict=False)


def weights_name(config: TrainConfig) -> str:
    """File name of a run's best weights: what the selector / executor loads by default."""
    return f"{SRE_KIND if config.component == 'sre' else FCN_KIND}-{config.model}.safetensors"


def train(config: TrainConfig, data: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], progress: bool = True, command: str = "") -> dict[str, Any]:
    """Train (or resume training) one component; returns the final curves. Torch runs on
    ``config.threads`` threads and its random generator is seeded from ``config.seed`` for the
    run; both are as they were when it returns."""
    with torch_state_kept(config.threads):
        return _train(config, data, out, progress, command)


def _train(config: TrainConfig, data: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], progress: bool, command: str) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    demos = [d for folder in data for d in load_demonstrations(folder)]
    evaluation = SPLIT_OFFSETS["eval"]
    held_out = sorted({d.seed for d in demos if evaluation <= d.seed < evaluation + SPLIT_SIZE})
    if held_out:
        # Outcomes recorded by `unveiler eval --record-outcomes` on the shipped cases are the
        # evaluation scenes: training on them would report a fit to the test set.
        raise ValueError(
            f"{len(held_out)} scene(s) of the training data use evaluation-split seeds (e.g. {held_out[0]}): record outcomes on "
            "training or validation scenes (collect-outcomes, or eval --record-outcomes with tuning cases), never the shipped cases"
        )
    if config.component == "sre":
        # Exploration outcomes aim at random objects and keep failed attempts: not selection labels.
        explored = sum(d.explore not in DEMONSTRATION_SOURCES for d in demos)
        if explored:
            raise ValueError(
                f"{explored} of {len(demos)} examples are exploration outcomes (unveiler collect-outcomes), not selection "
                "demonstrations; train the SRE on `unveiler collect` folders"
            )
    train_set, val_set = split_by_scene(demos, config.val_fraction, config.seed)
    if not train_set or not val_set:
        raise ValueError(f"need demonstrations from several episodes to split by scene; got {len(demos)} from {len({d.seed for d in demos})}")
    gripper = gripper_for(config.gripper)
    if config.component == "sre":
        model_config = model_config_of(config)
        torch.manual_seed(config.seed)
        sre_network = SRENetwork(model_config)
        network: torch.nn.Module = sre_network
        make_batch = lambda ds, rng=None: sre_batch(ds, model_config, rng)  # noqa: E731
        # The loss bound to its network: each component's loss takes its own network type.
        loss_fn: Callable[[tuple[torch.Tensor, ...]], tuple[torch.Tensor, dict[str, float]]] = functools.partial(sre_loss, sre_network)
        kind = SRE_KIND
    else:
        model_config = model_config_of(config)
        torch.manual_seed(config.seed)
        fcn_network = FCNNetwork(model_config)
        network = fcn_network
        from unveiler.executors.analytic import AnalyticExecutor

        planner = AnalyticExecutor(gripper=gripper) if config.feasibility else None
        make_batch = lambda ds, rng=None: decoder_batch(ds, model_config, gripper, planner, config.collision_mask, rng, config.other_bins)  # noqa: E731
        loss_fn, kind = functools.partial(decoder_loss, fcn_network, success_weight=config.success_weight), FCN_KIND
    if config.init:
        initialise_from(network, config.init, kind)
    optimiser = torch.optim.Adam(network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state_path = out / "state.pt"
    curves: dict[str, list[float]] = {"epoch": [], "train_loss": [], "val_loss": []}
    start_epoch, best = 0, math.inf
    if state_path.exists():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        # Fields added since the state was written take their defaults; epochs and threads may change.
        free = ("epochs", "threads")
        saved = {k: v for k, v in {**asdict(TrainConfig(component=config.component)), **state.get("config", {})}.items() if k not in free}
        if saved != {k: v for k, v in asdict(config).items() if k not in free}:
            raise ValueError(
                f"{state_path} belongs to another training configuration; use another folder or delete it (only --epochs and --threads may change on resume)"
            )
        network.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        start_epoch, curves, best = int(state["epoch"]), state["curves"], float(state["best"])
    write_text_atomic(
        out / "train_config.json",
        json.dumps(
            {
                **asdict(config),
                "model_config": model_config.to_dict(),
                "data": [str(d) for d in data],
                "command": command,
                "train_demonstrations": len(train_set),
                "val_demonstrations": len(val_set),
            },
            indent=1,
        ),
    )
    weights_path = out / weights_name(config)
    for epoch in range(start_epoch, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(len(train_set))
        network.train()
        losses = []
        batches = range(0, len(order), config.batch_size)
        for step, start in enumerate(tqdm(batches, desc=f"{config.component} epoch {epoch + 1}/{config.epochs}", disable=not progress, unit="batch")):
            for group in optimiser.param_groups:
                group["lr"] = learning_rate(config, epoch + step / len(batches))
            batch = make_batch([train_set[i] for i in order[start : start + config.batch_size]], rng if config.augment else None)
            loss, _ = loss_fn(batch)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(network.parameters(), 5.0)
            optimiser.step()
            losses.append(float(loss.detach()))
        network.eval()
        val_losses: list[tuple[float, int]] = []
        metrics: dict[str, list[tuple[float, int]]] = {}
        with torch.no_grad():
            for start in range(0, len(val_set), config.batch_size):
                chunk = val_set[start : start + config.batch_size]
                loss, m = loss_fn(make_batch(chunk))
                val_losses.append((float(loss), len(chunk)))
                for key, value in m.items():
                    metrics.setdefault(key, []).append((value, len(chunk)))
        val_loss = sum(loss_value * n for loss_value, n in val_losses) / len(val_set)
        curves["epoch"].append(epoch + 1)
        curves["train_loss"].append(float(np.mean(losses)))
        curves["val_loss"].append(val_loss)
        for key, values in metrics.items():
            finite = [(v, n) for v, n in values if not math.isnan(v)]
            curves.setdefault(f"val_{key}", []).append(sum(v * n for v, n in finite) / max(1, sum(n for _, n in finite)) if finite else float("nan"))
        if val_loss < best:
            best = val_loss
            save_checkpoint(
                weights_path,
                network,
                kind,
                model_config.to_dict(),
                epoch=epoch + 1,
                val_loss=val_loss,
                data=[str(d) for d in data],
                train_command=command,
                seed=config.seed,
                **({"gripper": config.gripper} if config.component == "decoder" else {}),
            )
        snapshot = {
            "config": asdict(config),
            "model": network.state_dict(),
            "optimiser": optimiser.state_dict(),
            "epoch": epoch + 1,
            "curves": curves,
            "best": best,
        }
        # through an open file, so the archive's inner folder is torch's fixed "archive", not the temporary name
        with atomic_path(state_path) as tmp, open(tmp, "wb") as handle:
            torch.save(snapshot, handle)
        write_text_atomic(out / "curves.json", json.dumps(curves, indent=1))
        plot_curves(curves, "epoch", [k for k in curves if k != "epoch"], out / "curves.png", "epoch", marker="o")
        if progress:
            print(
                f"epoch {epoch + 1}: train {curves['train_loss'][-1]:.4f}, val {val_loss:.4f}, "
                + ", ".join(f"{k} {v[-1]:.3f}" for k, v in curves.items() if k.startswith("val_") and k != "val_loss")
            )
    return curves
