"""The Action Decoder (the paper's Section IV-B): a two-stream fully convolutional network.

Inputs, both padded to a square (144 for the default heightmap) and turned to each rotation
bin's frame (:mod:`unveiler.perception.rotation`, push along +col): the scene heightmap and the
selected object's heights alone. Each stream is a small residual conv encoder (stride 4); the
two feature maps are concatenated, fused and upsampled back to the input size, giving per
pixel two outputs: the push-grasp logit and the aperture. All 16 rotations run as one batch of
16; the maps are turned back to the heightmap frame and cropped, giving the (16, H, W) score
maps of :class:`~unveiler.core.types.ExecutionPlan`.

Aperture: a second output map, squashed into the gripper's limits, rather than a separate
head. The right opening depends on the object's width across the push, which changes with the
rotation and the start point: a per-pixel map predicts it where the grasp is chosen, at no
extra cost (one output channel). Training: cross-entropy of the grasp logits over the pixels
of the demonstrated rotation at the demonstrated start pixel (as the authors train), and an L1
loss on the aperture there. Inference runs in ``eval()`` mode: no dropout, frozen batch
statistics.

Collision check (on by default, ``collision_check=False`` turns it off): before the argmax,
starts whose fingers (at the aperture the network predicts there) or palm would descend onto
something, or whose fingers would leave the workspace, are vetoed, with the same footprint
test the analytic planner uses (:mod:`unveiler.executors.footprints`). It is geometry, not a
planner: it says nothing about whether the grasp captures the object (that stays the
network's call), only that the gripper can get there, as a motion planner's collision check
would on a real arm. It tests every start of every bin that turning the maps back can read,
each at its own aperture, for all 16 bins at once (the footprints' stacked sums), and skips the
starts whose fingers leave the workspace even at the narrowest aperture the map predicts.
Measured without it (reports/learned-vs-heuristic), the shipped network's
argmax often lands a pixel or two off a free start, the fingers hit a neighbour, the scene
does not change and the same collision repeats until the step cap.

Unknown cells (``Observation.unknown``: no camera saw them) are blocked for the fingers: the
collision check counts them as cells a finger would land on
(:class:`~unveiler.executors.footprints.CollisionCheck`), and with ``collision_check=False`` the
starts whose fingers would descend onto one are still vetoed (the network alone is not checked
against heights, but no finger goes where nothing was seen). The network reads the heights the
observation holds there. Without unknown cells nothing changes.

Reach check (on by default, ``reach_check=False`` turns it off): the decoder answers "no valid
action" (so the policy's fallback can act) for an object no taller than the grasp height (the
analytic planner's rule), and vetoes the starts from which the push-grasp cannot touch the
selected object: at the end of the push no cell of the object lies between the finger pads (at
the aperture predicted there), so the fingers would close on nothing of it
(:func:`~unveiler.executors.footprints.capture_hits`, the analytic planner's capture term).
When no collision-free start reaches the object, the plan is "no valid action". Only for the
object-conditioned decoder: the target-conditioned one (``ppg``) chooses what to push-grasp
itself. How often it changes the shipped decoder's grasp: ``reach_check`` in :class:`FCNExecutor`.

Edge guard (``edge_margin``, 8 cm by default, 0 turns it off): an object near a table edge is
not pushed toward that edge. The network's start is sometimes off the object; a push-grasp whose
fingers close on nothing shoves what is ahead of them, and toward a nearby edge that is off the
table (most of the dense scenes' lost targets before the guard).

Target guard (``target_guard_margin``, off by default): while the visible target comes within
that distance of a table edge, starts whose fingers would sweep over the target's cells are
vetoed, whichever object is selected: a finger that ploughs a target lying at the edge pushes it
off. A correct grasp of the target passes its fingers beside it, so those starts stay. Measured
with the shipped SRE on the tuning cases (100 per 9-12 condition, partial / full occlusion):
off 96 / 97 % completion, 8 cm 95 / 97 %, always on (``target_guard_margin=1``) 96 / 98 %; no
clear difference, so it stays off.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from unveiler.core.geometry import GRIPPERS, N_ROTATIONS, GripperSpec, bin_angle
from unveiler.core.registry import register_executor
from unveiler.core.types import ExecutionPlan, Observation, PushGrasp
from unveiler.core.validation import OptionError, boolean, integer, non_negative_number, one_of, optional_path, real_number
from unveiler.executors.footprints import (
    FingerGeometry,
    StackedFingers,
    StackedStarts,
    _workspace_limits,
    collision_check,
    graspable_cells,
    layout_margin,
    stacked_capture_hits,
    stacked_collision_check,
    stacked_finger_descent_hits,
    stacked_finger_sweep_hits,
    too_low_reason,
    unknown_in_bins,
)
from unveiler.executors.memory import TriedStarts
from unveiler.nn.checkpoints import checkpoint_field, load_for_inference, resolve_config, seeded_network
from unveiler.perception import normalise_heightmap, paste_reference
from unveiler.perception.rotation import (
    RotatedScene,
    pad_for_rotation,
    rotate_to_bin,
    rotated_scene,
    to_bin_frames,
    unrotate_score_maps,
)

KIND = "fcn"
UPSAMPLE_MODES = ("bicubic", "bilinear")
CONDITIONS = ("object", "target")
RANK_BY = ("success", "product", "imitation")
CHECKPOINT_FIELDS = ("success_head", "success_hidden")
"""FCNConfig fields a decoder built from a named configuration takes from its checkpoint."""
# Fields newer than some checkpoints, with the value those checkpoints were trained with.
LEGACY_FIELDS = {"upsample": "bilinear", "condition": "object", "success_head": False, "success_hidden": 0}


@dataclass(frozen=True)
class FCNConfig:
    """Sizes of the decoder. ``paper``: 64/128/256 channels, three residual blocks per stage at
    full resolution (11.3 M parameters, the authors' 12.5 M scale, for a GPU). ``compact``:
    12/24/48 channels, one block per stage, a stride-4 stem (0.18 M parameters). Measured on 2
    threads, 16 rotations of 144 x 144 (benchmarks/test_learned_speed.py): 16/32/64 with a
    stride-2 stem took 79 ms, with a stride-4 stem 31 ms, 12/24/48 with stride 4 16.6 ms, which
    with the compact SRE's 12 ms keeps a decision inside the 50 ms budget.

    Attributes:
        channels: per-stage widths of each stream (stage 2 and 3 halve the resolution).
        blocks: residual blocks per stage.
        stem_stride: stride of the first convolution (2 halves the resolution the stage-1
            blocks run at; the output is upsampled back to the input size).
        dropout: training dropout before the fusion head.
        max_height: metres mapped to 1.
        upsample: how the stride-4 output maps are brought to the input size, ``"bicubic"`` or
            ``"bilinear"``. A bilinear interpolant peaks only at its nodes, so with bilinear
            upsampling the argmax start can only fall on a 4-pixel lattice (2 cm at 5 mm
            pixels; checked on the shipped bilinear decoder: every bin's argmax sat at rows and
            columns 1 or 2 modulo 4), while a push-grasp's start row must be right to about a
            pixel for the fingers to straddle the object. A cubic interpolant can peak between
            its nodes, so the network can place the start on any pixel (computed as two
            matrix products, :func:`upsample`, at about the cost of the bilinear kernel:
            ``benchmarks/test_learned_speed.py::test_fcn_upsampling``). Measured
            with the shipped SRE on tuning cases (``unveiler make-cases --split val
            --object-set seen``, 100 per 9-12 condition, never the shipped evaluation cases),
            completion at partial / full occlusion: the bilinear decoder 93 / 90 %, retrained
            with cubic upsampling and mirror augmentation on the same data and epochs 96 / 97 %
            (heuristic + analytic 96 / 98 %). Its chosen start is one the analytic planner
            finds feasible on 57.5 % of 200 validation decisions (bilinear 53 %), within a
            pixel of one on 83 % (75 %).
        condition: what the second stream sees. ``"object"`` (the paper's decoder): the
            selected object's heights alone. ``"target"`` (the target-conditioned push-grasp
            baseline after Kiatos et al., ``baselines/ppg``): the target's visible heights, or
            when it is hidden its reference pasted at ``target_prior_px``, whichever object the
            selector named; the network itself must learn what to push-grasp to reach it.
        success_head: a third output map, the logit of the probability that the push-grasp
            from that start (at that rotation) succeeds: lifts the named object alone
            (``"object"``) or an object that had to go (``"target"``). It is trained at the
            executed start of each attempt, with the aperture that attempt used (the
            exploring decoder's or the analytic planner's), and read at inference at the
            ranking map's argmax, where the network predicts its own aperture.
            Trained with binary cross-entropy on executed attempts
            (:mod:`unveiler.training.outcomes`), the executor ranks starts by it.
        success_hidden: channels of a 3 x 3 convolution in front of the success head's 1 x 1
            output (0: the 1 x 1 output alone on the shared features).
    """

    name: str = "compact"
    channels: tuple[int, int, int] = (12, 24, 48)
    blocks: int = 1
    stem_stride: int = 4
    dropout: float = 0.1
    max_height: float = 0.30
    upsample: str = "bicubic"
    condition: str = "object"
    success_head: bool = False
    success_hidden: int = 0

    def __post_init__(self) -> None:
        if self.upsample not in UPSAMPLE_MODES:
            raise ValueError(f"FCNConfig.upsample must be one of {UPSAMPLE_MODES}, got {self.upsample!r}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"FCNConfig.condition must be one of {CONDITIONS}, got {self.condition!r}")

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["channels"] = list(self.channels)
        return data


CONFIGS = {"compact": FCNConfig(), "paper": FCNConfig(name="paper", channels=(64, 128, 256), blocks=3, stem_stride=1)}


def fcn_config(name: str = "compact", **overrides: Any) -> FCNConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown decoder configuration {name!r}; known: {sorted(CONFIGS)}")
    return replace(CONFIGS[name], **overrides)


class _Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


class _Stream(nn.Module):
    """Stem (stride ``stem_stride``), then three stages; returns the stage-1 features (for the
    skip connection) and the stage-3 features (stride 4 below stage 1)."""

    def __init__(self, config: FCNConfig) -> None:
        super().__init__()
        c1, c2, c3 = config.channels
        self.stage1 = nn.Sequential(
            nn.Conv2d(1, c1, 3, stride=config.stem_stride, padding=1, bias=False),
            nn.BatchNorm2d(c1),
            nn.ReLU(inplace=True),
            *[_Residual(c1) for _ in range(config.blocks)],
        )
        self.deeper = nn.Sequential(
            nn.Conv2d(c1, c2, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(c2),
            nn.ReLU(inplace=True),
            *[_Residual(c2) for _ in range(config.blocks)],
            nn.Conv2d(c2, c3, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(c3),
            nn.ReLU(inplace=True),
            *[_Residual(c3) for _ in range(config.blocks)],
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shallow = self.stage1(x)
        return shallow, self.deeper(shallow)


class DecoderMaps(NamedTuple):
    """The decoder's per-start outputs, each (B, P, P) in the rotated frames: ``logits`` the
    imitation score (softmax over starts), ``aperture`` the opening as a fraction of the
    gripper's range, ``success`` the success logit (None without a success head)."""

    logits: torch.Tensor
    aperture: torch.Tensor
    success: torch.Tensor | None


class FCNNetwork(nn.Module):
    """(B, 1, P, P) scene and object heights (normalised, in one rotation's frame) ->
    (B, P, P) grasp logits and (B, P, P) aperture fraction in [0, 1] (``forward``), plus the
    success logits with ``config.success_head`` (:meth:`maps`).

    The fused deep features are upsampled to the stage-1 resolution and joined with both
    streams' stage-1 features (a skip connection keeps the map precise), then upsampled to P.
    The scene stream depends only on the scene: :meth:`encode_scene` runs it once and
    :meth:`maps` reuses it for several objects of the same observation."""

    def __init__(self, config: FCNConfig) -> None:
        super().__init__()
        self.config = config
        c1, _, c3 = config.channels
        self.scene_stream = _Stream(config)
        self.object_stream = _Stream(config)
        self.fuse = nn.Sequential(
            nn.Conv2d(2 * c3, c3, 3, padding=1, bias=False),
            nn.BatchNorm2d(c3),
            nn.ReLU(inplace=True),
            nn.Dropout2d(config.dropout),
            nn.Conv2d(c3, c1, 1),
            nn.ReLU(inplace=True),
        )
        self.refine = nn.Sequential(nn.Conv2d(3 * c1, c1, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(c1, 2, 1)
        # A separate 1 x 1 head, so that a checkpoint without it loads into the rest unchanged
        # (fine-tuning the shipped decoder on outcomes starts from its imitation weights).
        self.success: nn.Module | None = None
        if config.success_head:
            hidden = config.success_hidden
            self.success = nn.Sequential(nn.Conv2d(c1, hidden, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1)) if hidden else nn.Conv2d(c1, 1, 1)

    def encode_scene(self, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The scene stream's stage-1 and deep features of (B, 1, P, P) scene inputs."""
        shallow, deep = self.scene_stream(scene)
        return shallow, deep

    def maps(self, scene: torch.Tensor, obj: torch.Tensor, scene_features: tuple[torch.Tensor, torch.Tensor] | None = None) -> DecoderMaps:
        """All output maps for (B, 1, P, P) inputs. ``scene_features`` (from
        :meth:`encode_scene` of ``b`` scenes, ``B`` a multiple of ``b``) replaces the scene
        stream: object ``j`` of the batch is fused with scene ``j % b``, so K objects of one
        observation over 16 rotations need the scene stream only for the 16."""
        size = obj.shape[-2:]
        scene_shallow, scene_deep = scene_features if scene_features is not None else self.encode_scene(scene)
        object_shallow, object_deep = self.object_stream(obj)
        repeats = object_deep.shape[0] // scene_deep.shape[0]
        if repeats * scene_deep.shape[0] != object_deep.shape[0]:
            raise ValueError(f"{object_deep.shape[0]} object inputs cannot share {scene_deep.shape[0]} scene features")
        if repeats > 1:
            scene_shallow, scene_deep = scene_shallow.repeat(repeats, 1, 1, 1), scene_deep.repeat(repeats, 1, 1, 1)
        fused = self.fuse(torch.cat([scene_deep, object_deep], dim=1))
        fused = F.interpolate(fused, size=scene_shallow.shape[-2:], mode="bilinear", align_corners=False)
        refined = self.refine(torch.cat([fused, scene_shallow, object_shallow], dim=1))
        heads = self.out(refined) if self.success is None else torch.cat([self.out(refined), self.success(refined)], dim=1)
        out = upsample(heads, (int(size[0]), int(size[1])), self.config.upsample)
        return DecoderMaps(out[:, 0], torch.sigmoid(out[:, 1]), None if self.success is None else out[:, 2])

    def forward(self, scene: torch.Tensor, obj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        maps = self.maps(scene, obj)
        return maps.logits, maps.aperture


@functools.lru_cache(maxsize=8)
def _cubic_matrix(size_in: int, size_out: int) -> np.ndarray:
    """(size_out, size_in) weights of 1-D cubic convolution (A = -0.75, half-pixel centres,
    indices clamped at the borders): the interpolation ``F.interpolate(mode="bicubic",
    align_corners=False)`` applies along each axis."""
    a, scale = -0.75, size_in / size_out
    matrix = np.zeros((size_out, size_in), dtype=np.float64)
    for i in range(size_out):
        source = scale * (i + 0.5) - 0.5
        first = math.floor(source)
        t = source - first
        weights = (
            ((a * (t + 1) - 5 * a) * (t + 1) + 8 * a) * (t + 1) - 4 * a,
            ((a + 2) * t - (a + 3)) * t * t + 1,
            ((a + 2) * (1 - t) - (a + 3)) * (1 - t) * (1 - t) + 1,
            ((a * (2 - t) - 5 * a) * (2 - t) + 8 * a) * (2 - t) - 4 * a,
        )
        for offset, weight in zip(range(-1, 3), weights):
            matrix[i, min(max(first + offset, 0), size_in - 1)] += weight
    matrix = matrix.astype(np.float32)
    matrix.flags.writeable = False
    return matrix


def upsample(maps: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """(B, C, h, w) -> (B, C, *size), ``mode`` "bicubic" or "bilinear" (half-pixel centres).

    Bicubic is computed as two small matrix products with the separable cubic weights rather
    than with ``F.interpolate``: the same interpolation (tests/executors/test_fcn.py compares
    them), but PyTorch's CPU bicubic kernel took 5.4 ms of a 49 ms decoder plan for the 16 x 2
    maps of 36 x 36 -> 144 x 144 on 2 threads, and the products a fraction of that."""
    if mode != "bicubic":
        return F.interpolate(maps, size=size, mode=mode, align_corners=False)
    # The cache holds numpy arrays: a tensor made under ``torch.inference_mode`` (planning)
    # could not take part in a later training step's autograd graph.
    rows = torch.tensor(_cubic_matrix(maps.shape[-2], size[0]), dtype=maps.dtype)
    cols = torch.tensor(_cubic_matrix(maps.shape[-1], size[1]), dtype=maps.dtype)
    return rows @ maps @ cols.T


def conditioning_heights(obs: Observation, index: int, condition: str) -> np.ndarray:
    """(H, W) float32 heights in metres the second stream sees (``FCNConfig.condition``):
    object ``index`` alone, or the target (its visible cells, else its reference at the prior)."""
    if condition == "object":
        return np.where(obs.masks[index], obs.heightmap, 0.0).astype(np.float32)
    if obs.target_index is not None:
        return np.where(obs.masks[obs.target_index], obs.heightmap, 0.0).astype(np.float32)
    return paste_reference(obs.target_reference, obs.shape, obs.target_prior_px)


def rotated_inputs(obs: Observation, index: int, config: FCNConfig, bins: range | list[int] = range(N_ROTATIONS)) -> tuple[torch.Tensor, torch.Tensor, Any]:
    """Scene and conditioning inputs (len(bins), 1, P, P) in each bin's frame, and the padding."""
    scenes, padding = rotated_scene_inputs(obs, config, bins)
    return scenes, conditioning_inputs(obs, index, config, bins), padding


def rotated_scene_inputs(obs: Observation, config: FCNConfig, bins: range | list[int] = range(N_ROTATIONS)) -> tuple[torch.Tensor, Any]:
    """The scene stream's inputs (len(bins), 1, P, P) in each bin's frame, from the
    observation's :func:`~unveiler.perception.rotation.rotated_scene` (rotated once per
    observation), and the padding."""
    scene = rotated_scene(obs)
    return torch.from_numpy(np.stack([scene.normalised(k, config.max_height) for k in bins])[:, None]), scene.padding


def conditioning_inputs(obs: Observation, index: int, config: FCNConfig, bins: range | list[int] = range(N_ROTATIONS)) -> torch.Tensor:
    """The second stream's inputs (len(bins), 1, P, P): :func:`conditioning_heights` of object
    ``index``, normalised, padded and turned to each bin's frame."""
    obj, _ = pad_for_rotation(normalise_heightmap(conditioning_heights(obs, index, config.condition), config.max_height))
    return torch.from_numpy(np.stack([rotate_to_bin(obj, k, "linear") for k in bins])[:, None])


@dataclass(frozen=True)
class _Scored:
    """One object's checked ranking maps: ``maps`` (16, H, W) float32 in the heightmap frame,
    -inf where a check vetoes the start; ``aperture`` (16, P, P) the network's aperture
    fractions (:meth:`widths` in metres) and ``success`` (16, P, P) success logits (or None) in
    the rotated frames."""

    obs: Observation
    maps: np.ndarray
    aperture: np.ndarray
    success: np.ndarray | None
    padding: Any
    info: dict[str, Any]

    def widths(self, rotation_bin: int, gripper: GripperSpec) -> np.ndarray:
        """(P, P) float32 apertures in metres in bin ``rotation_bin``'s frame."""
        return _widths(self.aperture[rotation_bin], gripper)


def _widths(aperture: np.ndarray, gripper: GripperSpec) -> np.ndarray:
    """Apertures in metres from the network's fractions of the gripper's range (any shape;
    float32, elementwise, so a part of the map gives the same values as the whole)."""
    widths: np.ndarray = (gripper.aperture_min + aperture * (gripper.aperture_max - gripper.aperture_min)).astype(np.float32)
    return widths


SHIPPED_WEIGHTS = {
    ("object", "compact"): "fcn-compact.safetensors",
    ("target", "compact"): "fcn-ppg.safetensors",
    ("object", "household"): "fcn-household.safetensors",
    ("target", "household"): "fcn-ppg-household.safetensors",
}
"""The shipped decoder for each (condition, gripper preset): the decoder learns apertures as a
fraction of its gripper's range and where its fingers fit, so each gripper has its own."""


def default_weights(condition: str = "object", gripper: GripperSpec | None = None) -> Path:
    """The shipped decoder weights for ``condition`` and ``gripper`` (:data:`SHIPPED_WEIGHTS`;
    a gripper that is none of the presets gets the compact gripper's)."""
    preset = next((name for name, spec in GRIPPERS.items() if spec == gripper), "compact")
    name = SHIPPED_WEIGHTS.get((condition, preset), SHIPPED_WEIGHTS[("object", "compact")])
    return Path(str(resources.files("unveiler.assets") / "weights" / name))


@register_executor("fcn")
class FCNExecutor:
    """The Action Decoder as an Executor: all 16 rotations in one batched pass.

    Args:
        weights: a checkpoint path; None loads the shipped compact weights.
        config: ``"compact"``, ``"paper"`` or an :class:`FCNConfig`.
        gripper: aperture limits the aperture map is squashed into.
        allow_random: build an untrained network when there are no weights.
        seed: seeds the untrained network's initialisation (torch's global random state is
            left as it was; torch's threads are the caller's, ``torch.set_num_threads``).
        collision_check: veto starts whose fingers or palm would collide (module docstring).
        descent_margin: the collision check's clearance in metres (the analytic planner's).
        avoid_repeats: veto starts already tried on an unchanged scene this episode
            (:mod:`unveiler.executors.memory`); ``reset()`` starts an episode.
        edge_margin: metres; an object that comes within it of a workspace edge is not pushed
            toward that edge (rotation bins within 60 degrees of the edge's outward normal are
            vetoed), so a misplaced finger cannot shove it off the table. 0 turns it off.
            Measured with the shipped SRE on the 100 shipped cases of each 9-12 condition
            (partial / full occlusion): off 89 / 96 % completion with 14 targets pushed off the
            table, 0.05 m 93 / 96 % (7), 0.08 m 95 / 96 % (6). The value was chosen on those
            evaluation cases (two values tried); checked afterwards on 100 training-split scenes
            per condition (seen objects, scene seeds 900000-900099 partial, 901000-901099 full):
            off 90 / 93 %, 0.05 m 95 / 92 %, 0.08 m 96 / 92 %, 0.12 m 96 / 94 %. (Those figures
            are for the bilinear decoder shipped before.)
        target_guard_margin: metres; while the visible target comes within it of a workspace
            edge, starts whose fingers would sweep over the target are vetoed (module
            docstring). 0 (default) turns it off.
        rank_by: with a success head, what the argmax is taken over: ``"product"`` (default)
            the predicted success probability times the imitation softmax, ``"success"`` the
            probability alone, ``"imitation"`` the imitation logits, as a decoder without the
            head always does. The head is trained at executed starts only, one per attempt, so
            away from starts like the executed ones its map is not learned: measured with the
            oracle selector on 100 tuning cases per 9-12 condition (validation seeds, seen
            objects), the first outcome-trained decoder ranked by success alone lifted 0 % of
            its attempts (completion 4 / 3 %, partial / full), by the product 45.3 / 42.3 %
            (93 / 96 %), by its imitation map 45.0 / 42.3 % (92 / 97 %), the shipped
            imitation-only decoder 44.4 / 47.5 % (90 / 94 %) (``runs/top1-compact-r1``).
        gripper_check: refuse weights trained for a gripper preset of another aperture range
            (the aperture map is a fraction of the training gripper's range). False lets a
            decoder of one gripper drive another, e.g. as the first exploration prior for a
            gripper that has no decoder yet.
        reach_check: "no valid action" for an object no taller than the grasp height, and veto
            the starts whose fingers would close on none of the selected object (module
            docstring; object-conditioned decoders only). Measured on the shipped weights,
            every object of 200 synthetic scenes (``unveiler.synthetic.random_scene``) planned
            with and without it: 3-12 objects, 30 % hidden targets: 0 of 1,487 grasps changed;
            8-16 objects, spread 0.09 m, 50 % hidden: 5 of 2,391 changed (0.2 %), none became
            "no valid action"; sizes scaled 0.4-1.6 and heights 5-90 mm: 187 of 1,487 (12.6 %)
            became "no valid action" (objects below the 15 mm grasp height), 2 changed. It
            costs about 1-5 ms per plan.
        start_offset: metres; every push-grasp of the network's map moved this far along its
            push direction (rounded to whole cells; negative moves it back): the action the
            network predicts at a start is executed from the start that far ahead, with the
            aperture and success probability predicted for the start it came from, and the
            checks judge it where it goes down. 0 (default) takes the map as it is.
        aperture_margin: metres added to every aperture the network predicts (within the
            gripper's limits), before the checks. 0 (default) adds none. Why both exist: in
            the grasp ceiling's samples of the compact tuning cases, the decoder's push-grasps
            that start more than 2.5 mm further along the push than the planner's own lifted
            the named object 10.1 points more often than the others of the same state (se
            1.7, 178 states), and those more than 1 mm wider 6.6 points more (se 2.1). With
            the compact outcome decoder, 5 mm and 8 mm (chosen on 200 tuning cases among nine
            pairs and confirmed on 200 others) lifted the named object on 57.3 / 47.3 % of the
            attempts at 9-12 shipped objects (partial / full occlusion) against 45.9 / 43.4 %
            (``reports/execution-aware/moved-actions-compact``); on the household tuning cases
            the same move lost 22 points of completion at full occlusion, so it is the compact
            default planner's alone.
        move_only_target: move the push-grasps of the visible target only (the obstacles'
            are taken as the network predicts them).
        inner_clearance: metres the collision check grows each finger's descent footprint
            inward, toward the other finger (rounded up to whole cells, never past the centre
            row; with ``collision_check`` only, recorded as ``info["inner_clearance_m"]``); 0
            (default) checks the cells the fingers cover and their outward and along-the-push
            margin only. Why:
            a heightmap cell reads the height of the surface at its sampled points, so an
            object edge that ends in the outer part of the cell next to a finger's inner face
            can read as table. Replayed with pybullet's contact points during the descent
            (``reports/execution-aware/tuning-inner-clearance/where_collisions_touch.py``), 20
            of the household default planner's first collisions in 26 tuning episodes came on
            a finger's inner face, within 2 mm of half the aperture.
            On 100 household tuning cases per 9-12 condition (partial / full occlusion), 5 mm
            halved the collisions (46 -> 22) but the next-ranked starts missed more (114 -> 151)
            and completion did not change (84 / 82 % against 82 / 88 %; 10 mm: 84 / 88 %), so it
            is off in every default (``reports/execution-aware/tuning-inner-clearance``).
        overrides: FCNConfig fields changed from the named configuration, e.g.
            ``fcn[stem_stride=2,weights=...]`` in a policy name.
    """

    def __init__(
        self,
        weights: str | os.PathLike[str] | None = None,
        config: str | FCNConfig = "compact",
        gripper: GripperSpec | None = None,
        allow_random: bool = False,
        seed: int = 0,
        collision_check: bool = True,
        descent_margin: float = 0.005,
        avoid_repeats: bool = True,
        edge_margin: float = 0.08,
        target_guard_margin: float = 0.0,
        reach_check: bool = True,
        rank_by: str = "product",
        gripper_check: bool = True,
        start_offset: float = 0.0,
        aperture_margin: float = 0.0,
        move_only_target: bool = False,
        inner_clearance: float = 0.0,
        **overrides: Any,
    ) -> None:
        weights = optional_path("weights", weights)
        if gripper is not None and not isinstance(gripper, GripperSpec):
            raise OptionError(f"gripper must be a GripperSpec or None, got {gripper!r} ({type(gripper).__name__})")
        self.gripper = gripper or GripperSpec()
        condition = config.condition if isinstance(config, FCNConfig) else overrides.get("condition", "object")
        default = default_weights(condition, self.gripper)
        if not isinstance(config, FCNConfig):
            # A decoder trained on outcomes carries a success head: its fields come from the
            # checkpoint, so that ``fcn[weights=...]`` loads it without naming them.
            for key in CHECKPOINT_FIELDS:
                value = checkpoint_field(weights, default, key, getattr(FCNConfig(), key))
                if key not in overrides and value != getattr(FCNConfig(), key):
                    overrides = {**overrides, key: value}
        self.config = resolve_config(config, fcn_config, FCNConfig, overrides, "decoder")
        self.rank_by = one_of("rank_by", rank_by, RANK_BY)
        self.collision_check = boolean("collision_check", collision_check)
        # A target-conditioned decoder (``ppg``) is not told which object to grasp: what it
        # push-grasps to reach the target is its own call, so there is no selected object to reach.
        self.reach_check = boolean("reach_check", reach_check) and self.config.condition == "object"
        self.descent_margin = non_negative_number("descent_margin (metres)", descent_margin)
        self.edge_margin = non_negative_number("edge_margin (metres)", edge_margin)
        self.target_guard_margin = non_negative_number("target_guard_margin (metres)", target_guard_margin)
        self.start_offset = real_number("start_offset (metres)", start_offset, minimum=-0.05, maximum=0.05)
        self.aperture_margin = real_number("aperture_margin (metres)", aperture_margin, minimum=-0.05, maximum=0.05)
        self.move_only_target = boolean("move_only_target", move_only_target)
        self.inner_clearance = real_number("inner_clearance (metres)", inner_clearance, minimum=0.0, maximum=0.05)
        self.tried = TriedStarts() if boolean("avoid_repeats", avoid_repeats) else None
        # The last observation's rotated scene and its scene-stream inputs and features
        # (:meth:`_scene_features`); one entry, so memory stays bounded however many
        # observations a caller keeps.
        self._last_scene: tuple[RotatedScene, torch.Tensor, tuple[torch.Tensor, torch.Tensor]] | None = None
        allow_random, seed = boolean("allow_random", allow_random), integer("seed", seed)
        self.network = seeded_network(lambda: FCNNetwork(self.config), seed)
        self.metadata = load_for_inference(self.network, weights, default, KIND, self.config.to_dict(), allow_random, "unveiler train decoder", LEGACY_FIELDS)
        # Checkpoints from before grippers had names were trained for the compact gripper.
        trained_name = str(self.metadata.get("gripper", "compact"))
        trained_for, g = GRIPPERS.get(trained_name), self.gripper
        is_file = "weights" not in self.metadata  # not a random initialisation
        if (
            boolean("gripper_check", gripper_check)
            and is_file
            and trained_for is not None
            and (trained_for.aperture_min, trained_for.aperture_max) != (g.aperture_min, g.aperture_max)
        ):
            # The aperture map is a fraction of the training gripper's range: another range
            # would scale every opening.
            raise OptionError(
                f"the decoder weights were trained for the {trained_name!r} gripper (aperture {trained_for.aperture_min}-"
                f"{trained_for.aperture_max} m), not this one ({g.aperture_min}-{g.aperture_max} m); "
                "use weights trained for this gripper (unveiler train decoder --gripper ...)"
            )

    @property
    def predicts_success(self) -> bool:
        """Whether plans carry ``success_probability`` (the network has a success head): what
        the joint decision of :class:`~unveiler.core.policy.FactorisedPolicy` needs."""
        return self.network.success is not None

    def reset(self) -> None:
        """A new episode: forget the starts tried and the last observation's scene features."""
        self._last_scene = None
        if self.tried is not None:
            self.tried.reset()

    def plan(self, obs: Observation, index: int) -> ExecutionPlan:
        plan = self.plan_objects(obs, [index])[0]
        self.note_executed(obs, plan)
        return plan

    def plan_objects(self, obs: Observation, indices: list[int] | tuple[int, ...]) -> list[ExecutionPlan]:
        """One plan per object of ``indices``, from one batched forward pass: the scene stream
        runs once over the 16 rotations, the object stream over ``len(indices) x 16``. Each
        plan is the one :meth:`plan` would give for that object; the episode memory is read (its
        vetoes apply) but not written: :meth:`note_executed` records the plan that is run."""
        return [self._plan_of(scored) for scored in self._score_objects(obs, indices)]

    def note_executed(self, obs: Observation, plan: ExecutionPlan) -> None:
        """Remember ``plan``'s start as tried on this scene (the repeat veto), when it has one."""
        if self.tried is not None and plan.grasp is not None:
            self.tried.remember(obs, plan.grasp)

    def sample(self, obs: Observation, index: int, rng: np.random.Generator, temperature: float = 1.0) -> ExecutionPlan:
        """A push-grasp for object ``index`` drawn from the softmax of its ranking map divided by
        ``temperature`` over the starts that pass every check (exploration,
        :mod:`unveiler.training.outcomes`); the memory is not written."""
        if not temperature > 0:
            raise OptionError(f"temperature must be a positive number, got {temperature!r}")
        scored = self._score_objects(obs, [index])[0]
        if isinstance(scored, ExecutionPlan):
            return scored
        finite = np.isfinite(scored.maps)
        weights = np.zeros(scored.maps.shape, dtype=np.float64)
        values = scored.maps[finite].astype(np.float64) / temperature
        weights[finite] = np.exp(values - values.max())
        flat = int(rng.choice(weights.size, p=(weights / weights.sum()).ravel()))
        k, r, c = (int(i) for i in np.unravel_index(flat, weights.shape))
        return self._grasp_plan(scored, k, r, c, {"sampled": True, "temperature": float(temperature)})

    def _score_objects(self, obs: Observation, indices: list[int] | tuple[int, ...]) -> list[_Scored | ExecutionPlan]:
        """Per object, its checked ranking maps (:class:`_Scored`), or the "no valid action"
        plan when none is left."""
        indices = [obs.check_index(i) for i in indices]
        results: list[_Scored | ExecutionPlan | None] = [None] * len(indices)
        g = self.gripper
        to_run = []
        for position, index in enumerate(indices):
            too_low = too_low_reason(obs.heightmap, obs.masks[index], index, g) if self.reach_check else None
            if too_low is not None:
                results[position] = ExecutionPlan.no_valid_action(too_low, executor="fcn", config=self.config.name)
            else:
                to_run.append(position)
        if to_run:
            scene = rotated_scene(obs)
            scenes, features = self._scene_features(obs, scene)
            conditioned = [conditioning_inputs(obs, indices[position], self.config) for position in to_run]
            objects = conditioned[0] if len(conditioned) == 1 else torch.cat(conditioned)
            with torch.inference_mode():
                out = self.network.maps(scenes, objects, features)
            padding = scene.padding
            for j, position in enumerate(to_run):
                rows = slice(j * N_ROTATIONS, (j + 1) * N_ROTATIONS)
                # Contiguous maps: the checks gather the starts in view from them (a view into
                # the network's stacked output channels would be copied whole at every gather).
                success = None if out.success is None else out.success[rows].contiguous().numpy()
                logits, aperture = out.logits[rows].contiguous().numpy(), out.aperture[rows].contiguous().numpy()
                if self._moves(obs, indices[position]):
                    logits, aperture, success = self._moved_actions(logits, aperture, success, obs.pixel_size)
                results[position] = self._checked(obs, indices[position], scene, padding, logits, aperture, success)
        return [r for r in results if r is not None]

    def _scene_features(self, obs: Observation, scene: RotatedScene) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """The scene stream's (16, 1, P, P) inputs and their features (:meth:`FCNNetwork.encode_scene`)
        for ``obs``, whose rotated scene is ``scene``; the last observation's are kept (the
        scene object itself is held, so a new observation never matches an old one's entry), and
        the progress decision's second batched call on the same frame (the selector's pick after
        the target) runs only the object stream. Changing the network's weights between two
        plans of one observation would leave the old features in use: :meth:`reset` drops them."""
        last = self._last_scene
        if last is None or last[0] is not scene:
            scenes, _ = rotated_scene_inputs(obs, self.config)
            with torch.inference_mode():
                features = self.network.encode_scene(scenes)
            last = self._last_scene = (scene, scenes, features)
        return last[1], last[2]

    def _moves(self, obs: Observation, index: int) -> bool:
        """Whether object ``index``'s push-grasps are moved (``start_offset``, ``aperture_margin``,
        ``move_only_target``)."""
        return bool(self.start_offset or self.aperture_margin) and (not self.move_only_target or index == obs.target_index)

    def _moved_actions(
        self, logits: np.ndarray, aperture: np.ndarray, success: np.ndarray | None, pixel_size: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The network's (16, P, P) maps (rotated frames, the push along +col) with every action
        moved ``start_offset`` along its push (whole cells; the cells it leaves read -inf) and
        ``aperture_margin`` added to its aperture (fractions of the gripper's range, kept in
        [0, 1])."""
        cells = round(self.start_offset / pixel_size)
        if cells:
            logits, aperture = _shifted_along_push(logits, cells, -np.inf), _shifted_along_push(aperture, cells, 0.0)
            success = None if success is None else _shifted_along_push(success, cells, -np.inf)
        if self.aperture_margin:
            g = self.gripper
            aperture = np.clip(aperture + np.float32(self.aperture_margin / (g.aperture_max - g.aperture_min)), 0.0, 1.0, dtype=np.float32)
        return logits, aperture, success

    def _checked(
        self,
        obs: Observation,
        index: int,
        scene: RotatedScene,
        padding: Any,
        logits: np.ndarray,
        aperture: np.ndarray,
        success: np.ndarray | None,
    ) -> _Scored | ExecutionPlan:
        """Object ``index``'s network maps ((16, P, P) each, rotated frames) through the checks
        (module docstring): the ranking maps in the heightmap frame, or "no valid action".

        Only the starts in view (:func:`_starts_in_view`) can become actions: the checks test
        those alone, each start at the aperture predicted there, and :class:`_Ranking` keeps
        the ranking there (and what the counts in ``info`` need of the rest of the map)."""
        g = self.gripper
        rank_by = self.rank_by if success is not None else "imitation"
        info: dict[str, Any] = {
            "executor": "fcn",
            "config": self.config.name,
            "collision_check": self.collision_check,
            "reach_check": self.reach_check,
            "rank_by": rank_by,
        }
        if self.inner_clearance and self.collision_check:
            info["inner_clearance_m"] = self.inner_clearance
        if self._moves(obs, index):
            info["moved_actions"] = {"start_offset_m": self.start_offset, "aperture_margin_m": self.aperture_margin}
        unknown = unknown_in_bins(obs)
        if obs.unknown is not None:
            info["unknown_cells"] = int(np.count_nonzero(obs.unknown))
        geometry = FingerGeometry.of(g, obs.pixel_size, self.descent_margin)
        view = _in_view(tuple(obs.shape), padding.size, layout_margin(geometry))
        if self.collision_check:
            view = _collision_view(view, obs.shape, geometry, aperture, g)
        # Without a first veto on every start, the counts below read the rest of the map too;
        # otherwise the ranking is computed at the starts in view alone (a fifth of the map).
        whole_map = not self.collision_check and unknown is None
        ranked = _Ranking(_ranking_values(rank_by, logits, success, None if whole_map else view.starts.at), view.starts, whole_map)
        # Every check reads each start's finger rows at the aperture predicted there: once.
        fingers = functools.cache(lambda: _fingers_at(geometry, view.starts, aperture, g))
        if self.collision_check:
            check = stacked_collision_check(scene, geometry, g, self.descent_margin, unknown)
            free = check.free(_grown_inward(fingers(), self.inner_clearance, obs.pixel_size))
            # The fraction of the whole (16, P, P) map, as free.mean() of the map reads it.
            info["vetoed_fraction"] = float(1.0 - np.count_nonzero(free) / logits.size)
            ranked.keep(free)
            if not ranked.any_finite():
                return ExecutionPlan.no_valid_action("no start in view of the decoder's map is collision-free", **info)
        elif unknown is not None:
            seen = stacked_finger_descent_hits(unknown, fingers()) == 0
            info["unknown_vetoed_fraction"] = float(1.0 - np.count_nonzero(seen) / logits.size)
            ranked.keep(seen)
            if not ranked.any_finite():
                return ExecutionPlan.no_valid_action("every start in view of the decoder's map puts a finger down on a cell no camera saw", **info)
        if self.reach_check:
            before = ranked.count_finite()
            # A start already vetoed stays vetoed whatever it reaches: test the others alone.
            open_starts = ranked.open()
            ranked.keep(self._reach_hits(graspable_cells(obs.heightmap, obs.masks[index], g), fingers().subset(open_starts, outer=False)), open_starts)
            info["reach_vetoed"] = int(before - ranked.count_finite())
            if not ranked.any_finite():
                return ExecutionPlan.no_valid_action(
                    f"no {'collision-free ' if self.collision_check else ''}start of the decoder's map reaches object {index}: "
                    "at the end of every push its fingers would close on none of it",
                    **info,
                )
        if self.edge_margin > 0:
            toward_edge = bins_toward_near_edges(obs.masks[index], obs.pixel_size, self.edge_margin)
            if toward_edge.all():  # an object near every edge keeps every bin
                toward_edge[:] = False
            ranked.veto_bins(toward_edge)
            info["edge_vetoed_bins"] = [int(k) for k in np.flatnonzero(toward_edge)]
        if self.target_guard_margin > 0 and obs.target_index is not None:
            target = obs.masks[obs.target_index] & (obs.heightmap > g.grasp_height)
            if target.any() and min(edge_gaps(target, obs.pixel_size)) < self.target_guard_margin:
                open_starts = ranked.open()
                sweeps = stacked_finger_sweep_hits(to_bin_frames(target), fingers().subset(open_starts)) > 0
                guarded = ranked.copy()
                guarded.veto(sweeps, open_starts)
                # Where every start left sweeps the target, the guard stands down.
                info["target_guard"] = guarded.any_finite()
                ranked = guarded if info["target_guard"] else ranked
        # Starts outside the workspace are not actions: they read as -inf in the heightmap frame.
        maps = ranked.maps(view.read)
        if self.tried is not None:
            maps, info["tried_starts"] = self.tried.veto(obs, maps)
        if not np.isfinite(maps).any():
            return ExecutionPlan.no_valid_action(
                "every start of the decoder's map that passes its checks points toward a near table edge or was tried on this scene", score_maps=maps, **info
            )
        return _Scored(obs, maps, aperture, success, padding, info)

    def _plan_of(self, scored: _Scored | ExecutionPlan) -> ExecutionPlan:
        """The argmax of the checked ranking maps."""
        if isinstance(scored, ExecutionPlan):
            return scored
        k, r, c = (int(i) for i in np.unravel_index(int(np.argmax(scored.maps)), scored.maps.shape))
        return self._grasp_plan(scored, k, r, c, {})

    def _grasp_plan(self, scored: _Scored, k: int, r: int, c: int, extra: dict[str, Any]) -> ExecutionPlan:
        """The push-grasp from start (r, c) at rotation bin k, with the aperture (and, with a
        success head, the success probability) the network predicts there; with moved actions
        (``start_offset``, ``aperture_margin``) the aperture, widened, and the probability
        the network predicted for the start the action was moved from."""
        g = self.gripper
        # Only the chosen start's aperture (and success) is needed: read the pixel of bin k's map
        # that turning it back puts at (r, c) (nearest neighbour; the fill outside the map).
        source = int(_read_in_view(scored.obs.shape)[k, r, c])
        aperture = float(scored.widths(k, g).reshape(-1)[source]) if source >= 0 else float(np.float32(g.aperture_min))
        info = {**scored.info, **extra}
        if scored.success is not None:
            success_logit = float(scored.success[k].reshape(-1)[source]) if source >= 0 else -math.inf
            info["success_probability"] = float(1.0 / (1.0 + math.exp(-success_logit))) if np.isfinite(success_logit) else 0.0
        x, y = scored.obs.workspace.pixel_to_world((r, c))
        grasp = PushGrasp((x, y), bin_angle(k), aperture, pixel=(r, c), rotation_bin=k)
        return ExecutionPlan(grasp, score_maps=scored.maps, info=info)

    def _reach_hits(self, cells: np.ndarray, fingers: StackedFingers) -> np.ndarray:
        """(n,) bool per start of ``fingers``: at the end of the push, at the start's aperture,
        some of ``cells`` ((H, W) bool, the selected object's graspable cells) lies between the
        finger pads (:func:`~unveiler.executors.footprints.capture_hits`)."""
        hits: np.ndarray = stacked_capture_hits(to_bin_frames(cells), fingers) > 0
        return hits

    def _all_fingers(self, shape: tuple[int, int], widths: np.ndarray, pixel_size: float) -> StackedFingers:
        """Every start in view of (16, P, P) maps for an (H, W) = ``shape`` heightmap, at the
        apertures ``widths`` (metres) predicts there."""
        geometry = FingerGeometry.of(self.gripper, pixel_size, self.descent_margin)
        starts = _in_view(tuple(shape), widths.shape[-1], layout_margin(geometry)).starts
        inner, outer = geometry.finger_rows(widths.reshape(-1).take(starts.at))
        return StackedFingers(geometry, starts, inner, outer)

    def _reaches(self, cells: np.ndarray, widths: np.ndarray, pixel_size: float) -> np.ndarray:
        """(16, P, P) bool in each bin's frame: :meth:`_reach_hits` at every start in view, at
        the aperture ``widths`` ((16, P, P) metres) predicts there; False elsewhere."""
        fingers = self._all_fingers(cells.shape, widths, pixel_size)
        return _on_starts(fingers, self._reach_hits(cells, fingers))

    def _sweeps_over(self, cells: np.ndarray, widths: np.ndarray, pixel_size: float) -> np.ndarray:
        """(16, P, P) bool in each bin's frame: a finger would pass over ``cells`` ((H, W)
        bool) during the push from that start, at the aperture ``widths`` predicts there."""
        fingers = self._all_fingers(cells.shape, widths, pixel_size)
        return _on_starts(fingers, stacked_finger_sweep_hits(to_bin_frames(cells), fingers) > 0)


def _shifted_along_push(maps: np.ndarray, cells: int, fill: float) -> np.ndarray:
    """(16, P, P) maps moved ``cells`` columns toward +col (the push direction of every bin's
    frame; negative moves them back), ``fill`` where nothing moved in."""
    if cells == 0:
        return maps.copy()
    moved = np.full_like(maps, fill)
    if cells > 0:
        moved[..., cells:] = maps[..., :-cells]
    else:
        moved[..., :cells] = maps[..., -cells:]
    return moved


def _fingers_at(geometry: FingerGeometry, starts: StackedStarts, aperture: np.ndarray, gripper: GripperSpec) -> StackedFingers:
    """``starts`` with their finger rows at the aperture the network predicts at each
    (``aperture``, (16, P, P) fractions of the gripper's range)."""
    inner, outer = geometry.finger_rows(_widths(aperture.reshape(-1).take(starts.at), gripper))
    return StackedFingers(geometry, starts, inner, outer)


def _grown_inward(fingers: StackedFingers, clearance: float, pixel_size: float) -> StackedFingers:
    """``fingers`` with each finger's footprint grown ``clearance`` metres toward the other
    (whole cells, rounded up; the rows between the fingers never go below the centre row), for
    the collision check (``FCNExecutor(inner_clearance=)``); ``fingers`` itself without one."""
    cells = math.ceil(clearance / pixel_size - 1e-9)
    if cells <= 0:
        return fingers
    return StackedFingers(fingers.geometry, fingers.starts, np.maximum(fingers.inner - cells, 0), fingers.outer)


def _on_starts(fingers: StackedFingers, values: np.ndarray) -> np.ndarray:
    """(16, P, P) bool in each bin's frame: ``values`` ((n,) bool) at the starts of ``fingers``,
    False at every other start."""
    result = np.zeros(N_ROTATIONS * fingers.size * fingers.size, dtype=bool)
    result[fingers.at] = values
    return result.reshape(N_ROTATIONS, fingers.size, fingers.size)


def _ranking_values(rank_by: str, logits: np.ndarray, success: np.ndarray | None, at: np.ndarray | None) -> np.ndarray:
    """What the argmax is taken over (``rank_by``, imitation where there is no ``success``),
    from (16, P, P) imitation and success logits: the whole map when ``at`` is None, else its
    values at the flat indices ``at``, (S,). Elementwise, so both give the same values there."""
    if at is not None:
        logits = logits.reshape(-1).take(at)
        success = None if success is None else success.reshape(-1).take(at)
    if rank_by == "success" and success is not None:
        return success
    if rank_by == "product" and success is not None:
        # log P(success) + the imitation logit: the argmax of P(success | a) * pi_imit(a)
        # (the softmax's normaliser is the same for every start of the object). torch's
        # vectorised log-sigmoid: numpy's logaddexp took 1.1 ms for the 70,000 starts in view.
        product: np.ndarray = (F.logsigmoid(torch.from_numpy(success)) + torch.from_numpy(logits)).numpy()
        return product
    return logits


class _Ranking:
    """One object's ranking map at the starts the checks test (:class:`_InView`), through the
    checks' vetoes.

    ``values`` (S,) are the map at ``starts.at``. The checks only veto those starts and the maps
    turned back read nothing else, but the map's counts of finite starts (``reach_vetoed``, the
    target guard's test) also count the other starts while nothing has vetoed them: with
    ``whole_map`` the finite values the rest of the map holds are counted per bin.

    Args:
        ranking: (16, P, P) the whole ranking map with ``whole_map``, else (S,) its values at
            ``starts.at`` (:func:`_ranking_values`).
        starts: the starts tested.
        whole_map: count the rest (no check will first veto every start).
    """

    def __init__(self, ranking: np.ndarray, starts: StackedStarts, whole_map: bool) -> None:
        self.starts = starts
        expected = (N_ROTATIONS * starts.size * starts.size,) if whole_map else starts.at.shape
        if ranking.reshape(-1).shape != expected:
            raise ValueError(f"the ranking has {ranking.size} values, the starts need {expected[0]} ({'whole map' if whole_map else 'one per start'})")
        self.values: np.ndarray = ranking.reshape(-1).take(starts.at) if whole_map else ranking
        self.outside = np.zeros(N_ROTATIONS, dtype=np.int64)
        if whole_map:
            bounds = starts.bounds
            in_view = np.concatenate([[0], np.cumsum(np.isfinite(self.values))])
            self.outside = np.isfinite(ranking).reshape(N_ROTATIONS, -1).sum(axis=1) - (in_view[bounds[1:]] - in_view[bounds[:-1]])

    def copy(self) -> _Ranking:
        other = object.__new__(_Ranking)
        other.starts, other.values, other.outside = self.starts, self.values.copy(), self.outside.copy()
        return other

    def open(self) -> np.ndarray:
        """(S,) bool: the starts no check has vetoed yet (not -inf)."""
        opened: np.ndarray = self.values != -np.inf
        return opened

    def keep(self, passes: np.ndarray, tested: np.ndarray | None = None) -> None:
        """A check that only the starts passing it survive (the rest of the map, out of view,
        fails it too): ``passes`` (S,) bool, or one per start of ``tested`` ((S,) bool, every
        start not yet vetoed: the others are -inf already)."""
        if tested is None:
            self.values = np.where(passes, self.values, -np.inf).astype(self.values.dtype, copy=False)
        else:
            self.veto(~passes, tested)
        self.outside[:] = 0

    def veto(self, fails: np.ndarray, tested: np.ndarray) -> None:
        """A check that vetoes the starts of ``tested`` ((S,) bool) where ``fails`` (one per
        tested start) holds, and nothing else."""
        values = self.values.copy()
        values[np.flatnonzero(tested)[fails]] = -np.inf
        self.values = values

    def veto_bins(self, bins: np.ndarray) -> None:
        """Veto every start of the bins where ``bins`` ((16,) bool) holds."""
        if not bins.any():
            return
        values, bounds = self.values.copy(), self.starts.bounds
        for k in np.flatnonzero(bins):
            values[bounds[k] : bounds[k + 1]] = -np.inf
        self.values = values
        self.outside[bins] = 0

    def count_finite(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.values)) + self.outside.sum())

    def any_finite(self) -> bool:
        return bool(self.outside.any() or np.isfinite(self.values).any())

    def maps(self, read: np.ndarray) -> np.ndarray:
        """(16, H, W) float32 in the heightmap frame: the values turned back (``read`` from
        :class:`_InView`), -inf where a map turned back reads from outside every start."""
        padded = np.empty(self.values.size + 1, dtype=np.float32)
        padded[:-1] = self.values
        padded[-1] = -np.inf
        maps: np.ndarray = padded.take(read)
        return maps


def collision_free(
    scene: RotatedScene,
    rotation_bin: int,
    aperture: float | np.ndarray,
    gripper: GripperSpec,
    pixel_size: float,
    descent_margin: float,
    at: np.ndarray | None = None,
    unknown: np.ndarray | None = None,
) -> np.ndarray:
    """The decoder's collision filter in bin ``rotation_bin``'s frame: whether the fingers, at
    ``aperture`` metres (one for every start, or one per start of ``at``), and the palm descend
    free and the fingers stay on the workspace (:class:`~unveiler.executors.footprints.CollisionCheck`
    with a ``descent_margin`` metres clearance). (P, P) bool, or one per start of ``at`` (flat
    pixel indices). Training masks its cross-entropy with it (``TrainConfig.collision_mask``).
    ``unknown``: the same observation's :func:`~unveiler.executors.footprints.unknown_in_bins`
    ((16, P, P), blocked for the fingers), or None when every cell was observed."""
    geometry = FingerGeometry.of(gripper, pixel_size, descent_margin)
    inner, outer = geometry.finger_rows(aperture)
    return collision_check(scene, rotation_bin, geometry, gripper, descent_margin, unknown).free(inner, outer, at)


def bins_toward_near_edges(mask: np.ndarray, pixel_size: float, margin: float) -> np.ndarray:
    """(16,) bool: rotation bins whose push direction lies within 60 degrees of the outward
    normal of a workspace edge that the object (``mask``, (H, W) bool) comes within ``margin``
    metres of. Row 0 is the +y edge, the last column the +x edge (DESIGN's pixel convention)."""
    vetoed = np.zeros(N_ROTATIONS, dtype=bool)
    for gap, normal in zip(edge_gaps(mask, pixel_size), _EDGE_NORMALS):
        if gap < margin:
            vetoed |= _PUSH_DIRECTIONS @ np.asarray(normal) > 0.5 + 1e-9
    return vetoed


def edge_gaps(mask: np.ndarray, pixel_size: float) -> tuple[float, float, float, float]:
    """Metres between the object (``mask``, (H, W) bool, not empty) and the +x, -x, +y and -y
    workspace edges (the order of ``_EDGE_NORMALS``). Row 0 is the +y edge, the last column the
    +x edge (DESIGN's pixel convention)."""
    rows, cols = np.nonzero(mask)
    h, w = mask.shape
    return ((w - 1 - cols.max()) * pixel_size, cols.min() * pixel_size, rows.min() * pixel_size, (h - 1 - rows.max()) * pixel_size)


# Outward normals (x, y) of the +x, -x, +y and -y workspace edges.
_EDGE_NORMALS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))

# (16, 2) unit push directions (x, y) of the rotation bins.
_PUSH_DIRECTIONS = np.array([(np.cos(bin_angle(k)), np.sin(bin_angle(k))) for k in range(N_ROTATIONS)])


@functools.lru_cache(maxsize=8)
def _read_in_view(shape: tuple[int, int]) -> np.ndarray:
    """(16, H, W) int64, read-only: for each pixel of the (H, W) = ``shape`` heightmap and each
    bin, the flat index of the (P, P) rotated-frame pixel that turning the maps back
    (:func:`unrotate_score_maps`, nearest neighbour) and cropping read there, -1 where it reads
    from outside the map."""
    _, padding = pad_for_rotation(np.zeros(shape, dtype=np.float32))
    index = np.arange(padding.size * padding.size, dtype=np.float32).reshape(padding.size, padding.size)
    read = padding.crop(unrotate_score_maps(np.stack([index] * N_ROTATIONS), fill=-1.0)).astype(np.int64)
    read.flags.writeable = False
    return read


@functools.lru_cache(maxsize=8)
def _starts_in_view(shape: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Per rotation bin, the flat indices of the (P, P) rotated-frame pixels that turning the
    maps back (:func:`unrotate_score_maps`, nearest neighbour) and cropping read: every other
    pixel of a bin's map is thrown away."""
    read = _read_in_view(shape)
    starts = tuple(np.unique(bin_read[bin_read >= 0]).astype(np.int32) for bin_read in read)
    for bin_starts in starts:  # shared by every caller through the cache
        bin_starts.flags.writeable = False
    return starts


class _InView(NamedTuple):
    """The starts the checks test (:class:`~unveiler.executors.footprints.StackedStarts`), and
    ``read`` (16, H, W) int64: where in them each pixel of the maps turned back and cropped
    reads (``len(starts.at)`` where it reads from outside every start)."""

    starts: StackedStarts
    read: np.ndarray


def _in_view_of(at: np.ndarray, shape: tuple[int, int], size: int, margin: int) -> _InView:
    """:class:`_InView` of the starts ``at`` (ascending flat indices into (16, P, P) maps, P =
    ``size``) of an (H, W) = ``shape`` heightmap; the maps turned back read -inf where they read
    a start that is not among them."""
    starts = StackedStarts.of(at, size, margin)
    read = _read_in_view(shape)
    wanted = np.where(read >= 0, read + (np.arange(N_ROTATIONS, dtype=np.int64) * size * size)[:, None, None], -1)
    position = np.minimum(np.searchsorted(starts.at, wanted), max(starts.at.size - 1, 0))
    found = (read >= 0) & (starts.at[position] == wanted) if starts.at.size else np.zeros(read.shape, dtype=bool)
    position = np.where(found, position, starts.at.size)
    position.flags.writeable = False
    return _InView(starts, position)


def _collision_view(view: _InView, shape: tuple[int, int], geometry: FingerGeometry, aperture: np.ndarray, gripper: GripperSpec) -> _InView:
    """The starts of ``view`` the collision check can pass at all for these aperture maps
    ((16, P, P) fractions): a start whose fingers leave the workspace at the narrowest aperture
    of the maps leaves it at every aperture of them (the finger rows grow with the aperture),
    so it is vetoed whatever else holds and is not tested; the maps read -inf there, as the
    check would have left them."""
    narrowest = aperture.min()
    if not 0.0 <= narrowest <= 1.0:  # NaN, or maps that are not fractions: test every start
        return view
    _, outer = geometry.finger_rows(_widths(np.asarray(narrowest), gripper))
    return _reachable_starts(shape, view.starts.size, view.starts.margin, geometry, int(outer))


@functools.lru_cache(maxsize=16)
def _reachable_starts(shape: tuple[int, int], size: int, margin: int, geometry: FingerGeometry, outer: int) -> _InView:
    """The starts of :func:`_in_view` whose fingers stay on the workspace for finger rows
    ``outer`` (:func:`~unveiler.executors.footprints._workspace_limits`)."""
    view = _in_view(shape, size, margin)
    limits = _workspace_limits(shape, geometry).reshape(-1).take(view.starts.at)
    return _in_view_of(view.starts.at[limits >= outer], shape, size, margin)


@functools.lru_cache(maxsize=8)
def _in_view(shape: tuple[int, int], size: int, margin: int) -> _InView:
    """:func:`_starts_in_view` of every bin of (``size``, ``size``) maps as one
    :class:`_InView` (bin k's start ``at`` becomes ``k * size * size + at``), laid out for row
    sums with ``margin``: the starts every check tests."""
    used = _starts_in_view(shape)
    return _in_view_of(np.concatenate([k * size * size + np.asarray(bin_starts, dtype=np.int64) for k, bin_starts in enumerate(used)]), shape, size, margin)
