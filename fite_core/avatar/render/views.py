"""The 4 orthographic views of the position maps, the visible box, and the projection.

This module is the single definition of where a 3D point of the canonical space lands in a
position map. The rasterisers (OSMesa and the reference) go through :func:`rasterization_coordinates` and
stage two's pixel-aligned feature sampling through :func:`project_points`.

Conventions (all views):

1. **View rotation.** ``R = R_x(tilt) @ R_y(yaw)``: first a rotation by ``yaw`` about +y, then a
   tilt by ``tilt`` about +x (right-handed, angles in degrees). View coordinates ``q = R p``.
   With SMPL's axes (Y up, the body facing +Z), a positive tilt brings the top of the head
   towards the viewer, i.e. the view looks down on the body from above.
2. **Camera.** The camera looks along -z of the view frame (OpenGL's convention): a larger
   ``q_z`` is nearer. Image right = +``q_x``, image up = +``q_y``.
3. **Visible box.** :class:`RenderBox` is a box *in view coordinates*, the same for every view:
   ``q_x ∈ [x_min, x_max]`` spans the image width, ``q_y ∈ [y_min, y_max]`` the image height
   (top row = ``y_max``), and ``q_z ∈ [z_min, z_max]`` is the depth range; geometry outside it is
   clipped. The reference box (x ∈ [-0.8, 0.8], y ∈ [-1.25, 0.75], z ∈ [-1, 1] m) suits SMPL,
   whose pelvis is near the origin. Images are square (``resolution`` x ``resolution``) although
   the box is not, so pixels are not square (12.5 mm x 15.6 mm at 128² with the reference box).
4. **Pixels.** Row 0 is the top of the image, column 0 the left. The centre of pixel
   ``(row i, column j)`` is at ``q_x = x_min + (j + 0.5) (x_max - x_min) / W`` and
   ``q_y = y_max - (i + 0.5) (y_max - y_min) / H``; a pixel is covered when its centre is inside
   a triangle, and it takes the attribute interpolated at its centre.
5. **Normalised coordinates** (:func:`project_points`): ``u = 2 (q_x - x_min) / (x_max - x_min) - 1``
   and ``v = 2 (y_max - q_y) / (y_max - y_min) - 1``, both in [-1, 1] inside the box. These are
   the ``grid`` of ``torch.nn.functional.grid_sample(..., align_corners=False)`` (``u`` indexes
   width, ``v`` height, -1 and +1 are the outer edges of the border pixels), so sampling a
   position map at ``project_points(p)`` reads the pixel where ``p`` is rasterised.

Dimension legend: N points, V views (4), H image height, W image width.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from fite_core.errors import InvalidInputError, ShapeError


@dataclass(frozen=True)
class View:
    """One orthographic view: rotation ``yaw_deg`` about y, then ``tilt_deg`` about x."""

    yaw_deg: float
    tilt_deg: float


REFERENCE_VIEWS: tuple[View, ...] = (View(45.0, 30.0), View(135.0, -30.0), View(225.0, 30.0), View(315.0, -30.0))
"""FITE's 4 views (yaw, tilt) in degrees."""


@dataclass(frozen=True)
class RenderBox:
    """The visible box in view coordinates, metres (see the module docstring)."""

    x_min: float = -0.8
    x_max: float = 0.8
    y_min: float = -1.25
    y_max: float = 0.75
    z_min: float = -1.0
    z_max: float = 1.0

    def __post_init__(self) -> None:
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min"), getattr(self, f"{axis}_max")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InvalidInputError(
                    f"render box {axis} range [{lo}, {hi}] is empty or not finite",
                    f"finite {axis}_min < {axis}_max",
                )


REFERENCE_BOX = RenderBox()
"""The reference's box: x ∈ [-0.8, 0.8], y ∈ [-1.25, 0.75], z ∈ [-1, 1] m."""


SUBPIXEL_BITS = 8
"""Rasterisation snaps vertex positions to a grid of 2^-8 pixel in both rasterisers.

GL rasterisers test coverage with vertices snapped to a fixed-point grid (llvmpipe: 8 bits)
but interpolate attributes with the unsnapped positions, so at silhouettes of grazing triangles
a pixel centre just outside the exact triangle is covered and gets an *extrapolated* value
(errors up to ~1e-3 m at 128²). Both rasterisers therefore get vertices already on that grid
(:func:`rasterization_coordinates`); GL's own snapping is then the identity and coverage and
interpolation use the same positions. The shift is at most 2^-9 pixel per axis (31 µm at 128²
with the reference box), which :func:`project_points` (exact) ignores."""


def view_rotation(view: View) -> Float[np.ndarray, "3 3"]:
    """``R_x(tilt) @ R_y(yaw)`` (float64): canonical point -> view coordinates."""
    a, b = math.radians(view.yaw_deg), math.radians(view.tilt_deg)
    ry = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)], [0.0, math.sin(b), math.cos(b)]])
    return rx @ ry


def _check_points(points: Tensor) -> None:
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ShapeError(f"points have shape {tuple(points.shape)}", accepted="... x N x 3 (at least 2 dims)")


def to_view_space(points: Float[Tensor, "... N 3"], view: View) -> Float[Tensor, "... N 3"]:
    """View coordinates ``q = R p`` of canonical points (see the module docstring)."""
    _check_points(points)
    rot = torch.as_tensor(view_rotation(view), dtype=points.dtype, device=points.device)
    return points @ rot.T


def project_points(
    points: Float[Tensor, "... N 3"], view: View, box: RenderBox = REFERENCE_BOX
) -> Float[Tensor, "... N 2"]:
    """Normalised image coordinates ``(u, v)`` of canonical points in ``view``.

    ``u`` indexes width (left -1 to right +1), ``v`` height (top -1 to bottom +1): the ``grid``
    convention of ``grid_sample(align_corners=False)``. Points outside the box give values
    outside [-1, 1]; depth is ignored (no visibility test). Differentiable in ``points``.
    """
    q = to_view_space(points, view)
    u = 2.0 * (q[..., 0] - box.x_min) / (box.x_max - box.x_min) - 1.0
    v = 2.0 * (box.y_max - q[..., 1]) / (box.y_max - box.y_min) - 1.0
    return torch.stack([u, v], -1)


def pixel_coordinates(
    points: Float[Tensor, "... N 3"], view: View, box: RenderBox, height: int, width: int
) -> Float[Tensor, "... N 3"]:
    """(column, row, depth) of points: continuous pixel coordinates (pixel k spans [k, k + 1],
    its centre is k + 0.5; rows from the top) and the view-space depth ``q_z`` (larger is nearer)."""
    q = to_view_space(points, view)
    col = (q[..., 0] - box.x_min) / (box.x_max - box.x_min) * width
    row = (box.y_max - q[..., 1]) / (box.y_max - box.y_min) * height
    return torch.stack([col, row, q[..., 2]], -1)


def snap_to_subpixels(xy: Float[Tensor, "... 2"], bits: int = SUBPIXEL_BITS) -> Float[Tensor, "... 2"]:
    """Round pixel coordinates to the nearest multiple of 2^-bits pixel (see :data:`SUBPIXEL_BITS`)."""
    step = float(2**bits)
    return torch.round(xy * step) / step


def rasterization_coordinates(
    vertices: Float[Tensor, "V 3"], view: View, box: RenderBox, resolution: int
) -> Float[Tensor, "V 3"]:
    """The vertex positions both rasterisers use: :func:`pixel_coordinates` in float64 with
    (column, row) snapped to the subpixel grid."""
    pix = pixel_coordinates(vertices.to(torch.float64), view, box, resolution, resolution)
    return torch.cat([snap_to_subpixels(pix[..., :2]), pix[..., 2:]], -1)


def project_to_views(
    points: Float[Tensor, "... N 3"], views: tuple[View, ...] = REFERENCE_VIEWS, box: RenderBox = REFERENCE_BOX
) -> Float[Tensor, "... V N 2"]:
    """:func:`project_points` for every view, stacked before the point dimension."""
    return torch.stack([project_points(points, v, box) for v in views], -3)


BACKENDS = ("auto", "osmesa", "reference")
"""``auto``: OSMesa when it can be loaded, else the reference rasteriser (with a warning)."""


@dataclass(frozen=True)
class RenderConfig:
    """Position-map rendering: views, box, resolution and backend.

    Attributes:
        resolution: square image size H = W in pixels (presets: ``cpu`` 128, ``paper`` 256).
        box: visible box in view coordinates, metres (see the module docstring).
        views: the orthographic views, in output order.
        backend: ``"auto"``, ``"osmesa"`` (fast path, needs libOSMesa) or ``"reference"`` (torch).
        device: torch device of the returned maps; the per-pose interpolation runs there (the
            pose-independent rasterisation runs on the CPU, once per mesh and config).
    """

    resolution: int = 128
    box: RenderBox = REFERENCE_BOX
    views: tuple[View, ...] = REFERENCE_VIEWS
    backend: str = "auto"
    device: str = "cpu"

    def __post_init__(self) -> None:
        if isinstance(self.resolution, bool) or not isinstance(self.resolution, int) or self.resolution < 1:
            raise InvalidInputError(f"resolution {self.resolution!r}", "a positive integer number of pixels")
        if not self.views:
            raise InvalidInputError("no views", "at least one View(yaw_deg, tilt_deg)")
        if self.backend not in BACKENDS:
            raise InvalidInputError(f"unknown render backend {self.backend!r}", " | ".join(BACKENDS))

    @property
    def num_views(self) -> int:
        return len(self.views)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> RenderConfig:
        """A named preset (``cpu``: 128², ``paper``: 256²), with fields overridden by keyword."""
        if name not in RENDER_PRESETS:
            raise InvalidInputError(f"unknown render preset {name!r}", " | ".join(RENDER_PRESETS))
        return replace(RENDER_PRESETS[name], **overrides)

    def cache_key(self) -> str:
        """The fields that change the pixels (not backend, device or batching), as a stable string."""
        views = ",".join(f"{v.yaw_deg:g}/{v.tilt_deg:g}" for v in self.views)
        b = self.box
        box = ",".join(f"{x:g}" for x in (b.x_min, b.x_max, b.y_min, b.y_max, b.z_min, b.z_max))
        return f"res={self.resolution};box={box};views={views}"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (saved next to runs)."""
        d = asdict(self)
        d["views"] = [[v.yaw_deg, v.tilt_deg] for v in self.views]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RenderConfig:
        d = dict(d)
        if "box" in d:
            d["box"] = RenderBox(**d["box"])
        if "views" in d:
            d["views"] = tuple(View(float(a), float(b)) for a, b in d["views"])
        return cls(**d)


RENDER_PRESETS: dict[str, RenderConfig] = {"cpu": RenderConfig(resolution=128), "paper": RenderConfig(resolution=256)}
