"""The body model: a skinned template mesh on the SMPL skeleton.

Dimension legend: V vertices, F faces, J joints, S shape coefficients, P pose-blendshape
features (9 x (J - 1)), B batch.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float, Int

from fite_core.atomic import save_npz_atomic
from fite_core.body.joints import SMPL_JOINT_NAMES
from fite_core.body.lbs import LBSOutput, lbs
from fite_core.body.shape_space import (
    ShapeSpace,
    check_betas,
    shape_offsets,
    shape_offsets_np,
    shaped_joints,
    shaped_joints_np,
)
from fite_core.errors import InvalidInputError, ShapeError

WEIGHT_SUM_TOLERANCE = 1e-4


def _shape_error(name: str, arr: np.ndarray, accepted: str) -> ShapeError:
    return ShapeError(f"{name} has shape {arr.shape}", accepted=accepted)


@dataclass(frozen=True, eq=False)
class BodyModel:
    """A skinned body: rest (T-pose) mesh, weights and skeleton, SMPL conventions.

    Attributes:
        vertices: rest vertices, metres, Y up, facing +Z, left at +X.
        faces: triangle vertex indices.
        weights: skinning weights; each row sums to one.
        joints: rest joint positions (identity joint frames in the rest pose).
        parents: parent of each joint, -1 for the root; parents[j] < j.
        joint_names: name of each joint (SMPL's 24 names by default).
        shape_dirs: shape blendshapes (optional).
        pose_dirs: pose blendshapes (optional), driven by (R_j - I) of joints 1..J-1.
        joint_regressor: maps (shaped) vertices to joints (optional; used with shape_dirs): a
            shape's joints are ``joints + joint_regressor @ (shape_dirs · betas)``.
        name: a short human-readable name.
        shape_space: what the shape blendshapes mean and the range of betas they accept
            (optional; the built-in body's, :mod:`fite_core.body.shape_space`).
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    weights: Float[np.ndarray, "V J"]
    joints: Float[np.ndarray, "J 3"]
    parents: Int[np.ndarray, " J"]
    joint_names: tuple[str, ...] = SMPL_JOINT_NAMES
    shape_dirs: Float[np.ndarray, "V 3 S"] | None = None
    pose_dirs: Float[np.ndarray, "V 3 P"] | None = None
    joint_regressor: Float[np.ndarray, "J V"] | None = None
    name: str = "body"
    shape_space: ShapeSpace | None = None
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        v, f, w, j, p = self.vertices, self.faces, self.weights, self.joints, self.parents
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
            raise _shape_error("vertices", v, "V x 3 with V >= 4")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
            raise _shape_error("faces", f, "F x 3 triangles with F >= 4")
        nv, nj = v.shape[0], j.shape[0]
        if j.ndim != 2 or j.shape[1] != 3:
            raise _shape_error("joints", j, "J x 3")
        if w.shape != (nv, nj):
            raise _shape_error("weights", w, f"{nv} x {nj} (vertices x joints)")
        if p.shape != (nj,):
            raise _shape_error("parents", p, f"{nj} parent indices")
        if len(self.joint_names) != nj:
            raise InvalidInputError(f"{len(self.joint_names)} joint names for {nj} joints", "one name per joint")
        if p[0] != -1 or any(not (0 <= p[i] < i) for i in range(1, nj)):
            raise InvalidInputError(
                f"parent table {p.tolist()} is not a tree in topological order",
                "parents[0] == -1 and 0 <= parents[j] < j",
            )
        if f.min() < 0 or f.max() >= nv:
            raise InvalidInputError(
                f"face indices span [{int(f.min())}, {int(f.max())}] for {nv} vertices",
                f"indices in [0, {nv - 1}]",
            )
        for name, arr in (("vertices", v), ("weights", w), ("joints", j)):
            if not np.isfinite(arr).all():
                raise InvalidInputError(f"{name} contain NaN or Inf", "finite numbers")
        if self.shape_dirs is not None and self.shape_dirs.shape[:2] != (nv, 3):
            raise _shape_error("shape_dirs", self.shape_dirs, f"{nv} x 3 x S")
        if self.pose_dirs is not None and self.pose_dirs.shape != (nv, 3, 9 * (nj - 1)):
            raise _shape_error("pose_dirs", self.pose_dirs, f"{nv} x 3 x {9 * (nj - 1)}")
        if self.joint_regressor is not None and self.joint_regressor.shape != (nj, nv):
            raise _shape_error("joint_regressor", self.joint_regressor, f"{nj} x {nv}")
        for name, opt in (("shape_dirs", self.shape_dirs), ("joint_regressor", self.joint_regressor)):
            if opt is not None and not np.isfinite(opt).all():
                raise InvalidInputError(f"{name} contain NaN or Inf", "finite numbers")
        if self.shape_space is not None:
            num = 0 if self.shape_dirs is None else int(self.shape_dirs.shape[2])
            if self.shape_space.num_components != num:
                raise InvalidInputError(
                    f"a shape space of {self.shape_space.num_components} components for {num} shape blendshapes",
                    "one shape-space entry per shape blendshape",
                )

    # ------------------------------------------------------------------ properties
    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.joints.shape[0])

    @property
    def height(self) -> float:
        """Extent along Y (up) of the rest mesh, metres."""
        return float(self.vertices[:, 1].max() - self.vertices[:, 1].min())

    def weight_sum_error(self) -> float:
        """Largest deviation of a vertex's weight sum from one."""
        return float(np.abs(self.weights.sum(1) - 1.0).max())

    def fingerprint(self) -> str:
        """A stable hash of the geometry, weights and skeleton (16 hex digits)."""
        if "fingerprint" not in self._cache:
            h = hashlib.sha256()
            for arr in (self.vertices, self.weights, self.joints):
                h.update(np.ascontiguousarray(arr, dtype=np.float32).tobytes())
            for arr in (self.faces, self.parents):
                h.update(np.ascontiguousarray(arr, dtype=np.int64).tobytes())
            self._cache["fingerprint"] = h.hexdigest()[:16]
        return self._cache["fingerprint"]

    def is_watertight(self) -> bool:
        """Whether the rest mesh is closed and edge-manifold."""
        return bool(self.to_trimesh().is_watertight)

    def to_trimesh(self, vertices: np.ndarray | None = None) -> Any:
        """The rest mesh (or the same faces on other ``vertices``) as a ``trimesh.Trimesh``."""
        import trimesh

        verts = self.vertices if vertices is None else vertices
        return trimesh.Trimesh(np.asarray(verts, dtype=np.float64), self.faces, process=False)

    # ------------------------------------------------------------------ shape
    @property
    def num_betas(self) -> int:
        """How many shape coefficients the body accepts (0: none)."""
        return 0 if self.shape_dirs is None else int(self.shape_dirs.shape[2])

    @property
    def beta_limit(self) -> float | None:
        """Each beta must lie in ``[-beta_limit, beta_limit]`` (``None``: no stated range)."""
        return None if self.shape_space is None else self.shape_space.beta_limit

    def check_betas(self, betas: object) -> Float[np.ndarray, " S"]:
        """Betas this body accepts, as float64: 1 to :attr:`num_betas` finite values within
        :attr:`beta_limit` (:func:`fite_core.body.shape_space.check_betas`)."""
        if self.shape_dirs is None:
            raise InvalidInputError(
                f"betas given, but body {self.name!r} has no shape blendshapes", "no betas (omit them for this body)"
            )
        return check_betas(betas, self.num_betas, self.beta_limit, self.name)

    def shaped_rest(self, betas: Float[np.ndarray, " S"] | Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Rest vertices (V x 3) and joints (J x 3) of the shape ``betas`` (float64, checked)."""
        b = self.check_betas(betas)
        offsets = shape_offsets_np(np.asarray(self.shape_dirs), b)
        verts = np.asarray(self.vertices, dtype=np.float64) + offsets
        return verts, shaped_joints_np(self.joints, self.joint_regressor, offsets)

    def shaped(self, betas: Float[np.ndarray, " S"] | Sequence[float]) -> BodyModel:
        """A new body in the shape ``betas``: rest vertices ``vertices + shape_dirs[..., :S] @ betas``.

        Its joints follow the shape (``joints + joint_regressor @ offsets``; kept as they are
        when the body has no regressor); its ``shape_dirs`` are dropped, so that
        :meth:`fingerprint` identifies the shape and the result is posed without betas. Pose
        blendshapes, weights, faces, skeleton and joint regressor are kept; the name is
        ``f"{name}-shaped"``. At zero pose, ``shaped(b).pose(0).vertices == pose(0, betas=b).vertices``.

        Raises:
            InvalidInputError: the body has no shape blendshapes, or ``betas`` is not a 1-D
                array of 1 to S finite numbers (S: the body's shape coefficients) within the
                shape space's range (when the body states one).
        """
        verts, joints = self.shaped_rest(betas)
        return BodyModel(
            vertices=verts.astype(self.vertices.dtype, copy=False),
            faces=self.faces,
            weights=self.weights,
            joints=np.asarray(joints).astype(self.joints.dtype, copy=False),
            parents=self.parents,
            joint_names=self.joint_names,
            shape_dirs=None,
            pose_dirs=self.pose_dirs,
            joint_regressor=self.joint_regressor,
            name=f"{self.name}-shaped",
        )

    # ------------------------------------------------------------------ torch
    def tensors(self, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> dict[str, Any]:
        """The model's arrays as torch tensors on ``device`` (cached per device and dtype)."""
        key = (str(device), dtype)
        if key not in self._cache:

            def t(a: np.ndarray | None) -> torch.Tensor | None:
                return None if a is None else torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

            self._cache[key] = {
                "vertices": t(self.vertices),
                "faces": torch.as_tensor(self.faces, dtype=torch.long, device=device),
                "weights": t(self.weights),
                "joints": t(self.joints),
                "shape_dirs": t(self.shape_dirs),
                "pose_dirs": t(self.pose_dirs),
                "joint_regressor": t(self.joint_regressor),
            }
        return self._cache[key]

    def pose(
        self,
        pose: Float[torch.Tensor, "B 72"] | np.ndarray,
        transl: Float[torch.Tensor, "B 3"] | np.ndarray | None = None,
        betas: Float[torch.Tensor, "B S"] | np.ndarray | None = None,
        use_pose_blendshapes: bool = True,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> LBSOutput:
        """Pose the body (batched). A single pose of shape (72,) is accepted as a batch of one.

        ``betas`` (B x s, s <= S) shape the rest body first (``shape_dirs``), and the joints follow
        (``joints + joint_regressor @ offsets``); ``betas = 0`` gives exactly the unshaped result.
        They are not range-checked here (differentiable, for fitting); :meth:`check_betas` checks
        them against the body's shape space.
        """
        tz = self.tensors(device, dtype)
        pose_t = torch.as_tensor(pose, dtype=dtype, device=device)
        if pose_t.ndim == 1:
            pose_t = pose_t[None]
        batch = pose_t.shape[0]
        transl_t = None
        if transl is not None:
            transl_t = torch.as_tensor(transl, dtype=dtype, device=device).reshape(batch, 3)
        offsets = None
        joints = tz["joints"]
        if betas is not None:
            if tz["shape_dirs"] is None:
                raise InvalidInputError(f"betas given to body {self.name!r} without shape blendshapes", "betas=None")
            betas_t = torch.as_tensor(betas, dtype=dtype, device=device).reshape(batch, -1)
            offsets = shape_offsets(tz["shape_dirs"], betas_t)
            joints = shaped_joints(joints, tz["joint_regressor"], offsets)
        return lbs(
            pose_t,
            tz["vertices"],
            joints,
            tz["weights"],
            self.parents.tolist(),
            transl=transl_t,
            pose_dirs=tz["pose_dirs"] if use_pose_blendshapes else None,
            shape_offsets=offsets,
        )

    # ------------------------------------------------------------------ files
    def to_npz_dict(self) -> dict[str, np.ndarray]:
        """Arrays under smplx-style keys (v_template, f, weights, J, kintree_table, ...)."""
        out: dict[str, np.ndarray] = {
            "v_template": self.vertices.astype(np.float32),
            "f": self.faces.astype(np.int32),
            "weights": self.weights.astype(np.float32),
            "J": self.joints.astype(np.float32),
            "kintree_table": np.stack([self.parents, np.arange(self.num_joints)]).astype(np.int64),
            "joint_names": np.array(self.joint_names),
            "name": np.array(self.name),
        }
        if self.shape_dirs is not None:
            out["shapedirs"] = self.shape_dirs.astype(np.float32)
        if self.pose_dirs is not None:
            out["posedirs"] = self.pose_dirs.astype(np.float32)
        if self.joint_regressor is not None:
            out["J_regressor"] = self.joint_regressor.astype(np.float32)
        if self.shape_space is not None:
            out.update(self.shape_space.to_npz_dict())
        return out

    def save(self, path: str | Path) -> Path:
        """Write the model as an npz (atomically) readable by :func:`fite_core.body.load_body`."""
        return save_npz_atomic(path, compressed=True, **self.to_npz_dict())
