"""PNG previews: a mesh or a point cloud rendered off-screen with pyrender on OSMesa (8-bit colour).

The camera is fixed relative to the geometry: it looks along -Z at the centre of the bounding
box from in front of the body (SMPL bodies face +Z, +Y up), far enough that the whole box fits
the picture with :attr:`PreviewConfig.margin` to spare. Meshes are shaded (a light at the
camera plus ambient light, a neutral colour); points are coloured by their normals
(``(n + 1) / 2``, the viewer's "colour by normal") and drawn unlit as GL points.

``PYOPENGL_PLATFORM`` must be ``osmesa`` before anything imports OpenGL (set here with
``setdefault``, as :mod:`fite_core.avatar.render.osmesa` does); needs libOSMesa. A renderer is made
per picture and freed after it; renders are serialised by a lock. pyrender's ``Mesh.bounds``
(and so ``Scene.bounds``, ``centroid``, ``scale``) uses ``np.infty``, which numpy 2 removed: this
module never calls them (the camera comes from the geometry's own bounds).

Dimension legend: V vertices, F faces, N points, H height, W width.
"""

from __future__ import annotations

import io
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
from jaxtyping import Float, Int, UInt8  # noqa: E402

from fite_core.atomic import atomic_open  # noqa: E402
from fite_core.errors import InvalidInputError, ShapeError  # noqa: E402

MAX_SIDE = 4096
AUTO_POINT_COVER = 0.4  # about the share of the picture a framed body covers, front and back points together
AUTO_POINT_SIZE = (2.0, 12.0)
_LOCK = threading.Lock()


@dataclass(frozen=True)
class PreviewConfig:
    """How a preview is drawn.

    Attributes:
        width, height: picture size in pixels.
        yfov_deg: vertical field of view of the perspective camera.
        margin: the bounding box fills at most 1 / margin of the picture's height or width.
        background: RGB in [0, 1].
        mesh_colour: RGB in [0, 1] of a mesh's material.
        point_size: GL point size of point clouds, pixels (None: from the picture size and the number of
            points, so that a body's cloud looks closed: ``sqrt(AUTO_POINT_COVER x W x H / N)``, clipped
            to ``AUTO_POINT_SIZE``).
        light_intensity: the camera light's intensity.
    """

    width: int = 512
    height: int = 512
    yfov_deg: float = 35.0
    margin: float = 1.15
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mesh_colour: tuple[float, float, float] = (0.72, 0.68, 0.62)
    point_size: float | None = None
    light_intensity: float = 3.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= MAX_SIDE:
                raise InvalidInputError(f"preview {name} = {value!r}", f"16 to {MAX_SIDE} pixels")
        if not 5.0 <= self.yfov_deg <= 120.0:
            raise InvalidInputError(f"yfov_deg = {self.yfov_deg}", "5 to 120 degrees")
        if not self.margin >= 1.0:
            raise InvalidInputError(f"margin = {self.margin}", "at least 1")


def camera_pose(
    lo: Float[np.ndarray, " 3"], hi: Float[np.ndarray, " 3"], config: PreviewConfig
) -> Float[np.ndarray, "4 4"]:
    """Camera-to-world transform of a camera in front of the box (+Z), looking along -Z at its centre."""
    centre = (lo + hi) / 2.0
    size = np.maximum(hi - lo, 1e-6)
    tan_y = math.tan(math.radians(config.yfov_deg) / 2.0)
    tan_x = tan_y * config.width / config.height
    distance = config.margin * max(size[1] / 2.0 / tan_y, size[0] / 2.0 / tan_x) + size[2] / 2.0
    pose = np.eye(4)
    pose[:3, 3] = centre + np.array([0.0, 0.0, distance])
    return pose


def _check_points(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 1:
        raise ShapeError(f"{name} have shape {a.shape}", "N x 3 (N >= 1)")
    if not np.isfinite(a).all():
        raise InvalidInputError(f"{name} contain NaN or Inf", "finite values")
    return a


def auto_point_size(config: PreviewConfig, num_points: int) -> float:
    """The point size of :attr:`PreviewConfig.point_size` ``None`` for ``num_points`` points."""
    size = math.sqrt(AUTO_POINT_COVER * config.width * config.height / max(num_points, 1))
    return float(min(max(size, AUTO_POINT_SIZE[0]), AUTO_POINT_SIZE[1]))


def _render(
    scene: object, lo: np.ndarray, hi: np.ndarray, config: PreviewConfig, flat: bool, point_size: float = 1.0
) -> np.ndarray:
    import pyrender

    cam = pyrender.PerspectiveCamera(yfov=math.radians(config.yfov_deg), aspectRatio=config.width / config.height)
    pose = camera_pose(lo, hi, config)
    scene.add(cam, pose=pose)  # type: ignore[attr-defined]
    if not flat:
        scene.add(pyrender.DirectionalLight(intensity=config.light_intensity), pose=pose)  # type: ignore[attr-defined]
    flags = pyrender.RenderFlags.FLAT if flat else pyrender.RenderFlags.NONE
    with _LOCK:
        renderer = pyrender.OffscreenRenderer(config.width, config.height, point_size=point_size)
        try:
            colour, _depth = renderer.render(scene, flags=flags)
        finally:
            renderer.delete()
    return np.ascontiguousarray(colour[..., :3], dtype=np.uint8)


def render_mesh(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], config: PreviewConfig | None = None
) -> UInt8[np.ndarray, "H W 3"]:
    """A shaded picture of a triangle mesh (see the module docstring)."""
    import pyrender
    import trimesh

    cfg = config or PreviewConfig()
    v = _check_points("vertices", vertices)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or f.min() < 0 or f.max() >= len(v):
        raise ShapeError(f"faces have shape {f.shape}", f"F x 3 indices into the {len(v)} vertices")
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(*cfg.mesh_colour, 1.0), roughnessFactor=0.8)
    mesh = pyrender.Mesh.from_trimesh(trimesh.Trimesh(v, f, process=False), material=material, smooth=True)
    scene = pyrender.Scene(bg_color=(*cfg.background, 1.0), ambient_light=(0.35, 0.35, 0.35))
    scene.add(mesh)
    return _render(scene, v.min(axis=0), v.max(axis=0), cfg, flat=False)


def render_points(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], config: PreviewConfig | None = None
) -> UInt8[np.ndarray, "H W 3"]:
    """A picture of a point cloud coloured by its normals (see the module docstring)."""
    import pyrender

    cfg = config or PreviewConfig()
    p = _check_points("points", points)
    n = _check_points("normals", normals)
    if n.shape != p.shape:
        raise ShapeError(f"points {p.shape}, normals {n.shape}", "one normal per point")
    colours = np.clip((n + 1.0) / 2.0, 0.0, 1.0)
    scene = pyrender.Scene(bg_color=(*cfg.background, 1.0))
    scene.add(pyrender.Mesh.from_points(p, colors=colours))
    size = cfg.point_size if cfg.point_size is not None else auto_point_size(cfg, len(p))
    return _render(scene, p.min(axis=0), p.max(axis=0), cfg, flat=True, point_size=size)


def png_bytes(image: UInt8[np.ndarray, "H W 3"]) -> bytes:
    """``image`` (uint8 RGB) as PNG bytes."""
    from PIL import Image

    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ShapeError(f"image {a.shape} {a.dtype}", "H x W x 3 uint8 RGB")
    buf = io.BytesIO()
    Image.fromarray(a, mode="RGB").save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def save_png(path: str | Path, image: UInt8[np.ndarray, "H W 3"]) -> Path:
    """Write ``image`` as a PNG file, atomically."""
    data = png_bytes(image)
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def background_mask(image: UInt8[np.ndarray, "H W 3"], config: PreviewConfig | None = None) -> np.ndarray:
    """Pixels that are the background colour (H x W booleans), e.g. to check a preview shows something."""
    cfg = config or PreviewConfig()
    bg = np.round(np.asarray(cfg.background) * 255.0).astype(np.int16)
    return (np.abs(np.asarray(image, dtype=np.int16) - bg) <= 1).all(axis=2)
