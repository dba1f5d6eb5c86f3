"""ResNet-18 with torchvision's parameter names, and a width multiplier.

The project carries its own ResNet-18 instead of depending on torchvision (whose PyPI wheels
pull a multi-GB CUDA build of torch). Names follow torchvision exactly (``conv1``, ``bn1``,
``layer1.0.conv1``, ``layer2.0.downsample.0``, ``fc``, ...), so at the standard width (64) a
local torchvision ImageNet state dict loads with :func:`load_torchvision_weights`. ``width``
scales every stage's channels (64, 128, 256, 512 at width 64) for small CPU models.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision's BasicBlock)."""

    expansion = 1
    conv_bn_pairs = (("conv1", "bn1"), ("conv2", "bn2"))
    """Each norm applied directly to its convolution's output (``unveiler.nn.folding``)."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 (He et al. 2016) for (B, 3, H, W) images.

    Args:
        width: channels of the first stage (64 is the standard network).
        num_classes: size of ``fc``; 0 drops it (``forward`` then returns pooled features).
    """

    conv_bn_pairs = (("conv1", "bn1"),)
    """The stem's norm applied directly to its convolution's output (``unveiler.nn.folding``)."""

    def __init__(self, width: int = 64, num_classes: int = 1000) -> None:
        super().__init__()
        if width < 1:
            raise ValueError(f"ResNet18 width must be positive, got {width}")
        self.width = width
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = [width, 2 * width, 4 * width, 8 * width]
        self.layer1 = nn.Sequential(BasicBlock(width, channels[0]), BasicBlock(channels[0], channels[0]))
        self.layer2 = nn.Sequential(BasicBlock(channels[0], channels[1], 2), BasicBlock(channels[1], channels[1]))
        self.layer3 = nn.Sequential(BasicBlock(channels[1], channels[2], 2), BasicBlock(channels[2], channels[2]))
        self.layer4 = nn.Sequential(BasicBlock(channels[2], channels[3], 2), BasicBlock(channels[3], channels[3]))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(channels[3], num_classes) if num_classes else None
        self.out_channels = channels[3]
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 8 * width, H / 32, W / 32) feature map (before pooling)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.flatten(self.avgpool(self.features(x)), 1)
        return pooled if self.fc is None else self.fc(pooled)


def load_torchvision_weights(model: ResNet18, path: str | os.PathLike[str]) -> list[str]:
    """Load a local torchvision ResNet-18 state dict (e.g. ``resnet18-f37072fd.pth``) safely
    (``weights_only=True``). The ``fc`` weights are skipped when ``model`` has no or another
    ``fc``. Returns the names that were not loaded; raises ValueError naming the first
    mismatched tensor (a width other than 64 cannot take ImageNet weights)."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"no ResNet-18 weights at {path}") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a bad file
        raise ValueError(f"{path} is not a readable torch state dict ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a state dict")
    own = model.state_dict()
    skipped = []
    for name, tensor in state.items():
        if name.startswith("fc.") and (name not in own or own[name].shape != tensor.shape):
            skipped.append(name)
            continue
        if name not in own:
            raise ValueError(f"{path}: unexpected tensor {name!r} (not a ResNet-18 state dict?)")
        if own[name].shape != tensor.shape:
            raise ValueError(f"{path}: {name!r} has shape {tuple(tensor.shape)}, the model expects {tuple(own[name].shape)} (width {model.width})")
        own[name] = tensor
    missing = [n for n in own if n not in state and not n.startswith("fc.")]
    if missing:
        raise ValueError(f"{path}: missing tensors, e.g. {missing[:3]}")
    model.load_state_dict(own)
    return skipped
