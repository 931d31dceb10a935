"""One entry point for every export format: a motion of an avatar's outfit written as a file.

Formats (:data:`EXPORT_FORMATS`):

- ``glb``: glTF 2.0 binary, the template mesh decoded per frame as morph targets with a
  frame-switching animation (:mod:`fite_core.export.gltf`);
- ``ply_mesh``: a zip of one binary PLY mesh per frame, the template's faces in every frame
  (:func:`fite_core.export.plyseq.write_ply_mesh_zip`);
- ``poisson_ply``: a zip of one screened-Poisson mesh per frame of the predicted point clouds
  (:func:`fite_core.export.plyseq.write_poisson_zip`; a new topology per frame, slower).

``method="lbs"`` exports the ``lbs`` baseline instead (the template posed by LBS only).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from fite_core.avatar.animate import DEFAULT_BATCH, animate
from fite_core.avatar.artefact import Avatar
from fite_core.data.poisson import PoissonConfig
from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import animate_lbs
from fite_core.export.gltf import write_glb
from fite_core.export.mesh import DEFAULT_NEIGHBOURS, animate_mesh, lbs_mesh
from fite_core.export.plyseq import write_ply_mesh_zip, write_poisson_zip
from fite_core.progress import NULL_PROGRESS, Progress


@dataclass(frozen=True)
class ExportFormat:
    """A file format of :func:`export_motion`: its file suffix and media type."""

    name: str
    suffix: str
    media_type: str
    description: str


EXPORT_FORMATS: dict[str, ExportFormat] = {
    f.name: f
    for f in (
        ExportFormat(
            "glb", ".glb", "model/gltf-binary", "glTF 2.0 binary: the template mesh, a morph target per frame"
        ),
        ExportFormat("ply_mesh", ".zip", "application/zip", "zip of binary PLY meshes, the template's faces per frame"),
        ExportFormat("poisson_ply", ".zip", "application/zip", "zip of screened-Poisson PLY meshes, one per frame"),
    )
}
METHODS = ("fite", "lbs")


def export_format(name: str) -> ExportFormat:
    """The format called ``name``; :class:`InvalidInputError` listing the formats otherwise."""
    if name not in EXPORT_FORMATS:
        raise InvalidInputError(f"unknown export format {name!r}", " | ".join(EXPORT_FORMATS))
    return EXPORT_FORMATS[name]


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_motion` wrote.

    Attributes:
        path: the file.
        format: its format's name.
        frames: frames in it.
        vertices: vertices per frame (fixed-topology formats; None for ``poisson_ply``).
        faces: faces per frame (fixed-topology formats; None for ``poisson_ply``).
        size: file size in bytes.
        seconds: wall time of the export.
    """

    path: Path
    format: str
    frames: int
    vertices: int | None
    faces: int | None
    size: int
    seconds: float


def export_motion(
    avatar: Avatar,
    outfit: str,
    poses: object,
    transl: object | None,
    fps: float,
    fmt: str,
    path: str | Path,
    method: str = "fite",
    normals: bool = True,
    neighbours: int = DEFAULT_NEIGHBOURS,
    poisson: PoissonConfig | None = None,
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
) -> ExportResult:
    """Write ``outfit`` of ``avatar`` in the poses (T x 72, translations T x 3 or None) as ``fmt``.

    ``normals`` (``glb`` only) adds per-frame normals; ``neighbours`` is how many template points
    a vertex's code is interpolated from (:func:`fite_core.export.mesh.vertex_inputs`);
    ``poisson`` the reconstruction's settings (``poisson_ply`` only).

    Raises:
        InvalidInputError: unknown format, method or outfit; NaN/Inf poses; a frame Poisson cannot mesh.
        ShapeError: poses not T x 72, or not one translation per pose.
    """
    start = time.perf_counter()
    spec = export_format(fmt)
    if method not in METHODS:
        raise InvalidInputError(f"unknown method {method!r}", " | ".join(METHODS))
    avatar.outfit(outfit)
    out = Path(path)
    vertices = faces = None
    if spec.name == "poisson_ply":
        if method == "lbs":
            frames = animate_lbs(avatar, outfit, poses, transl, batch_size=batch_size, progress=progress)
        else:
            frames = animate(avatar, outfit, poses, transl, batch_size, progress)
        write_poisson_zip(out, frames, poisson, progress)
        count = frames.num_frames
    else:
        if method == "lbs":
            anim = lbs_mesh(avatar, outfit, poses, transl, fps, batch_size, progress)
        else:
            anim = animate_mesh(avatar, outfit, poses, transl, fps, batch_size, neighbours, progress)
        extras = {"outfit": outfit, "method": method}
        if spec.name == "glb":
            write_glb(out, anim, normals=normals, extras=extras, progress=progress)
        else:
            write_ply_mesh_zip(out, anim, progress)
        count, vertices, faces = anim.num_frames, anim.num_vertices, anim.num_faces
    return ExportResult(
        path=out,
        format=spec.name,
        frames=count,
        vertices=vertices,
        faces=faces,
        size=out.stat().st_size,
        seconds=time.perf_counter() - start,
    )
