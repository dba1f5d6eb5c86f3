"""A small U-Net (Ronneberger et al., 2015) for dense per-cell predictions on a heightmap.

Written here rather than taken from a segmentation library: the ones on PyPI (e.g.
segmentation-models-pytorch) pull in torchvision and timm, which DESIGN section 8 rules out,
and the network is forty lines.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _block(cin: int, cout: int) -> nn.Sequential:
    """Two 3 x 3 convolutions with batch norm and ReLU (the U-Net's unit)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """(B, in_channels, H, W) -> (B, out_channels, H, W) logits, any H and W.

    Args:
        in_channels, out_channels: input and output channels.
        widths: channels of each level, full resolution first; each further level halves the
            resolution (max pooling) and the decoder upsamples bilinearly and concatenates the
            encoder's features of the same level.
    """

    def __init__(self, in_channels: int, out_channels: int, widths: tuple[int, ...] = (16, 32, 64, 96)) -> None:
        super().__init__()
        if len(widths) < 2 or min(widths) < 1:
            raise ValueError(f"UNet widths must be at least two positive channel counts, got {widths}")
        self.down = nn.ModuleList([_block(cin, cout) for cin, cout in zip((in_channels, *widths[:-1]), widths)])
        self.up = nn.ModuleList([_block(widths[k] + widths[k + 1], widths[k]) for k in range(len(widths) - 1)])
        self.head = nn.Conv2d(widths[0], out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else F.max_pool2d(x, 2, ceil_mode=True))
            skips.append(x)
        for k in reversed(range(len(self.up))):
            skip = skips[k]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = self.up[k](torch.cat([skip, x], dim=1))
        out: torch.Tensor = self.head(x)
        return out
