"""A slow, clear reference rasteriser in torch (float64), beside the OSMesa fast path.

For each view: vertices go to pixel space with the projection of :mod:`views` (snapped to the
subpixel grid, like GL, see :data:`~fite_core.avatar.render.views.SUBPIXEL_BITS`); every triangle
visits the pixel centres in its bounding box, tests coverage with barycentric coordinates
(a pixel is covered when its centre is inside the triangle or on its boundary), keeps
fragments inside the depth range, and a z-buffer keeps the nearest fragment of each pixel (the
lowest triangle index among exact depth ties). The result is a pose-independent
:class:`~fite_core.avatar.render.fragments.Rasterization` (visible triangle and barycentric
coordinates per pixel); attributes are interpolated from it.

Triangles are processed in vectorised groups of similar bounding-box size (a power of two
per group), so that a group is a dense ``T x S x S`` array of candidate pixels.

Dimension legend: V vertices, F faces, H height, W width, T triangles of a group,
K fragments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from fite_core.avatar.render.fragments import Rasterization
from fite_core.avatar.render.views import RenderBox, View, rasterization_coordinates

MAX_CANDIDATES_PER_CHUNK = 1 << 22
"""Candidate (triangle, pixel) pairs evaluated at once; bounds the memory of one step."""

_DTYPE = torch.float64


@dataclass(frozen=True)
class Fragments:
    """The visible fragment of each covered pixel of one view.

    Attributes:
        pixel: flat pixel index ``row * W + column`` of each covered pixel.
        face: index of the visible triangle.
        bary: barycentric coordinates of the pixel centre in that triangle.
        depth: view-space z of the visible surface (larger is nearer).
    """

    pixel: Int[Tensor, " K"]
    face: Int[Tensor, " K"]
    bary: Float[Tensor, "K 3"]
    depth: Float[Tensor, " K"]


def _next_pow2(x: Tensor) -> Tensor:
    return torch.pow(2, torch.ceil(torch.log2(x.to(_DTYPE))).clamp(min=0)).long()


def _group_fragments(
    tri: Float[Tensor, "T 3 3"],
    face_ids: Int[Tensor, " T"],
    origin: Int[Tensor, "T 2"],
    extent: Int[Tensor, "T 2"],
    size: int,
    box: RenderBox,
    width: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Covered candidate pixels of triangles whose bounding boxes fit in ``size x size``."""
    offs = torch.arange(size)
    dy, dx = torch.meshgrid(offs, offs, indexing="ij")
    dx, dy = dx.reshape(1, -1), dy.reshape(1, -1)
    col = origin[:, :1] + dx  # T x S²
    row = origin[:, 1:] + dy
    in_bbox = (dx < extent[:, :1]) & (dy < extent[:, 1:])
    px, py = col.to(_DTYPE) + 0.5, row.to(_DTYPE) + 0.5
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = _signed_area(a, b, c)[:, None]
    # barycentric weights of a, b, c at the pixel centres: the opposite edge's area over the whole
    w0, w1, w2 = _edge(b, c, px, py) / area, _edge(c, a, px, py) / area, _edge(a, b, px, py) / area
    depth = w0 * a[:, 2:] + w1 * b[:, 2:] + w2 * c[:, 2:]
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    covered = in_bbox & inside & (depth >= box.z_min) & (depth <= box.z_max)
    t_idx, s_idx = covered.nonzero(as_tuple=True)
    pixel = row[t_idx, s_idx] * width + col[t_idx, s_idx]
    bary = torch.stack([w0[t_idx, s_idx], w1[t_idx, s_idx], w2[t_idx, s_idx]], -1)
    return pixel, face_ids[t_idx], bary, depth[t_idx, s_idx]


def _edge(p: Tensor, q: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """Twice the signed area of (p, q, centre) for each triangle's candidate centres."""
    return (q[:, :1] - p[:, :1]) * (py - p[:, 1:2]) - (q[:, 1:2] - p[:, 1:2]) * (px - p[:, :1])


def _signed_area(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Twice the signed area of triangles (a, b, c) in the (column, row) plane."""
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def rasterize_view(
    vertices: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    view: View,
    box: RenderBox,
    resolution: int,
) -> Fragments:
    """The visible fragment of every covered pixel of ``view`` (geometry only, no attributes)."""
    height = width = resolution
    tri = rasterization_coordinates(vertices, view, box, resolution)[faces]  # F x 3 x (col, row, depth)
    lo = tri[..., :2].amin(1)
    hi = tri[..., :2].amax(1)
    # pixel k is a candidate when its centre k + 0.5 lies in [lo, hi]
    first = torch.ceil(lo - 0.5).clamp(min=0)
    last = torch.floor(hi - 0.5)
    last = torch.minimum(last, torch.tensor([width - 1, height - 1], dtype=_DTYPE))
    extent = (last - first + 1).long()
    area = _signed_area(tri[:, 0], tri[:, 1], tri[:, 2])
    keep = (extent > 0).all(1) & (area != 0)
    face_ids = keep.nonzero(as_tuple=True)[0]
    sizes = _next_pow2(extent[face_ids].amax(1))
    parts: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    for size in sizes.unique().tolist():
        group = face_ids[sizes == size]
        step = max(1, MAX_CANDIDATES_PER_CHUNK // (size * size))
        for start in range(0, group.numel(), step):
            ids = group[start : start + step]
            parts.append(_group_fragments(tri[ids], ids, first[ids].long(), extent[ids], size, box, width))
    if not parts:
        empty = torch.zeros(0, dtype=torch.long)
        return Fragments(empty, empty, torch.zeros(0, 3, dtype=_DTYPE), torch.zeros(0, dtype=_DTYPE))
    pixel, face, bary, depth = (torch.cat(x) for x in zip(*parts, strict=True))
    return _z_buffer(pixel, face, bary, depth, height * width)


def _z_buffer(pixel: Tensor, face: Tensor, bary: Tensor, depth: Tensor, num_pixels: int) -> Fragments:
    """Keep the nearest fragment per pixel (largest depth; lowest face index among ties)."""
    nearest = torch.full((num_pixels,), -torch.inf, dtype=_DTYPE).scatter_reduce(0, pixel, depth, "amax")
    front = depth == nearest[pixel]
    sentinel = torch.iinfo(torch.long).max
    cand = torch.where(front, face, torch.full_like(face, sentinel))
    winner = torch.full((num_pixels,), sentinel, dtype=torch.long).scatter_reduce(0, pixel, cand, "amin")
    chosen = front & (face == winner[pixel])
    return Fragments(pixel=pixel[chosen], face=face[chosen], bary=bary[chosen], depth=depth[chosen])


def rasterize_reference(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    views: tuple[View, ...],
    box: RenderBox,
    resolution: int,
) -> Rasterization:
    """The visible triangle and barycentric coordinates at every covered pixel of every view.

    Inputs are assumed checked (see :func:`fite_core.avatar.render.posmap.render_position_maps`).
    """
    v = torch.as_tensor(np.asarray(vertices), dtype=_DTYPE)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    pixels, face_ids, barys = [], [], []
    for index, view in enumerate(views):
        frags = rasterize_view(v, f, view, box, resolution)
        order = torch.argsort(frags.pixel)  # pixel order, like a framebuffer read-back
        pixels.append(frags.pixel[order] + index * resolution * resolution)
        face_ids.append(frags.face[order])
        barys.append(frags.bary[order])
    return Rasterization(
        pixel=torch.cat(pixels),
        face=torch.cat(face_ids),
        bary=torch.cat(barys).to(torch.float32),
        num_views=len(views),
        resolution=resolution,
    )
