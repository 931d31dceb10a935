"""Position maps of stage two: the canonical template rendered with posed positions as colour.

``views`` defines the 4 orthographic views, the visible box and the projection (also used to
sample pixel-aligned features); ``osmesa`` is the float32 OSMesa fast path (it sets
``PYOPENGL_PLATFORM=osmesa`` before importing OpenGL); ``reference`` the torch rasteriser;
``fragments`` the pose-independent rasterisation and the per-pose interpolation; ``posmap`` the
public API; ``cache`` renders each pose once.
"""

from fite_core.avatar.render.cache import CacheStats, PosMapCache, pose_key
from fite_core.avatar.render.fragments import Rasterization, interpolate_attributes
from fite_core.avatar.render.osmesa import RendererUnavailable, osmesa_available
from fite_core.avatar.render.posmap import (
    PositionMaps,
    RenderMesh,
    rasterize,
    render_position_maps,
    resolve_backend,
)
from fite_core.avatar.render.views import (
    BACKENDS,
    REFERENCE_BOX,
    REFERENCE_VIEWS,
    RENDER_PRESETS,
    RenderBox,
    RenderConfig,
    View,
    pixel_coordinates,
    project_points,
    project_to_views,
)

__all__ = [
    "BACKENDS",
    "REFERENCE_BOX",
    "REFERENCE_VIEWS",
    "RENDER_PRESETS",
    "CacheStats",
    "PosMapCache",
    "PositionMaps",
    "Rasterization",
    "RenderBox",
    "RenderConfig",
    "RenderMesh",
    "RendererUnavailable",
    "View",
    "interpolate_attributes",
    "osmesa_available",
    "pixel_coordinates",
    "pose_key",
    "project_points",
    "project_to_views",
    "rasterize",
    "render_position_maps",
    "resolve_backend",
]
