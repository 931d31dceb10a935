"""What each pixel sees, independent of the pose, and the interpolation of attributes.

The rasterisation of the canonical template (which triangle is visible at each pixel centre,
and where inside it) depends on the mesh and the views only, not on the pose: the posed
positions are per-vertex colours. Both rasterisers therefore return a :class:`Rasterization`,
computed once per mesh and view set, and the position maps of any number of poses are a
gather plus a weighted sum (:func:`interpolate_attributes`), on any torch device. This is what
a GL shader that outputs the interpolated colour computes (orthographic projection: linear
interpolation of the barycentric coordinates is exact).

Dimension legend: K covered pixels (all views), F faces, V vertices, B poses, C channels,
N views, H height, W width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor


@dataclass(frozen=True)
class Rasterization:
    """The visible triangle at each covered pixel centre of every view.

    Attributes:
        pixel: flat index ``(view * H + row) * W + column`` of each covered pixel, increasing.
        face: index of the triangle visible there.
        bary: barycentric coordinates of the pixel centre in that triangle (float32, sum 1).
        num_views: N.
        resolution: H = W.
    """

    pixel: Int[Tensor, " K"]
    face: Int[Tensor, " K"]
    bary: Float[Tensor, "K 3"]
    num_views: int
    resolution: int

    @property
    def masks(self) -> Bool[Tensor, "N H W"]:
        """Coverage of each pixel centre."""
        res = self.resolution
        flat = torch.zeros(self.num_views * res * res, dtype=torch.bool, device=self.pixel.device)
        flat[self.pixel] = True
        return flat.reshape(self.num_views, res, res)

    def to(self, device: torch.device | str) -> Rasterization:
        return Rasterization(
            pixel=self.pixel.to(device),
            face=self.face.to(device),
            bary=self.bary.to(device),
            num_views=self.num_views,
            resolution=self.resolution,
        )


def interpolate_attributes(
    raster: Rasterization, faces: Int[Tensor, "F 3"], attributes: Float[Tensor, "B V C"]
) -> Float[Tensor, "B N C H W"]:
    """Images of per-vertex attributes at the visible surface (background 0), float32.

    Each covered pixel gets ``sum_c bary_c * attributes[corner_c]``; the values are written
    straight into the ``B N C H W`` layout (one flat index per pixel and channel).
    """
    batch, _, channels = attributes.shape
    res, num_views = raster.resolution, raster.num_views
    hw = res * res
    attr = attributes.to(torch.float32)
    corners = faces[raster.face]  # K x 3 vertex indices
    values = sum(attr[:, corners[:, c]] * raster.bary[:, c : c + 1] for c in range(3))  # B x K x C
    view, local = raster.pixel // hw, raster.pixel % hw
    channel = torch.arange(channels, device=raster.pixel.device)
    target = ((view[:, None] * channels + channel) * hw + local[:, None]).reshape(-1)  # K*C in N*C*H*W
    out = torch.zeros(batch, num_views * channels * hw, dtype=torch.float32, device=attr.device)
    out[:, target] = values.reshape(batch, -1)
    return out.view(batch, num_views, channels, res, res)
