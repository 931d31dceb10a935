"""Pixel-aligned pose features: template points projected into each view's feature map.

Each canonical template point is projected into every view (orthographic, by the renderer's
:func:`fite_core.avatar.render.views.project_to_views`, or any ``project`` callable with the same
contract) and its feature is read by bilinear interpolation with
``grid_sample(align_corners=False, padding_mode="zeros")``: no visibility test, points outside
the box read zeros. The features of all views are concatenated (view-major: view 0's C channels,
then view 1's, ...). :func:`sample_features_reference` is a slow, explicit bilinear interpolation
used to test the fast path.

Dimension legend: B batch (poses), V views, C channels per view, H height, W width, N points.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from fite_core.errors import ShapeError

Projection = Callable[[Tensor], Tensor]
"""``project(points: Float[Tensor, "N 3"]) -> Float[Tensor, "V N 2"]`` normalised (u, v) in [-1, 1]."""


def default_projection() -> Projection:
    """The renderer's projection into its 4 reference views and reference box."""
    from fite_core.avatar.render.views import project_to_views

    return project_to_views


def _check(feature_maps: Tensor, uv: Tensor) -> Tensor:
    if feature_maps.ndim != 5:
        raise ShapeError(f"feature maps have shape {tuple(feature_maps.shape)}", accepted="B x V x C x H x W")
    b, v = feature_maps.shape[:2]
    if uv.ndim == 3:
        uv = uv.unsqueeze(0).expand(b, -1, -1, -1)
    if uv.ndim != 4 or uv.shape[0] != b or uv.shape[1] != v or uv.shape[3] != 2:
        raise ShapeError(f"uv has shape {tuple(uv.shape)}", accepted=f"{v} x N x 2 or {b} x {v} x N x 2")
    return uv


def sample_features(
    feature_maps: Float[Tensor, "B V C H W"], uv: Float[Tensor, "V N 2"] | Float[Tensor, "B V N 2"]
) -> Float[Tensor, "B N VC"]:
    """Bilinear features at normalised coordinates ``uv`` (u indexes width, v height), views concatenated."""
    uv = _check(feature_maps, uv)
    b, v, c, h, w = feature_maps.shape
    n = uv.shape[2]
    grid = uv.reshape(b * v, n, 1, 2).to(feature_maps.dtype)
    out = F.grid_sample(
        feature_maps.reshape(b * v, c, h, w), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B V) C N 1
    return out.reshape(b, v, c, n).permute(0, 3, 1, 2).reshape(b, n, v * c)


def sample_features_reference(
    feature_maps: Float[Tensor, "B V C H W"], uv: Float[Tensor, "V N 2"] | Float[Tensor, "B V N 2"]
) -> Float[Tensor, "B N VC"]:
    """Slow reference of :func:`sample_features`: explicit bilinear weights of the 4 nearest pixel
    centres (pixel k's centre at u = (2k + 1) / W - 1), zero outside the image."""
    uv = _check(feature_maps, uv)
    b, v, c, h, w = feature_maps.shape
    n = uv.shape[2]
    out = feature_maps.new_zeros(b, n, v, c)
    for bi in range(b):
        for vi in range(v):
            x = ((uv[bi, vi, :, 0] + 1.0) * w - 1.0) / 2.0  # continuous column of pixel centres
            y = ((uv[bi, vi, :, 1] + 1.0) * h - 1.0) / 2.0
            x0, y0 = torch.floor(x), torch.floor(y)
            acc = feature_maps.new_zeros(n, c)
            for dx in (0, 1):
                for dy in (0, 1):
                    xi, yi = x0 + dx, y0 + dy
                    weight = (1.0 - (x - xi).abs()) * (1.0 - (y - yi).abs())
                    inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
                    col = xi.clamp(0, w - 1).long()
                    row = yi.clamp(0, h - 1).long()
                    value = feature_maps[bi, vi][:, row, col].T  # N C
                    acc = acc + torch.where(inside[:, None], weight[:, None] * value, torch.zeros_like(value))
            out[bi, :, vi] = acc
    return out.reshape(b, n, v * c)
