"""Checkpoints in safetensors: weights plus the configuration that built them.

A checkpoint is one ``.safetensors`` file whose metadata holds ``kind`` (which component),
``config`` (its configuration as JSON) and optional provenance. Loading checks the kind and the
configuration against the model and names what does not match; a damaged file says so. A file
listed in the ``manifest.json`` of its folder (the shipped weights, :mod:`unveiler.nn.shipping`
writes it) is checked against its SHA-256 there before it is loaded (:func:`verified`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from unveiler.core.records import atomic_path
from unveiler.core.seeding import torch_state_kept
from unveiler.core.validation import OptionError, boolean, integer, non_negative_number
from unveiler.nn.folding import fold_batch_norms, is_folded

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

# A component's configuration dataclass (SREConfig, FCNConfig): what resolve_config returns.
ConfigT = TypeVar("ConfigT", bound="DataclassInstance")


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, of another component, or for another configuration."""


def save_checkpoint(path: str | os.PathLike[str], model: torch.nn.Module, kind: str, config: dict[str, Any], **provenance: Any) -> Path:
    """Write weights and metadata atomically (:func:`unveiler.core.records.atomic_path`)."""
    path = Path(path)
    _refuse_folded(model, f"cannot save {kind} weights to {path}")
    metadata = {"kind": kind, "config": json.dumps(config, sort_keys=True), **{k: json.dumps(v) for k, v in provenance.items()}}
    tensors = {name: t.detach().contiguous().cpu() for name, t in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def _refuse_folded(model: torch.nn.Module, action: str) -> None:
    if is_folded(model):
        raise CheckpointError(
            f"{action}: the network's batch normalisation was folded into its convolutions for inference "
            "(load_for_inference), so its tensors are not a checkpoint of its architecture; use a network built afresh"
        )


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's metadata with ``config`` and provenance decoded."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = handle.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is damaged or not a safetensors checkpoint ({exc})") from None
    decoded: dict[str, Any] = {}
    for key, value in raw.items():
        if key == "kind":
            decoded[key] = value
            continue
        try:
            decoded[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{path}: metadata field {key!r} is not JSON ({exc}): {value[:80]!r}") from None
    if not isinstance(decoded.get("config", {}), dict):
        raise CheckpointError(f"{path}: metadata field 'config' must be a JSON object, got {type(decoded['config']).__name__}")
    return decoded


def load_checkpoint(
    path: str | os.PathLike[str], model: torch.nn.Module, kind: str, config: dict[str, Any], legacy: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Load weights into ``model`` after checking kind and configuration; returns the metadata.

    ``legacy``: configuration fields added after older checkpoints were written, with the value
    that reproduces how those checkpoints were trained; a file without such a field is read as
    having that value (so it loads only into a model configured the old way)."""
    path = Path(path)
    _refuse_folded(model, f"cannot load {path}")
    metadata = read_metadata(path)
    if metadata.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {metadata.get('kind')!r} checkpoint, not {kind!r}")
    saved = {**(legacy or {}), **metadata.get("config", {})}
    if saved != config:
        differences = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
        raise CheckpointError(
            f"{path} was trained with another configuration: {', '.join(f'{k}={saved.get(k)!r} (model {config.get(k)!r})' for k in differences)}"
        )
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{path} is damaged ({exc})") from None
    expected = model.state_dict()
    wrong = [
        f"{name} {tuple(t.shape)} (model {tuple(expected[name].shape)})" for name, t in tensors.items() if name in expected and t.shape != expected[name].shape
    ]
    if wrong:
        raise CheckpointError(f"{path} does not fit the model: {len(wrong)} tensor(s) of another shape: {', '.join(wrong[:3])}")
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path} does not fit the model: missing {missing[:3]}, unexpected {unexpected[:3]}")
    return metadata


def sha256(path: str | os.PathLike[str]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


MANIFEST = "manifest.json"
"""The file beside shipped checkpoints that lists each with its size, SHA-256 and metadata."""


def verified(path: Path) -> Path:
    """``path`` after checking it against the manifest of its folder (when it is listed there)."""
    manifest_path = path.parent / MANIFEST
    if not manifest_path.exists():
        return path
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        entry = manifest.get("files", {}).get(path.name)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as exc:
        raise CheckpointError(f"{manifest_path} is damaged ({type(exc).__name__}: {exc}); it cannot vouch for {path.name}") from None
    if entry is None:
        return path
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        raise CheckpointError(f"{manifest_path}: the entry of {path.name} has no 'sha256' text")
    actual = sha256(path)
    if actual != entry["sha256"]:
        raise CheckpointError(f"{path} does not match its SHA-256 in {manifest_path} (damaged or replaced): {actual[:16]}... != {entry['sha256'][:16]}...")
    return path


ModuleT = TypeVar("ModuleT", bound=torch.nn.Module)


def seeded_network(build: Callable[[], ModuleT], seed: int) -> ModuleT:
    """``build()`` with torch's generator seeded by ``seed`` for its initialisation, the caller's
    random state left as it was (the same seed gives the same untrained weights)."""
    with torch_state_kept():
        torch.manual_seed(seed)
        return build()


def checkpoint_path(weights: str | os.PathLike[str] | None, default: Path) -> Path:
    """The file ``weights`` names (:func:`load_for_inference`'s rule: None is ``default``, a bare
    file name that is not a file here names a file shipped beside ``default``)."""
    path = Path(weights) if weights is not None else default
    if weights is not None and not path.is_file() and path.name == str(weights) and (default.parent / path.name).is_file():
        path = default.parent / path.name
    return path


def checkpoint_field(weights: str | os.PathLike[str] | None, default: Path, key: str, missing: Any) -> Any:
    """Configuration field ``key`` of the checkpoint ``weights`` names, ``missing`` when the
    file does not exist or predates the field (a damaged file fails later, when it is loaded)."""
    path = checkpoint_path(weights, default)
    if not path.is_file():
        return missing
    try:
        return read_metadata(path).get("config", {}).get(key, missing)
    except CheckpointError:
        return missing


def load_for_inference(
    network: torch.nn.Module,
    weights: str | os.PathLike[str] | None,
    default: Path,
    kind: str,
    config: dict[str, Any],
    allow_random: bool,
    train_command: str,
    legacy: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Load ``weights`` (``default`` when None; a bare file name that is not a file here names
    a file shipped beside ``default``, e.g. ``sre-compact-il.safetensors``; hash-checked when
    listed in a shipped manifest) into ``network`` and put it in eval mode (no dropout, frozen
    batch statistics), with its batch normalisation folded into the convolutions
    (:func:`unveiler.nn.folding.fold_batch_norms`: the network is for inference only, and
    cannot be saved or loaded into again). Without a file, ``allow_random`` keeps the random initialisation;
    otherwise CheckpointError says how to make the weights. ``legacy`` as in
    :func:`load_checkpoint`."""
    if weights is not None and not (isinstance(weights, os.PathLike) or (isinstance(weights, str) and weights.strip())):
        raise CheckpointError(f"weights must be a file path (text) or None, got {weights!r} ({type(weights).__name__})")
    path = checkpoint_path(weights, default)
    if path.is_file():
        metadata = load_checkpoint(verified(path), network, kind, config, legacy)
    elif allow_random:
        metadata = {"weights": "random initialisation"}
    else:
        raise CheckpointError(f"no {kind} weights at {path} (train them with `{train_command}`, or pass allow_random=True)")
    network.eval()
    # Inference only from here: each batch norm becomes part of the convolution before it
    # (unveiler.nn.folding, about 2 ms of a 38 ms decision).
    fold_batch_norms(network)
    # The convolutions run in channels-last layout: oneDNN's CPU kernels are faster in it
    # (the SRE's encoder 7.3 -> 6.1 ms and the decoder's 16-rotation pass 16.3 -> 13.0 ms on
    # two threads; benchmarks/test_learned_speed.py times the decision). Inputs stay in
    # the usual layout: a channels-last weight makes the convolution's output channels-last.
    network.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # documented, missing from torch's overloads
    return metadata


def resolve_config(config: str | ConfigT, named: Callable[..., ConfigT], config_type: type[ConfigT], overrides: dict[str, Any], component: str) -> ConfigT:
    """A component's configuration: ``config`` (a name for ``named`` or a ``config_type``
    dataclass) with the fields in ``overrides`` changed; an unknown field is a ValueError that
    lists the known ones."""
    fields = sorted(config_type.__dataclass_fields__)
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown {component} option(s) {unknown}; {config_type.__name__} fields: {fields}")
    defaults = config_type()  # type: ignore[call-arg]  # every configuration field has a default
    checked = {key: _checked_field(f"{component} option {key}", value, getattr(defaults, key)) for key, value in overrides.items()}
    return replace(config, **checked) if isinstance(config, config_type) else named(config, **checked)


def _checked_field(name: str, value: Any, default: Any) -> Any:
    """``value`` for a configuration field whose default is ``default``, in the default's type:
    a bool, an integer >= 1 (sizes, counts, strides), a number >= 0 (rates, metres), text, or a
    tuple of integers >= 1 of the default's length (a list from an option is turned into one);
    anything else is an :class:`~unveiler.core.validation.OptionError` naming the option."""
    if isinstance(default, bool):
        return boolean(name, value)
    if isinstance(default, int):
        return integer(name, value, minimum=1)
    if isinstance(default, float):
        return non_negative_number(name, value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise OptionError(f"{name} must be text, got {value!r} ({type(value).__name__})")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise OptionError(f"{name} must be a list of {len(default)} integers, e.g. {list(default)}, got {value!r}")
        return tuple(integer(f"{name}[{i}]", v, minimum=1) for i, v in enumerate(value))
    return value
