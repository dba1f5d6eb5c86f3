"""Batch normalisation folded into the convolution before it, for inference.

In eval mode a ``BatchNorm2d`` right after a ``Conv2d`` is a per-channel affine map of the
convolution's output, so the two are one convolution with scaled weights and a bias. Folding
them removes a pass over every feature map: about 2 ms of a 38 ms decision of the default
planner at 12 objects on two threads (``benchmarks/test_learned_speed.py`` times the
decision), and outputs move by float32 rounding only (about 1e-5 in the decoder's logits).

A pair is folded only where the convolution's output goes to the normalisation and nowhere
else, which is known from the structure rather than guessed from the order of definition:

- two consecutive children of an ``nn.Sequential`` (its forward chains them);
- the ``(conv, norm)`` attribute names a module lists in ``conv_bn_pairs`` (a class attribute
  that says its forward applies ``norm`` directly to ``conv``'s output, e.g. ResNet's
  ``conv1`` / ``bn1``).

A folded network has no batch-norm parameters left, so its state dict is not a checkpoint of
its architecture: :func:`unveiler.nn.checkpoints.save_checkpoint` and ``load_checkpoint``
refuse it (:func:`is_folded`). The fusion itself is torch's
(``torch.nn.utils.fusion.fuse_conv_bn_eval``).
"""

from __future__ import annotations

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

FOLDED_ATTRIBUTE = "folded_batch_norms"
"""Set on a network by :func:`fold_batch_norms` to the number of normalisations it folded."""
TRAINED_PARAMETERS_ATTRIBUTE = "trained_parameter_count"
"""Set on a network by :func:`fold_batch_norms`: its parameter elements before the first fold."""


def _fused(conv: object, norm: object) -> nn.Conv2d | None:
    """The convolution with ``norm`` folded in, or None when the pair is not (Conv2d,
    BatchNorm2d with running statistics) of matching channels."""
    if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d) and norm.track_running_stats and conv.out_channels == norm.num_features:
        return fuse_conv_bn_eval(conv, norm)
    return None


def fold_batch_norms(network: nn.Module) -> int:
    """Fold every foldable (Conv2d, BatchNorm2d) pair of ``network`` in place (module
    docstring); the network must be in eval mode (the running statistics are what is folded).
    Returns the number of pairs folded and records it on the network (:func:`is_folded`)."""
    if network.training:
        raise ValueError("fold_batch_norms needs a network in eval mode (call .eval() first): training normalises with batch statistics")
    if not hasattr(network, TRAINED_PARAMETERS_ATTRIBUTE):
        setattr(network, TRAINED_PARAMETERS_ATTRIBUTE, _elements(network))
    folded = 0
    for module in list(network.modules()):
        if isinstance(module, nn.Sequential):
            names = list(module._modules)
            for first, second in zip(names, names[1:]):
                fused = _fused(module._modules[first], module._modules[second])
                if fused is not None:
                    module._modules[first], module._modules[second] = fused, nn.Identity()
                    folded += 1
        for conv_name, norm_name in getattr(module, "conv_bn_pairs", ()):
            fused = _fused(getattr(module, conv_name), getattr(module, norm_name))
            if fused is not None:
                setattr(module, conv_name, fused)
                setattr(module, norm_name, nn.Identity())
                folded += 1
    setattr(network, FOLDED_ATTRIBUTE, getattr(network, FOLDED_ATTRIBUTE, 0) + folded)
    return folded


def is_folded(network: nn.Module) -> bool:
    """Whether :func:`fold_batch_norms` folded any normalisation of ``network``."""
    return bool(getattr(network, FOLDED_ATTRIBUTE, 0))


def trained_parameter_count(network: nn.Module) -> int:
    """The parameter elements of ``network``'s architecture as trained: counted before folding
    when it was folded (a fold drops each norm's 2 C and adds a C-element bias)."""
    recorded = getattr(network, TRAINED_PARAMETERS_ATTRIBUTE, None)
    return int(recorded) if recorded is not None else _elements(network)


def _elements(network: nn.Module) -> int:
    return int(sum(p.numel() for p in network.parameters()))
