"""The pose encoder of stage two: one U-Net per view, position map -> feature map.

Architecture (written for this project): ``L = levels_for_resolution(H)`` encoder levels, each a
4 x 4 convolution with stride 2 (BatchNorm after all but the first, LeakyReLU), so the bottleneck
is 2 x 2; the decoder mirrors it with bilinear up-sampling x 2 followed by a 3 x 3 convolution,
BatchNorm and ReLU, concatenating the encoder's map of the same size (skip connections); the
last up-sampling step ends in a plain 3 x 3 convolution to ``out_channels`` at full resolution.

Dimension legend: B batch (poses), V views, C channels, H height, W width.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor, nn

from fite_core.avatar.config import UNetConfig
from fite_core.errors import ShapeError

IN_CHANNELS = 3  # xyz of the posed position
DOWN_KERNEL = 4
DOWN_STRIDE = 2
DOWN_PADDING = 1
UP_KERNEL = 3
UP_PADDING = 1
UP_FACTOR = 2


class UNet(nn.Module):
    """One view's U-Net (see the module docstring)."""

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        self.config = config
        widths = config.widths
        self.down = nn.ModuleList()
        in_ch = IN_CHANNELS
        for i, w in enumerate(widths):
            layers: list[nn.Module] = [nn.Conv2d(in_ch, w, DOWN_KERNEL, DOWN_STRIDE, DOWN_PADDING, bias=i == 0)]
            if i > 0:
                layers.append(nn.BatchNorm2d(w))
            layers.append(nn.LeakyReLU(config.leaky_slope))
            self.down.append(nn.Sequential(*layers))
            in_ch = w
        # up[k] brings level k + 1 (H / 2^(k+1)) to level k; it is applied deepest first.
        self.up = nn.ModuleList()
        for k in range(len(widths)):
            deepest = k == len(widths) - 1
            in_ch = widths[k] if deepest else 2 * widths[k]
            upsample = nn.Upsample(scale_factor=UP_FACTOR, mode="bilinear", align_corners=False)
            if k == 0:
                self.up.append(nn.Sequential(upsample, nn.Conv2d(in_ch, config.out_channels, UP_KERNEL, 1, UP_PADDING)))
            else:
                out_ch = widths[k - 1]
                conv = nn.Conv2d(in_ch, out_ch, UP_KERNEL, 1, UP_PADDING, bias=False)
                self.up.append(nn.Sequential(upsample, conv, nn.BatchNorm2d(out_ch), nn.ReLU()))

    def forward(self, maps: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B C H W"]:
        res = self.config.resolution
        if maps.ndim != 4 or maps.shape[1:] != (IN_CHANNELS, res, res):
            raise ShapeError(f"position maps have shape {tuple(maps.shape)}", accepted=f"B x 3 x {res} x {res}")
        skips = []
        h = maps
        for layer in self.down:
            h = layer(h)
            skips.append(h)
        for k in range(len(self.up) - 1, -1, -1):
            if k < len(self.up) - 1:
                h = torch.cat([h, skips[k]], 1)
            h = self.up[k](h)
        return h


class PoseEncoder(nn.Module):
    """``num_views`` U-Nets, one per view (shared across poses and outfits)."""

    def __init__(self, config: UNetConfig, num_views: int) -> None:
        super().__init__()
        self.config = config
        self.unets = nn.ModuleList([UNet(config) for _ in range(num_views)])

    def forward(self, maps: Float[Tensor, "B V 3 H W"]) -> Float[Tensor, "B V C H W"]:
        v = len(self.unets)
        res = self.config.resolution
        if maps.ndim != 5 or maps.shape[1:] != (v, IN_CHANNELS, res, res):
            raise ShapeError(f"position maps have shape {tuple(maps.shape)}", accepted=f"B x {v} x 3 x {res} x {res}")
        return torch.stack([unet(maps[:, i]) for i, unet in enumerate(self.unets)], 1)
