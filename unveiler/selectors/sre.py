"""The Spatial Relationship Encoder (the paper's Section IV-A): config, network and selector.

Inputs, each a one-channel height image replicated to three channels and normalised as
ImageNet images (:func:`unveiler.perception.to_network_input`): the scene heightmap padded to
``input_size`` (144 for the default 100 x 100 heightmap), the target reference pasted into
the same frame at the target's approximate location (``SREConfig.target_input``), and one
``"frame"`` crop per object (its heights alone in the full frame,
so position is kept; see :mod:`unveiler.perception.crops`).

Network (one code path for both configurations):

1. a shared ResNet-18 encoder (the project's own, :mod:`unveiler.nn.resnet`) gives each image a
   feature map; it is flattened and an MLP per input type (scene, target, object) maps it to a
   latent vector z_s, z_t, z_i;
2. per-object cross-attention with the target as query, the scene as key and the objects as
   value: q = W_q z_t, k_i = W_k [z_s ; z_i] (the scene seen with object i), v_i = W_v z_i; for
   each head h the score a_hi = q_h . k_hi / sqrt(d_h) gates the value, u_i = concat_h
   sigmoid(a_hi) v_hi. This keeps one token per object (the paper's N x 512 attention output)
   instead of pooling them, and needs no order among objects;
3. a stack of transformer encoder blocks over the object tokens (indirect occlusion: an object
   that blocks a blocker), padded objects masked out of attention;
4. an MLP to one logit per object; padded or invalid objects get -inf. A value head on the
   pooled tokens serves PPO.

No positional encoding anywhere, so the logits are equivariant to the order of the objects.
Ablation switches (the paper's): ``binary_masks`` (object inputs are masks, not depth crops)
and ``multi_obstacle`` (independent sigmoid per object: all obstacles predicted at once).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from unveiler.core.registry import register_selector
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import boolean, integer, optional_path
from unveiler.nn.checkpoints import load_for_inference, resolve_config, seeded_network
from unveiler.nn.resnet import ResNet18
from unveiler.perception import object_crops, placed_target, target_crop, to_network_input

KIND = "sre"
TARGET_INPUTS = ("placed", "reference")
# Config fields newer than some checkpoints, with the value those checkpoints were trained with.
LEGACY_FIELDS = {"target_input": "reference"}


@dataclass(frozen=True)
class SREConfig:
    """Sizes of the SRE. ``paper`` follows the paper (144 x 144 inputs, a standard ResNet-18,
    1024-d latents, 4 blocks of width 512: 79.5 M parameters, for a GPU). ``compact`` is the CPU
    configuration: 96 x 96 inputs, a quarter-width ResNet-18, 128-d tokens, 2 blocks (2.05 M
    parameters). Measured on 2 threads with 12 objects (benchmarks/test_learned_speed.py):
    144 px at width 16 took 34.7 ms, 96 px at width 16 12.1 ms, 96 px at width 8 8.8 ms; 96 / 16
    leaves room for the action decoder within the 50 ms decision budget.

    Attributes:
        input_size: side of every input image in pixels.
        resnet_width: first-stage channels of the ResNet-18 encoder (64 = standard).
        latent_dim: size of z_s, z_t, z_i; mlp_hidden: the per-type MLPs' hidden size.
        model_dim, heads, blocks, ff_dim: the attention and transformer sizes.
        dropout: training dropout (off at inference: the selector calls ``eval()``).
        max_height: metres mapped to 1 before ImageNet normalisation.
        binary_masks, multi_obstacle: the paper's ablation switches (module docstring).
        target_input: ``"placed"`` (default): the target reference pasted into the frame at
            ``obs.target_prior_px`` (:func:`~unveiler.perception.placed_target`), so the query
            says where the target is, in the object crops' frame; ``"reference"``: the reference
            alone, centred (:func:`~unveiler.perception.target_crop`), which says what the target
            looks like but not where it is, so a hidden target's blockers cannot be told.
            Trained alike (oracle-train and oracle-train2, 12 epochs, the best validation loss
            kept), the ``"reference"`` SRE agreed with the oracle on 44 % of the 307 validation
            decisions and the ``"placed"`` one on 58 %; with SRE + FCN on the 50 shipped cases
            of 9-12 objects they completed 47 and 48 of 50 (full occlusion), 42 and 47 of 50
            (partial), in 5.66 and 4.44 (full), 7.62 and 5.66 (partial) mean steps.
    """

    name: str = "compact"
    input_size: int = 96
    resnet_width: int = 16
    latent_dim: int = 128
    mlp_hidden: int = 256
    model_dim: int = 128
    heads: int = 4
    blocks: int = 2
    ff_dim: int = 256
    dropout: float = 0.1
    max_height: float = 0.30
    binary_masks: bool = False
    multi_obstacle: bool = False
    target_input: str = "placed"

    def __post_init__(self) -> None:
        if self.target_input not in TARGET_INPUTS:
            raise ValueError(f"SREConfig.target_input must be one of {TARGET_INPUTS}, got {self.target_input!r}")
        if self.model_dim % self.heads:
            raise ValueError(f"SREConfig.model_dim {self.model_dim} must be divisible by heads {self.heads}")
        if self.input_size < 32:
            raise ValueError(f"SREConfig.input_size must be at least 32 pixels, got {self.input_size}")

    @property
    def feature_size(self) -> int:
        """Flattened encoder feature map: 8 * width channels on the grid left after the
        encoder's five stride-2 stages (each halves the side, rounding up: 144 -> 5)."""
        side = self.input_size
        for _ in range(5):
            side = math.ceil(side / 2)
        return 8 * self.resnet_width * side * side

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


CONFIGS = {
    "compact": SREConfig(),
    "paper": SREConfig(name="paper", input_size=144, resnet_width=64, latent_dim=1024, mlp_hidden=1280, model_dim=512, heads=8, blocks=4, ff_dim=2048),
}


def sre_config(name: str = "compact", **overrides: Any) -> SREConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown SRE configuration {name!r}; known: {sorted(CONFIGS)}")
    return replace(CONFIGS[name], **overrides)


def _mlp(inputs: int, hidden: int, outputs: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, outputs))


class SRENetwork(nn.Module):
    """The SRE (module docstring). Shapes: scene and target (B, 3, S, S), objects (B, N, 3, S, S),
    valid (B, N) bool -> logits (B, N) (-inf where not valid) and value (B,)."""

    def __init__(self, config: SREConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = ResNet18(width=c.resnet_width, num_classes=0)
        self.scene_mlp = _mlp(c.feature_size, c.mlp_hidden, c.latent_dim, c.dropout)
        self.target_mlp = _mlp(c.feature_size, c.mlp_hidden, c.latent_dim, c.dropout)
        self.object_mlp = _mlp(c.feature_size, c.mlp_hidden, c.latent_dim, c.dropout)
        self.query = nn.Linear(c.latent_dim, c.model_dim)
        self.key = nn.Linear(2 * c.latent_dim, c.model_dim)
        self.value = nn.Linear(c.latent_dim, c.model_dim)
        layer = nn.TransformerEncoderLayer(c.model_dim, c.heads, c.ff_dim, c.dropout, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, c.blocks, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(c.model_dim), nn.Linear(c.model_dim, c.model_dim), nn.ReLU(inplace=True), nn.Linear(c.model_dim, 1))
        self.value_head = nn.Sequential(nn.LayerNorm(c.model_dim), nn.Linear(c.model_dim, c.model_dim), nn.ReLU(inplace=True), nn.Linear(c.model_dim, 1))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(M, 3, S, S) -> (M, feature_size)."""
        return torch.flatten(self.encoder.features(images), 1)

    def forward(self, scene: torch.Tensor, target: torch.Tensor, objects: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n = objects.shape[:2]
        if valid.shape != (b, n):
            raise ValueError(f"valid must have shape {(b, n)}, got {tuple(valid.shape)}")
        # One encoder pass over every image of the batch (scene, target, objects).
        features = self.encode(torch.cat([scene, target, objects.flatten(0, 1)]))
        z_s = self.scene_mlp(features[:b])
        z_t = self.target_mlp(features[b : 2 * b])
        z_o = self.object_mlp(features[2 * b :]).view(b, n, -1)
        heads, d_h = self.config.heads, self.config.model_dim // self.config.heads
        q = self.query(z_t).view(b, 1, heads, d_h)
        k = self.key(torch.cat([z_s[:, None].expand(-1, n, -1), z_o], dim=-1)).view(b, n, heads, d_h)
        v = self.value(z_o).view(b, n, heads, d_h)
        gate = torch.sigmoid((q * k).sum(-1, keepdim=True) / math.sqrt(d_h))
        tokens = (gate * v).reshape(b, n, -1)
        tokens = self.blocks(tokens, src_key_padding_mask=~valid)
        logits = self.head(tokens).squeeze(-1).masked_fill(~valid, float("-inf"))
        weights = valid.to(tokens.dtype)[..., None]
        pooled = (tokens * weights).sum(1) / weights.sum(1).clamp(min=1.0)
        return logits, self.value_head(pooled).squeeze(-1)


def sre_inputs(obs: Observation, config: SREConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Network inputs of one observation: scene (1, 3, S, S), target (1, 3, S, S), objects (1, N, 3, S, S)."""
    size = config.input_size
    scene = object_crops(obs.heightmap, np.ones((1, *obs.shape), dtype=bool), size=size)[0]  # the whole map as one "object"
    heights = obs.heightmap if not config.binary_masks else np.full(obs.shape, config.max_height, dtype=np.float32)
    objects = object_crops(heights, obs.masks, size=size)
    if config.target_input == "placed":
        target = placed_target(obs.target_reference, obs.shape, obs.target_prior_px, size=size)
    else:
        target = target_crop(obs.target_reference, size=size)
    to_tensor = lambda a: torch.from_numpy(to_network_input(a, config.max_height))  # noqa: E731
    return to_tensor(scene)[None], to_tensor(target)[None], to_tensor(objects)[None]


def stack_inputs(inputs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], config: SREConfig) -> tuple[torch.Tensor, ...]:
    """A batch from per-observation :func:`sre_inputs`: scene, target (B, 3, S, S), objects
    (B, N, 3, S, S) zero-padded to the largest N, valid (B, N). Padded slots get -inf logits in
    :class:`SRENetwork`, so every real object keeps the probability it has alone."""
    n = max(x[2].shape[1] for x in inputs)
    size = config.input_size
    objects = torch.zeros(len(inputs), n, 3, size, size)
    valid = torch.zeros(len(inputs), n, dtype=torch.bool)
    for i, (_, _, obj) in enumerate(inputs):
        objects[i, : obj.shape[1]] = obj[0]
        valid[i, : obj.shape[1]] = True
    return torch.cat([x[0] for x in inputs]), torch.cat([x[1] for x in inputs]), objects, valid


def default_weights() -> Path:
    """Where the shipped compact SRE weights live inside the package."""
    return Path(str(resources.files("unveiler.assets") / "weights" / "sre-compact.safetensors"))


@register_selector("sre")
class SRESelector:
    """The SRE as a Selector.

    Args:
        weights: a checkpoint path; None loads the shipped compact weights.
        config: ``"compact"``, ``"paper"`` or an :class:`SREConfig` (must match the checkpoint).
        allow_random: build an untrained network when there are no weights (tests, timing);
            otherwise missing weights are an error.
        seed: seeds the untrained network's initialisation (torch's global random state is
            left as it was; torch's threads are the caller's, ``torch.set_num_threads``).
        overrides: SREConfig fields changed from the named configuration, e.g.
            ``target_input="reference"`` for a checkpoint trained before the placed target
            (``sre[weights=old.safetensors,target_input=reference]`` in a policy name).
    """

    def __init__(
        self, weights: str | os.PathLike[str] | None = None, config: str | SREConfig = "compact", allow_random: bool = False, seed: int = 0, **overrides: Any
    ) -> None:
        self.config = resolve_config(config, sre_config, SREConfig, overrides, "SRE")
        weights = optional_path("weights", weights)
        allow_random, seed = boolean("allow_random", allow_random), integer("seed", seed)
        self.network = seeded_network(lambda: SRENetwork(self.config), seed)
        self.metadata = load_for_inference(
            self.network, weights, default_weights(), KIND, self.config.to_dict(), allow_random, "unveiler train sre", LEGACY_FIELDS
        )

    def select(self, obs: Observation) -> Selection:
        scene, target, objects = sre_inputs(obs, self.config)
        valid = torch.ones(1, obs.n_objects, dtype=torch.bool)
        with torch.inference_mode():
            logits, _ = self.network(scene, target, objects, valid)
        logits = logits[0].double().numpy()
        if self.config.multi_obstacle:
            scores = 1.0 / (1.0 + np.exp(-logits))
            probs = scores / scores.sum()
        else:
            probs = np.exp(logits - logits.max())
            probs /= probs.sum()
        return Selection(probs=probs, index=int(np.argmax(probs)), scores=logits, info={"rule": "sre", "config": self.config.name})
