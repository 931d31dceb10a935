"""The fast path: float32 off-screen rendering through OSMesa, driving PyOpenGL directly.

Environment: ``PYOPENGL_PLATFORM`` must be ``osmesa`` *before* anything imports ``OpenGL``;
this module sets it with ``os.environ.setdefault`` at import. If another module imported
PyOpenGL first with another platform (EGL, GLX), OSMesa cannot be used in that process and
:class:`RendererUnavailable` says so. Needs the system library libOSMesa (Debian:
``libosmesa6``) and PyOpenGL 3.1.10 (3.1.0, pinned by pyrender, lacks
``OSMesaCreateContextAttribs``).

Why not pyrender: its OSMesa platform reads colour back as 8 bits and reports no framebuffer
support, and its orthographic depth read-back uses the perspective formula. Here: an OpenGL
3.3 core context, a framebuffer object with a ``GL_RGBA32F`` colour renderbuffer (no
multisampling) and a ``GL_DEPTH_COMPONENT32F`` depth renderbuffer, depth test ``GL_LESS``,
background 0, and a tiny shader that writes, per pixel, the visible triangle's index
(``gl_PrimitiveID``, exact in float32 below 2^24 faces), two interpolated barycentric
coordinates, and 1 as alpha (the coverage mask). The views are tiles of one framebuffer (a
2 x 2 grid for 4 views), read back with one ``glReadPixels``. The rasterisation does not
depend on the pose, so it runs once per mesh and view set and every pose's position maps are
interpolated from it (:mod:`fite_core.avatar.render.fragments`); this is the same arithmetic
as a shader that outputs the interpolated colour, at a fraction of the cost per pose.

Vertices are given to GL already projected and snapped to the subpixel grid
(:func:`ndc_positions`), see :data:`fite_core.avatar.render.views.SUBPIXEL_BITS`.

One context per process, created lazily on first use. Calls are serialised by a lock and the
context is made current on the calling thread at each call, so any thread may render, one at
a time. Fork: llvmpipe's rasteriser threads do not survive ``fork``, so a child of a process
that has rendered would hang on its first draw; it gets :class:`RendererUnavailable` instead
(``backend="auto"`` then falls back to the reference). Render only after forking (Celery
prefork workers: never in the parent), use the ``spawn`` start method, or set
``LP_NUM_THREADS=0`` (single-threaded llvmpipe) before the first render, in which case a
forked child creates its own context.

Dimension legend: V vertices, F faces, N views, H height, W width, K covered pixels.

"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import ctypes  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import threading  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from types import ModuleType  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from jaxtyping import Float, Int  # noqa: E402

from fite_core.avatar.render.fragments import Rasterization  # noqa: E402
from fite_core.avatar.render.views import RenderBox, View, rasterization_coordinates  # noqa: E402
from fite_core.errors import FiteError  # noqa: E402

logger = logging.getLogger(__name__)

GL_VERSION = (3, 3)
_FLOAT_BYTES = 4
_MASK_THRESHOLD = 0.5
_MAX_FRAMEBUFFER_PIXELS = 8192
"""Framebuffer side limit in pixels (llvmpipe allows 16384)."""
_MAX_EXACT_FACE_ID = 2**24
_INSTALL_HINT = (
    "install the OSMesa library (Debian/Ubuntu: apt-get install libosmesa6) and PyOpenGL==3.1.10 "
    "(pip install PyOpenGL==3.1.10, after pyrender), set PYOPENGL_PLATFORM=osmesa before anything imports "
    "OpenGL, or use backend='reference'"
)

_VERTEX_SHADER = """
#version 330 core
layout(location = 0) in vec3 ndc_position;
noperspective out vec2 bary;
void main() {
    int corner = gl_VertexID % 3;
    bary = vec2(corner == 0 ? 1.0 : 0.0, corner == 1 ? 1.0 : 0.0);
    gl_Position = vec4(ndc_position, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330 core
noperspective in vec2 bary;
layout(location = 0) out vec4 colour;
void main() {
    colour = vec4(float(gl_PrimitiveID), bary, 1.0);
}
"""


class RendererUnavailable(FiteError):
    """The OSMesa renderer cannot run here; the message says why and what to install."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"OSMesa float renderer unavailable: {reason}; {_INSTALL_HINT}")


@dataclass(frozen=True)
class _GL:
    gl: ModuleType
    osmesa: ModuleType


_gl_modules: _GL | None = None
_gl_failure: str | None = None


def _load_gl() -> _GL:
    """Import PyOpenGL's GL and OSMesa bindings once; raise RendererUnavailable on failure."""
    global _gl_modules, _gl_failure
    if _gl_modules is not None:
        return _gl_modules
    if _gl_failure is not None:
        raise RendererUnavailable(_gl_failure)
    platform = os.environ.get("PYOPENGL_PLATFORM", "")
    try:
        if platform.lower() != "osmesa":
            raise RuntimeError(f"PYOPENGL_PLATFORM is {platform!r}, not 'osmesa'")
        import OpenGL
        import OpenGL.platform

        plat_name = type(OpenGL.platform.PLATFORM).__name__
        if "osmesa" not in plat_name.lower():
            raise RuntimeError(f"PyOpenGL was already loaded with platform {plat_name}")
        from OpenGL import GL, osmesa

        if not hasattr(osmesa, "OSMesaCreateContextAttribs"):
            raise RuntimeError(f"PyOpenGL {OpenGL.__version__} has no OSMesaCreateContextAttribs")
    except Exception as exc:  # ImportError, missing libOSMesa (various errors), wrong platform
        _gl_failure = f"{type(exc).__name__}: {exc}"
        raise RendererUnavailable(_gl_failure) from exc
    _gl_modules = _GL(gl=GL, osmesa=osmesa)
    return _gl_modules


class _Context:
    """An OSMesa context with the shader program, a vertex buffer and the float framebuffer."""

    def __init__(self) -> None:
        mods = _load_gl()
        self.gl, self.osm = mods.gl, mods.osmesa
        osm = self.osm
        attrs = [
            osm.OSMESA_FORMAT,
            osm.OSMESA_RGBA,
            osm.OSMESA_DEPTH_BITS,
            0,
            osm.OSMESA_STENCIL_BITS,
            0,
            osm.OSMESA_PROFILE,
            osm.OSMESA_CORE_PROFILE,
            osm.OSMESA_CONTEXT_MAJOR_VERSION,
            GL_VERSION[0],
            osm.OSMESA_CONTEXT_MINOR_VERSION,
            GL_VERSION[1],
            0,
        ]
        try:
            self.ctx = osm.OSMesaCreateContextAttribs(attrs, None)
        except Exception as exc:
            raise RendererUnavailable(f"OSMesaCreateContextAttribs failed: {exc}") from exc
        if not self.ctx:
            raise RendererUnavailable(f"OSMesa could not create an OpenGL {GL_VERSION} core context")
        # The default framebuffer is never drawn to (the FBO is), but OSMesa needs one to bind.
        self._default = (ctypes.c_ubyte * 4)()
        self.pid = os.getpid()
        # Without rasteriser threads llvmpipe draws in the calling thread, and a forked child can
        # create its own context; with threads, a context made before fork is unusable after it.
        self.fork_safe = os.environ.get("LP_NUM_THREADS", "").strip() == "0"
        self.make_current()
        gl = self.gl
        self.program = self._build_program()
        self.vao = gl.glGenVertexArrays(1)
        self.position_vbo = gl.glGenBuffers(1)
        self.fbo = gl.glGenFramebuffers(1)
        self.colour_rb, self.depth_rb = gl.glGenRenderbuffers(2)
        self.fbo_size = (0, 0)
        logger.info("OSMesa context: %s, %s", gl.glGetString(gl.GL_VERSION), gl.glGetString(gl.GL_RENDERER))

    def make_current(self) -> None:
        if not self.osm.OSMesaMakeCurrent(self.ctx, self._default, self.gl.GL_UNSIGNED_BYTE, 1, 1):
            raise RendererUnavailable("OSMesaMakeCurrent failed")

    def _build_program(self) -> int:
        gl = self.gl
        program = gl.glCreateProgram()
        for kind, source in ((gl.GL_VERTEX_SHADER, _VERTEX_SHADER), (gl.GL_FRAGMENT_SHADER, _FRAGMENT_SHADER)):
            shader = gl.glCreateShader(kind)
            gl.glShaderSource(shader, source)
            gl.glCompileShader(shader)
            if not gl.glGetShaderiv(shader, gl.GL_COMPILE_STATUS):
                raise RendererUnavailable(f"shader compilation failed: {gl.glGetShaderInfoLog(shader)!r}")
            gl.glAttachShader(program, shader)
        gl.glLinkProgram(program)
        if not gl.glGetProgramiv(program, gl.GL_LINK_STATUS):
            raise RendererUnavailable(f"shader link failed: {gl.glGetProgramInfoLog(program)!r}")
        return program

    def ensure_framebuffer(self, width: int, height: int) -> None:
        """(Re)allocate the renderbuffers when the size changes."""
        if self.fbo_size == (width, height):
            return
        gl = self.gl
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, self.colour_rb)
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_RGBA32F, width, height)
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, self.depth_rb)
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_DEPTH_COMPONENT32F, width, height)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_RENDERBUFFER, self.colour_rb)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_DEPTH_ATTACHMENT, gl.GL_RENDERBUFFER, self.depth_rb)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RendererUnavailable(f"float framebuffer {width}x{height} incomplete (status {int(status):#x})")
        self.fbo_size = (width, height)

    def draw(self, corners: Float[np.ndarray, "N F3 3"], tile: int) -> Float[np.ndarray, "GH GW 4"]:
        """Draw the triangles (corner positions in NDC, per view) as a grid of tiles; RGBA, bottom-up."""
        gl = self.gl
        num_views, num_corners = corners.shape[0], corners.shape[1]
        grid_cols, grid_rows = _grid_shape(num_views)
        width, height = grid_cols * tile, grid_rows * tile
        self.ensure_framebuffer(width, height)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glDrawBuffers(1, [gl.GL_COLOR_ATTACHMENT0])
        gl.glViewport(0, 0, width, height)
        gl.glClearColor(0.0, 0.0, 0.0, 0.0)
        gl.glClearDepth(1.0)
        gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
        gl.glEnable(gl.GL_DEPTH_TEST)
        gl.glDepthFunc(gl.GL_LESS)
        for cap in (gl.GL_BLEND, gl.GL_CULL_FACE, gl.GL_DITHER, gl.GL_MULTISAMPLE, gl.GL_SCISSOR_TEST):
            gl.glDisable(cap)
        gl.glUseProgram(self.program)
        gl.glBindVertexArray(self.vao)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self.position_vbo)
        gl.glBufferData(gl.GL_ARRAY_BUFFER, corners.nbytes, corners, gl.GL_STREAM_DRAW)
        gl.glEnableVertexAttribArray(0)
        block = num_corners * 3 * _FLOAT_BYTES  # bytes of one view's corners
        for view in range(num_views):
            # first = 0 in every draw, so gl_VertexID % 3 is the corner and gl_PrimitiveID the face
            gl.glVertexAttribPointer(0, 3, gl.GL_FLOAT, gl.GL_FALSE, 0, ctypes.c_void_p(view * block))
            gl.glViewport((view % grid_cols) * tile, (view // grid_cols) * tile, tile, tile)
            gl.glDrawArrays(gl.GL_TRIANGLES, 0, num_corners)
        out = np.empty((height, width, 4), dtype=np.float32)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        gl.glReadBuffer(gl.GL_COLOR_ATTACHMENT0)
        gl.glReadPixels(0, 0, width, height, gl.GL_RGBA, gl.GL_FLOAT, out.ctypes.data_as(ctypes.c_void_p))
        return out


def _grid_shape(num_views: int) -> tuple[int, int]:
    """(columns, rows) of the tile grid of one pass: as square as possible."""
    cols = math.ceil(math.sqrt(num_views))
    return cols, math.ceil(num_views / cols)


def ndc_positions(
    vertices: Float[np.ndarray, "V 3"], views: tuple[View, ...], box: RenderBox, resolution: int
) -> Float[np.ndarray, "N V 3"]:
    """OpenGL normalised device coordinates of the (subpixel-snapped) vertices in each view.

    x: column 0..W -> -1..1; y: row 0..H (top to bottom) -> 1..-1 (OpenGL's y is up); z: the
    nearest depth ``z_max`` -> -1, the farthest ``z_min`` -> +1 (``GL_LESS`` keeps the nearest).
    Exact in float32 for power-of-two resolutions; otherwise within 1e-7 pixel, far below the
    2^-9-pixel rounding margin, so GL's own snapping lands on the same grid points.
    """
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
    out = []
    for view in views:
        pix = rasterization_coordinates(v, view, box, resolution)
        x = 2.0 * pix[:, 0] / resolution - 1.0
        y = 1.0 - 2.0 * pix[:, 1] / resolution
        z = ((box.z_max + box.z_min) - 2.0 * pix[:, 2]) / (box.z_max - box.z_min)
        out.append(torch.stack([x, y, z], -1))
    return torch.stack(out).to(torch.float32).numpy()


_context: _Context | None = None
_context_failure: tuple[int, str] | None = None  # (pid, reason) of a failed creation, not retried
_lock = threading.Lock()


def _get_context() -> _Context:
    """The process's context, created on first use (and again in a forked child); call under _lock."""
    global _context, _context_failure
    pid = os.getpid()
    if _context is not None and _context.pid == pid:
        _context.make_current()
        return _context
    if _context_failure is not None and _context_failure[0] == pid:
        raise RendererUnavailable(_context_failure[1])
    if _context is not None and not _context.fork_safe:
        # llvmpipe's rasteriser threads are not copied by fork: the first draw would hang forever.
        raise RendererUnavailable(
            f"OSMesa was initialised in process {_context.pid} before it forked this process {pid}; llvmpipe's "
            "threads do not survive fork (render only after forking, use the 'spawn' start method, or set "
            "LP_NUM_THREADS=0 before the first render)"
        )
    try:
        _context = _Context()  # after fork the parent's context is abandoned, never used
    except RendererUnavailable as exc:
        _context_failure = (pid, exc.reason)
        raise
    return _context


def ensure_osmesa() -> None:
    """Create the OSMesa context if needed.

    Raises:
        RendererUnavailable: OSMesa cannot be used in this process; the message says why.
    """
    with _lock:
        _get_context()


def osmesa_available() -> bool:
    """Whether the OSMesa renderer can run in this process (creates the context if needed)."""
    try:
        ensure_osmesa()
    except RendererUnavailable as exc:
        logger.debug("%s", exc)
        return False
    return True


def rasterize_osmesa(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    views: tuple[View, ...],
    box: RenderBox,
    resolution: int,
) -> Rasterization:
    """The visible triangle and barycentric coordinates at every covered pixel of every view.

    Inputs are assumed checked (see :func:`fite_core.avatar.render.posmap.render_position_maps`).

    Raises:
        RendererUnavailable: OSMesa cannot be used here, or the request exceeds its limits.
    """
    res, num_views, num_faces = resolution, len(views), int(faces.shape[0])
    grid_cols, grid_rows = _grid_shape(num_views)
    if max(grid_cols, grid_rows) * res > _MAX_FRAMEBUFFER_PIXELS:
        raise RendererUnavailable(
            f"{num_views} views of {res}² pixels exceed the {_MAX_FRAMEBUFFER_PIXELS}-pixel framebuffer"
        )
    if num_faces >= _MAX_EXACT_FACE_ID:
        raise RendererUnavailable(f"{num_faces} faces: face indices above 2^24 are not exact in float32")
    positions = ndc_positions(vertices, views, box, res)  # N x V x 3
    corners = np.ascontiguousarray(positions[:, np.asarray(faces).reshape(-1)])  # N x 3F x 3
    with _lock:
        grid = _get_context().draw(corners, res)
    tiles = grid[::-1].reshape(grid_rows, res, grid_cols, res, 4).transpose(0, 2, 1, 3, 4)  # top-down rows
    # view v is grid column v % cols, grid row v // cols counted from the bottom
    tiles = np.stack([tiles[grid_rows - 1 - v // grid_cols, v % grid_cols] for v in range(num_views)])  # N H W 4
    flat = tiles.reshape(-1, 4)
    pixel = np.flatnonzero(flat[:, 3] > _MASK_THRESHOLD)
    b01 = flat[pixel, 1:3]
    bary = np.concatenate([b01, 1.0 - b01.sum(1, keepdims=True)], 1)
    return Rasterization(
        pixel=torch.from_numpy(pixel.astype(np.int64)),
        face=torch.from_numpy(np.rint(flat[pixel, 0]).astype(np.int64)),
        bary=torch.from_numpy(np.ascontiguousarray(bary, dtype=np.float32)),
        num_views=num_views,
        resolution=res,
    )
