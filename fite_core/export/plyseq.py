"""Mesh sequences as a zip of binary PLY meshes (``frame_0000.ply`` ...), one per frame.

- :func:`write_ply_mesh_zip`: the fixed-topology :class:`~fite_core.export.mesh.MeshAnimation`
  (the template's faces in every frame: vertex i is the same surface point in every file).
- :func:`write_poisson_zip`: screened-Poisson meshes of the animation's point clouds (the points
  and normals stage two predicts), one per frame, by the evaluation's
  :func:`fite_core.data.poisson.poisson_reconstruct`: watertight, but a new topology per frame.

Each member is a binary little-endian PLY: ``x y z nx ny nz`` float32 per vertex (geometric
vertex normals of that frame's mesh) and ``vertex_indices`` (uchar count, int32 indices) per
face. The zip is written to a temporary file and renamed at the end (atomic); its members are
deflated (level :data:`ZIP_LEVEL`: the faces, repeated in every frame, shrink several times).

Dimension legend: T frames, V vertices, F faces.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import atomic_path
from fite_core.avatar.animate import AnimationFrames
from fite_core.data.poisson import PoissonConfig, poisson_reconstruct
from fite_core.errors import ShapeError
from fite_core.export.mesh import MeshAnimation, vertex_normals
from fite_core.progress import NULL_PROGRESS, Progress

FRAME_NAME = "frame_{:04d}.ply"
ZIP_LEVEL = 1
_VERTEX_FIELDS = ("x", "y", "z", "nx", "ny", "nz")


def mesh_ply_bytes(
    vertices: Float[np.ndarray, "V 3"], normals: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> bytes:
    """A binary little-endian PLY mesh with per-vertex normals (see the module docstring)."""
    v, n, f = np.asarray(vertices), np.asarray(normals), np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or n.shape != v.shape or f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"vertices {v.shape}, normals {n.shape}, faces {f.shape}", "V x 3, V x 3 and F x 3")
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
    header += "".join(f"property float {k}\n" for k in _VERTEX_FIELDS)
    header += f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    face_rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["idx"] = f
    body = np.ascontiguousarray(np.concatenate([v, n], axis=1), dtype="<f4").tobytes()
    return header.encode("ascii") + body + face_rec.tobytes()


def _write_zip(
    path: str | Path, members: list[str], make: Callable[[int], bytes], progress: Progress, stage: str
) -> Path:
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=ZIP_LEVEL) as zf:
        for k, name in enumerate(members):
            progress.check_cancelled()
            zf.writestr(name, make(k))
            progress.update(stage, k + 1, len(members))
    return Path(path)


def write_ply_mesh_zip(path: str | Path, anim: MeshAnimation, progress: Progress = NULL_PROGRESS) -> Path:
    """A zip of one PLY mesh per frame, all with the template's faces."""

    def frame(k: int) -> bytes:
        return mesh_ply_bytes(anim.vertices[k], anim.vertex_normals(k), anim.faces)

    names = [FRAME_NAME.format(k) for k in range(anim.num_frames)]
    return _write_zip(path, names, frame, progress, "export.ply_mesh")


def write_poisson_zip(
    path: str | Path,
    frames: AnimationFrames,
    config: PoissonConfig | None = None,
    progress: Progress = NULL_PROGRESS,
) -> Path:
    """A zip of one screened-Poisson mesh per frame of the point clouds ``frames``.

    Raises:
        InvalidInputError: a frame Poisson cannot mesh (too few points, no surface).
    """

    def frame(k: int) -> bytes:
        mesh = poisson_reconstruct(frames.points[k], frames.normals[k], config, source=FRAME_NAME.format(k))
        return mesh_ply_bytes(mesh.vertices, vertex_normals(mesh.vertices, mesh.faces), mesh.faces)

    names = [FRAME_NAME.format(k) for k in range(frames.num_frames)]
    return _write_zip(path, names, frame, progress, "export.poisson")
