"""Position maps: the public API of the renderer.

A position map is the canonical template mesh rasterised in one orthographic view (see
:mod:`fite_core.avatar.render.views`) with each vertex's *posed* position as its colour: the
caller poses the template by LBS with the root orientation removed and no translation, and
passes those V x 3 positions; geometry (coverage, depth) comes from the canonical vertices.

Output layout (:class:`PositionMaps`): ``maps`` is ``Float[Tensor, "B 4 3 H W"]``: pose, view
(in :data:`~fite_core.avatar.render.views.REFERENCE_VIEWS` order), xyz of the posed position
(metres), image row (top first), column (left first); uncovered pixels are 0. ``masks`` is
``Bool[Tensor, "B 4 H W"]``, True where a pixel centre is covered. The maps are inputs, not
differentiable: posed positions are detached.

Rendering is split in two: the rasterisation of the canonical mesh (which triangle is visible at
each pixel, and where) does not depend on the pose, so it is computed once per mesh and config
(:func:`rasterize`, cached); a pose's maps are then a gather and weighted sum of its posed
positions (:func:`~fite_core.avatar.render.fragments.interpolate_attributes`).

Backends (``RenderConfig.backend``): ``"osmesa"`` (float32 OSMesa framebuffer), ``"reference"``
(vectorised torch rasteriser, no system dependency), ``"auto"`` (OSMesa when it can be loaded,
otherwise the reference, with one warning). On covered pixels they agree to < 3e-5 m measured
(<= 1e-4 m tested) and their masks are identical (IoU >= 0.99 tested); see
tests/fite_core/avatar/render and bench/bench_render.py.

Dimension legend: V vertices, F faces, B poses, N views, H height, W width.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from fite_core.avatar.render.fragments import Rasterization, interpolate_attributes
from fite_core.avatar.render.osmesa import ensure_osmesa, osmesa_available, rasterize_osmesa
from fite_core.avatar.render.reference import rasterize_reference
from fite_core.avatar.render.views import RenderConfig
from fite_core.errors import InvalidInputError, ShapeError

logger = logging.getLogger(__name__)

FINGERPRINT_HEX_DIGITS = 16
RASTER_CACHE_ENTRIES = 8
POSES_PER_CHUNK = 16
"""Poses interpolated at once (bounds the gather's memory: 16 x K x 3 x 3 floats)."""

_warned_fallback = False
_raster_cache: OrderedDict[tuple[str, str, str], Rasterization] = OrderedDict()
_raster_lock = threading.Lock()


def _as_numpy(name: str, x: Any, dtype: np.dtype[Any] | type) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.ascontiguousarray(np.asarray(x), dtype=dtype)
    except (TypeError, ValueError) as exc:
        problem = f"{name} is not a numeric array ({type(x).__name__})"
        raise InvalidInputError(problem, "a numpy array or tensor") from exc


@dataclass(frozen=True, eq=False)
class RenderMesh:
    """The canonical template mesh to rasterise (checked and converted on construction).

    Attributes:
        vertices: canonical vertices, metres (float32).
        faces: triangles, indices into ``vertices`` (int64).
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    _fingerprint: list[str] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        v = _as_numpy("vertices", self.vertices, np.float32)
        raw_f = self.faces.detach().cpu().numpy() if isinstance(self.faces, Tensor) else np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ShapeError(f"vertices have shape {v.shape}", accepted="V x 3 with V >= 3")
        if raw_f.ndim != 2 or raw_f.shape[1] != 3 or raw_f.shape[0] < 1:
            raise ShapeError(f"faces have shape {raw_f.shape}", accepted="F x 3 triangles with F >= 1")
        if not np.issubdtype(raw_f.dtype, np.integer):
            raise InvalidInputError(f"faces have dtype {raw_f.dtype}", "integer vertex indices")
        f = np.ascontiguousarray(raw_f, dtype=np.int64)
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InvalidInputError(
                f"face indices span [{int(f.min())}, {int(f.max())}] for {v.shape[0]} vertices",
                f"indices in [0, {v.shape[0] - 1}]",
            )
        if not np.isfinite(v).all():
            raise InvalidInputError("vertices contain NaN or Inf", "finite coordinates")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def fingerprint(self) -> str:
        """A stable hash of vertices and faces (16 hex digits)."""
        if not self._fingerprint:
            h = hashlib.sha256()
            h.update(np.asarray(self.vertices.shape, dtype=np.int64).tobytes())
            h.update(self.vertices.tobytes())
            h.update(self.faces.tobytes())
            self._fingerprint.append(h.hexdigest()[:FINGERPRINT_HEX_DIGITS])
        return self._fingerprint[0]


@dataclass(frozen=True)
class PositionMaps:
    """Position maps of B poses (see the module docstring for the layout).

    Attributes:
        maps: posed positions per pixel, metres; 0 where not covered.
        masks: coverage of each pixel centre.
        backend: the rasteriser that made them (``"osmesa"`` or ``"reference"``; ``"cache"``
            when every pose came from a cache).
    """

    maps: Float[Tensor, "B N 3 H W"]
    masks: Bool[Tensor, "B N H W"]
    backend: str


def check_posed(posed: Any, num_vertices: int) -> Float[Tensor, "B V 3"]:
    """Posed positions as a detached float32 CPU tensor B x V x 3 (a single V x 3 pose: B = 1)."""
    if isinstance(posed, Tensor):
        arr = posed.detach().to("cpu", torch.float32)
    else:
        arr = torch.from_numpy(_as_numpy("posed positions", posed, np.float32))
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or tuple(arr.shape[1:]) != (num_vertices, 3) or arr.shape[0] < 1:
        raise ShapeError(
            f"posed positions have shape {tuple(arr.shape)}",
            accepted=f"B x {num_vertices} x 3 or {num_vertices} x 3 (one posed position per template vertex)",
        )
    if not torch.isfinite(arr).all():
        raise InvalidInputError("posed positions contain NaN or Inf", "finite coordinates")
    return arr


def resolve_backend(backend: str) -> str:
    """The backend that will run: ``"osmesa"`` or ``"reference"``.

    Raises:
        RendererUnavailable: ``backend="osmesa"`` and OSMesa cannot be used here.
    """
    global _warned_fallback
    if backend == "reference":
        return "reference"
    if backend == "osmesa":
        ensure_osmesa()
        return "osmesa"
    if osmesa_available():
        return "osmesa"
    if not _warned_fallback:
        logger.warning("OSMesa float renderer unavailable; position maps use the slow reference rasteriser")
        _warned_fallback = True
    return "reference"


def rasterize(mesh: RenderMesh, config: RenderConfig) -> tuple[Rasterization, str]:
    """The pose-independent rasterisation of ``mesh`` in ``config``'s views, and the backend used.

    Kept in a small per-process LRU (:data:`RASTER_CACHE_ENTRIES` meshes x view sets), so the
    rasteriser runs once per template and config.
    """
    backend = resolve_backend(config.backend)
    key = (mesh.fingerprint(), config.cache_key(), backend)
    with _raster_lock:
        if key in _raster_cache:
            _raster_cache.move_to_end(key)
            return _raster_cache[key], backend
    if backend == "osmesa":
        raster = rasterize_osmesa(mesh.vertices, mesh.faces, config.views, config.box, config.resolution)
    else:
        raster = rasterize_reference(mesh.vertices, mesh.faces, config.views, config.box, config.resolution)
    with _raster_lock:
        _raster_cache[key] = raster
        while len(_raster_cache) > RASTER_CACHE_ENTRIES:
            _raster_cache.popitem(last=False)
    return raster, backend


def render_position_maps(mesh: RenderMesh, posed: Any, config: RenderConfig | None = None) -> PositionMaps:
    """Render the position maps of ``posed`` (B x V x 3 or V x 3 posed positions of ``mesh``'s vertices).

    The mesh is rasterised once per config (cached, see :func:`rasterize`); each pose then
    costs one gather and weighted sum on ``config.device``.

    Args:
        mesh: the canonical template mesh (:class:`RenderMesh`).
        posed: per-vertex posed positions (root orientation removed, no translation), numpy or torch.
        config: views, box, resolution, backend and output device (default: ``RenderConfig()``, 128²).
    """
    config = config or RenderConfig()
    if not isinstance(mesh, RenderMesh):
        raise InvalidInputError(f"mesh is a {type(mesh).__name__}", "a RenderMesh(vertices, faces)")
    attr = check_posed(posed, mesh.num_vertices)
    raster, backend = rasterize(mesh, config)
    device = torch.device(config.device)
    raster = raster.to(device)
    faces = torch.from_numpy(mesh.faces).to(device)
    chunks = [
        interpolate_attributes(raster, faces, attr[i : i + POSES_PER_CHUNK].to(device))
        for i in range(0, attr.shape[0], POSES_PER_CHUNK)
    ]
    maps = chunks[0] if len(chunks) == 1 else torch.cat(chunks)
    masks = raster.masks[None].expand(attr.shape[0], -1, -1, -1).clone()
    return PositionMaps(maps=maps, masks=masks, backend=backend)
