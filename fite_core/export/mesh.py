"""Fixed-topology animated meshes: the outfit's template mesh decoded through the stage-two networks.

Stage two decodes *template points* p_k, each with its skinning weights and its auto-decoded
geometric feature g_k (a learned code per point, see :mod:`fite_core.avatar.decoder`). The
template *mesh* (the one the position maps are rendered from) has its own vertices and vertex
weights, but no codes: they exist only for the template points. :func:`vertex_inputs` derives
each vertex's code by inverse-distance weighting of the codes of its ``neighbours`` nearest
template points in canonical space (the points lie on the same surface, a sampling step apart;
``neighbours=1`` takes the nearest point's code as it is; a vertex that coincides with a point
takes that point's code exactly). Every other input of the decoder is the vertex's own: its
canonical position, its skinning weights and its projection into the position maps' views.

The decoder is per point (its BatchNorm layers run in eval mode), so a vertex is decoded exactly
as a template point at the same place with the same code would be: :func:`animate_mesh` runs the
avatar's own animation path (:func:`fite_core.avatar.animate.animate_entry`, the same position
maps, transforms and translations) on the vertices. Vertex ``i`` of every frame is the same
surface point (correspondence kept), and the faces are the template's for every frame.

Normals: :attr:`MeshAnimation.normals` are the network's predicted normals at the vertices;
:func:`vertex_normals` gives the geometric (area-weighted face) normals of a frame, which match
the faces (what a mesh file stores).

Dimension legend: T frames, V template mesh vertices, F faces, N template points, K neighbours,
G C_geom.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from fite_core.avatar.animate import DEFAULT_BATCH, animate_entry
from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.posing import check_motion
from fite_core.avatar.render import PosMapCache
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.eval.baselines import lbs_frames
from fite_core.progress import NULL_PROGRESS, Progress

DEFAULT_NEIGHBOURS = 4
COINCIDENT_M = 1e-9  # a vertex this close to a template point takes that point's code
NORMAL_EPS = 1e-12
STAGE = "export.decode"


@dataclass(frozen=True, eq=False)
class VertexInputs:
    """The decoder's per-point inputs at the template mesh's vertices (canonical space).

    Attributes:
        vertices: the canonical template mesh vertices.
        weights: their skinning weights (the template's vertex weights).
        geom: their geometric features, interpolated from the template points' (module docstring).
        neighbours: template points each code was interpolated from.
    """

    vertices: Float[np.ndarray, "V 3"]
    weights: Float[np.ndarray, "V J"]
    geom: Float[np.ndarray, "V G"]
    neighbours: int


@dataclass(frozen=True, eq=False)
class MeshAnimation:
    """One mesh per frame, all with the template's faces (scan frame, translation included).

    Attributes:
        vertices: decoded vertex positions per frame (float32).
        normals: the network's predicted unit normals at the vertices (float32).
        faces: the template mesh's triangles, the same for every frame.
        fps: frames per second of the motion.
    """

    vertices: Float[np.ndarray, "T V 3"]
    normals: Float[np.ndarray, "T V 3"]
    faces: Int[np.ndarray, "F 3"]
    fps: float

    def __post_init__(self) -> None:
        v, n, f = self.vertices, self.normals, self.faces
        if v.ndim != 3 or v.shape[2] != 3 or v.shape[0] < 1 or n.shape != v.shape:
            raise ShapeError(f"vertices {v.shape}, normals {n.shape}", "T x V x 3 each (T >= 1), the same shape")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1:
            raise ShapeError(f"faces {f.shape}", "F x 3 triangles (F >= 1)")
        if f.min() < 0 or f.max() >= v.shape[1]:
            raise InvalidInputError(f"face indices span {f.min()}..{f.max()}", f"0..{v.shape[1] - 1}")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise InvalidInputError(f"fps = {self.fps!r}", "a positive frame rate")

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def vertex_normals(self, frame: int) -> Float[np.ndarray, "V 3"]:
        """Geometric normals of frame ``frame`` (see :func:`vertex_normals`)."""
        return vertex_normals(self.vertices[frame], self.faces)


def _face_normals(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, "F 3"]:
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area


def _unit(acc: Float[np.ndarray, "V 3"]) -> Float[np.ndarray, "V 3"]:
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return (acc / np.maximum(length, NORMAL_EPS)).astype(np.float32)


def vertex_normals(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, "V 3"]:
    """Area-weighted vertex normals of a triangle mesh, unit length (float32; 0 at an unused vertex).

    Sums the face normals into the vertices with one ``np.bincount`` per axis (the fast path of
    :func:`vertex_normals_reference`).
    """
    face_n = _face_normals(vertices, faces)
    index = np.asarray(faces, dtype=np.int64).reshape(-1)
    per_corner = np.repeat(face_n, 3, axis=0)
    n = len(vertices)
    acc = np.stack([np.bincount(index, weights=per_corner[:, ax], minlength=n) for ax in range(3)], axis=1)
    return _unit(acc)


def vertex_normals_reference(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> Float[np.ndarray, "V 3"]:
    """Slow reference of :func:`vertex_normals`: each face's normal added to its three vertices in a loop."""
    face_n = _face_normals(vertices, faces)
    acc = np.zeros((len(vertices), 3))
    for f, normal in zip(np.asarray(faces), face_n, strict=True):
        for corner in f:
            acc[corner] += normal
    return _unit(acc)


def vertex_inputs(entry: OutfitEntry, neighbours: int = DEFAULT_NEIGHBOURS) -> VertexInputs:
    """The decoder inputs of the outfit's template mesh vertices (see the module docstring)."""
    if isinstance(neighbours, bool) or not isinstance(neighbours, int) or neighbours < 1:
        raise InvalidInputError(f"neighbours = {neighbours!r}", "a positive number of template points")
    k = min(neighbours, entry.num_points)
    vertices = np.asarray(entry.vertices, dtype=np.float64)
    dist, idx = cKDTree(np.asarray(entry.points, dtype=np.float64)).query(vertices, k=k)
    dist, idx = dist.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    weights = 1.0 / np.maximum(dist, COINCIDENT_M)
    weights[dist[:, 0] <= COINCIDENT_M] = np.eye(k)[0]  # on a point: its own code
    weights /= weights.sum(axis=1, keepdims=True)
    geom = np.einsum("vk,vkg->vg", weights, np.asarray(entry.geom, dtype=np.float64)[idx])
    return VertexInputs(
        vertices=np.asarray(entry.vertices, np.float32),
        weights=np.asarray(entry.vertex_weights, np.float32),
        geom=geom.astype(np.float32),
        neighbours=k,
    )


def vertex_entry(entry: OutfitEntry, inputs: VertexInputs) -> OutfitEntry:
    """``entry`` with its template points replaced by the mesh vertices (same mesh, same position maps)."""
    return replace(
        entry,
        points=inputs.vertices,
        normals=vertex_normals(inputs.vertices, entry.faces),
        point_weights=inputs.weights,
        geom=inputs.geom,
    )


def animate_mesh(
    avatar: Avatar,
    outfit: str,
    poses: object,
    transl: object | None = None,
    fps: float = 30.0,
    batch_size: int = DEFAULT_BATCH,
    neighbours: int = DEFAULT_NEIGHBOURS,
    progress: Progress = NULL_PROGRESS,
    cache: PosMapCache | None = None,
    device: str = "cpu",
) -> MeshAnimation:
    """The template mesh of ``outfit`` decoded in every pose (T x 72, translations T x 3 or None).

    Raises:
        InvalidInputError: unknown outfit, NaN/Inf poses, a bad ``neighbours`` or ``fps``.
        ShapeError: poses not T x 72, or not one translation per pose.
    """
    entry = avatar.outfit(outfit)
    check_motion(poses, transl)
    mesh_entry = vertex_entry(entry, vertex_inputs(entry, neighbours))
    model = avatar.build_model(device)
    frames = animate_entry(
        model, mesh_entry, avatar.skeleton, avatar.render_config, poses, transl, batch_size, progress, cache, STAGE
    )
    return MeshAnimation(
        vertices=frames.points, normals=frames.normals, faces=np.asarray(entry.faces, np.int64), fps=float(fps)
    )


def lbs_mesh(
    avatar: Avatar,
    outfit: str,
    poses: object,
    transl: object | None = None,
    fps: float = 30.0,
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
) -> MeshAnimation:
    """The ``lbs`` baseline as a mesh: the template mesh posed by LBS only (no networks)."""
    entry = avatar.outfit(outfit)
    vertices = np.asarray(entry.vertices, np.float32)
    posed = lbs_frames(
        replace(
            entry,
            points=vertices,
            normals=vertex_normals(vertices, entry.faces),
            point_weights=np.asarray(entry.vertex_weights, np.float32),
        ),
        avatar.skeleton,
        poses,
        transl,
        batch_size,
        progress,
    )
    return MeshAnimation(posed.points, posed.normals, np.asarray(entry.faces, np.int64), float(fps))


def canonical_mesh(avatar: Avatar, outfit: str, device: str = "cpu") -> MeshAnimation:
    """One frame: the outfit decoded in the avatar's canonical pose (no translation), e.g. for a preview."""
    pose = np.asarray(avatar.skeleton.canonical_pose, dtype=np.float64)[None]
    return animate_mesh(avatar, outfit, pose, device=device, batch_size=1)
