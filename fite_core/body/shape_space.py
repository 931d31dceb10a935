"""The meaning of a body's shape blendshapes, and the shape maths (SMPL's convention).

A shaped rest body is ``v(β) = v_template + shapedirs · β`` and its joints follow the shape,
``J(β) = J + J_regressor · (shapedirs · β)`` (equal to SMPL's ``J_regressor · v(β)`` when
``J = J_regressor · v_template``; written as an offset so that ``β = 0`` gives back ``J`` exactly).

The built-in default body carries a :class:`ShapeSpace` (tools/build_default_body.py): its
``shapedirs`` are the principal components of Anny bodies sampled over Anny's phenotype
parameters, about the default body, scaled so that each β has unit RMS over the samples, and
ordered by variance. Each component's body at ``±beta_limit`` was checked at build time: watertight,
no self-intersection, its regressed phenotype inside the sampled ranges.

Dimension legend: V vertices, F faces, J joints, S shape coefficients, P phenotype parameters,
B batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from fite_core.errors import InvalidInputError, ShapeError

# Betas at most this far beyond the stated limit still count as inside it (float rounding of
# values sent as decimal text).
BETA_LIMIT_SLACK = 1e-9
# npz keys of a shape space (beside SMPL's ``shapedirs`` and ``J_regressor``).
SHAPE_SPACE_KEYS = (
    "shape_beta_limit",
    "shape_explained_variance",
    "shape_phenotype_labels",
    "shape_phenotype_default",
    "shape_phenotype_range",
    "shape_phenotype_per_beta",
    "shape_num_samples",
)


@dataclass(frozen=True)
class ShapeSpace:
    """What the S shape components of a body mean.

    Attributes:
        beta_limit: each beta is accepted in ``[-beta_limit, beta_limit]`` (the range checked when
            the space was built).
        explained_variance: fraction of the sampled bodies' vertex variance (about the default
            body) each component explains, decreasing.
        phenotype_labels: the Anny phenotype parameters that were sampled.
        phenotype_default: their values at the default body (betas = 0).
        phenotype_range: the interval each was sampled in (low, high).
        phenotype_per_beta: change of each phenotype per unit of each beta (least squares over the
            samples); ``phenotype_default + beta_limit * phenotype_per_beta[k]`` is inside the range.
        num_samples: how many bodies the components were computed from.
    """

    beta_limit: float
    explained_variance: Float[np.ndarray, " S"]
    phenotype_labels: tuple[str, ...]
    phenotype_default: Float[np.ndarray, " P"]
    phenotype_range: Float[np.ndarray, "P 2"]
    phenotype_per_beta: Float[np.ndarray, "S P"]
    num_samples: int

    def __post_init__(self) -> None:
        s, p = self.num_components, len(self.phenotype_labels)
        if not (np.isfinite(self.beta_limit) and self.beta_limit > 0):
            raise InvalidInputError(f"shape beta limit {self.beta_limit}", "a positive finite number")
        checks = (
            ("shape_explained_variance", self.explained_variance, (s,)),
            ("shape_phenotype_default", self.phenotype_default, (p,)),
            ("shape_phenotype_range", self.phenotype_range, (p, 2)),
            ("shape_phenotype_per_beta", self.phenotype_per_beta, (s, p)),
        )
        for name, arr, shape in checks:
            if arr.shape != shape:
                raise ShapeError(f"{name} has shape {arr.shape}", accepted=" x ".join(map(str, shape)))
            if not np.isfinite(arr).all():
                raise InvalidInputError(f"{name} contains NaN or Inf", "finite numbers")

    @property
    def num_components(self) -> int:
        return int(self.explained_variance.shape[0])

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        return {
            "shape_beta_limit": np.array(self.beta_limit, dtype=np.float64),
            "shape_explained_variance": self.explained_variance.astype(np.float64),
            "shape_phenotype_labels": np.array(self.phenotype_labels),
            "shape_phenotype_default": self.phenotype_default.astype(np.float64),
            "shape_phenotype_range": self.phenotype_range.astype(np.float64),
            "shape_phenotype_per_beta": self.phenotype_per_beta.astype(np.float64),
            "shape_num_samples": np.array(self.num_samples, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ShapeSpace | None:
        """The shape space stored under :data:`SHAPE_SPACE_KEYS`; ``None`` when none is stored."""
        present = [k for k in SHAPE_SPACE_KEYS if k in arrays]
        if not present:
            return None
        missing = [k for k in SHAPE_SPACE_KEYS if k not in arrays]
        if missing:
            raise InvalidInputError(
                f"body model lacks the shape-space keys {missing}", f"all of {list(SHAPE_SPACE_KEYS)}"
            )
        for key in SHAPE_SPACE_KEYS:
            if arrays[key].dtype.kind not in "iufU":
                raise InvalidInputError(f"{key} has dtype {arrays[key].dtype}", "numbers (labels: text)")

        def floats(key: str) -> np.ndarray:
            return np.asarray(arrays[key], dtype=np.float64)

        def scalar(key: str) -> np.ndarray:  # 0-d, or 1-d of one (writers that make arrays at least 1-d)
            value = np.asarray(arrays[key])
            if value.size != 1:
                raise ShapeError(f"{key} has shape {value.shape}", accepted="one number")
            return value.reshape(())

        return cls(
            beta_limit=float(scalar("shape_beta_limit")),
            explained_variance=floats("shape_explained_variance"),
            phenotype_labels=tuple(str(x) for x in np.asarray(arrays["shape_phenotype_labels"]).reshape(-1)),
            phenotype_default=floats("shape_phenotype_default"),
            phenotype_range=floats("shape_phenotype_range"),
            phenotype_per_beta=floats("shape_phenotype_per_beta"),
            num_samples=int(scalar("shape_num_samples")),
        )


def check_betas(
    betas: object, num_components: int, limit: float | None = None, body_name: str = "body"
) -> Float[np.ndarray, " S"]:
    """Betas as a float64 array of 1 to ``num_components`` finite values, each ``|b| <= limit``.

    Raises:
        InvalidInputError: not numbers, not 1-D, too many, not finite, or outside the limit.
    """
    limit_text = "" if limit is None else f", each in [-{limit:g}, {limit:g}]"
    accepted = f"a 1-D array of 1 to {num_components} finite shape coefficients{limit_text} (body {body_name!r})"
    try:
        b = np.asarray(betas, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"betas are not numbers ({type(betas).__name__})", accepted) from None
    if b.ndim != 1:
        raise ShapeError(f"betas have shape {b.shape}", accepted)
    if not 1 <= b.shape[0] <= num_components:
        raise InvalidInputError(f"{b.shape[0]} betas", accepted)
    if not np.isfinite(b).all():
        raise InvalidInputError("betas contain NaN or Inf", accepted)
    if limit is not None:
        outside = np.flatnonzero(np.abs(b) > limit + BETA_LIMIT_SLACK)
        if outside.size:
            k = int(outside[0])
            raise InvalidInputError(f"beta {k} is {b[k]:g}, outside the shape space's range", accepted)
    return b


# ----------------------------------------------------------------------------- maths (numpy)
def shape_offsets_np(
    shape_dirs: Float[np.ndarray, "V 3 S"], betas: Float[np.ndarray, " s"]
) -> Float[np.ndarray, "V 3"]:
    """Vertex offsets ``shapedirs[..., :s] · β`` of the first ``s <= S`` components (float64)."""
    if betas.ndim != 1 or betas.shape[0] > shape_dirs.shape[2]:
        raise ShapeError(f"betas have shape {betas.shape}", accepted=f"at most {shape_dirs.shape[2]} values")
    dirs = np.asarray(shape_dirs[..., : betas.shape[0]], dtype=np.float64)
    return np.einsum("vcs,s->vc", dirs, np.asarray(betas, dtype=np.float64))


def shaped_joints_np(
    joints: Float[np.ndarray, "J 3"],
    joint_regressor: Float[np.ndarray, "J V"] | None,
    offsets: Float[np.ndarray, "V 3"],
) -> Float[np.ndarray, "J 3"]:
    """Joints following the shape: ``J + J_regressor · offsets`` (``J`` itself without a regressor)."""
    if joint_regressor is None:
        return np.asarray(joints, dtype=np.float64)
    return np.asarray(joints, dtype=np.float64) + np.asarray(joint_regressor, dtype=np.float64) @ offsets


# ----------------------------------------------------------------------------- maths (torch)
def shape_offsets(shape_dirs: Float[Tensor, "V 3 S"], betas: Float[Tensor, "B s"]) -> Float[Tensor, "B V 3"]:
    """Batched vertex offsets ``shapedirs[..., :s] · β`` (``s <= S``)."""
    if betas.ndim != 2 or betas.shape[1] > shape_dirs.shape[2]:
        raise ShapeError(f"betas have shape {tuple(betas.shape)}", accepted=f"B x s with s <= {shape_dirs.shape[2]}")
    return torch.einsum("vcs,bs->bvc", shape_dirs[..., : betas.shape[1]], betas)


def shaped_joints(
    joints: Float[Tensor, "J 3"], joint_regressor: Float[Tensor, "J V"] | None, offsets: Float[Tensor, "B V 3"]
) -> Float[Tensor, "B J 3"]:
    """Batched joints following the shape: ``J + J_regressor · offsets``."""
    batch = offsets.shape[0]
    if joint_regressor is None:
        return joints.unsqueeze(0).expand(batch, -1, -1)
    return joints.unsqueeze(0) + torch.einsum("jv,bvc->bjc", joint_regressor, offsets)


# ----------------------------------------------------------------------------- measures
@dataclass(frozen=True)
class BodyMeasures:
    """Simple measures of a rest body (metres, m³)."""

    height: float
    waist_girth: float
    volume: float


def waist_girth(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], waist_y: float) -> float:
    """Perimeter of the convex hull of the body's section by the horizontal plane ``y = waist_y``
    (a tape measure around the waist; in the T-pose only the trunk crosses that plane)."""
    import trimesh
    from scipy.spatial import ConvexHull

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
    segments = trimesh.intersections.mesh_plane(mesh, plane_normal=[0.0, 1.0, 0.0], plane_origin=[0.0, waist_y, 0.0])
    if len(segments) < 3:
        raise InvalidInputError(f"the plane y = {waist_y:.3f} misses the body", "a height inside the body")
    points = segments.reshape(-1, 3)[:, [0, 2]]
    return float(ConvexHull(points).area)  # in 2-D, the hull's "area" is its perimeter


def body_measures(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], waist_y: float) -> BodyMeasures:
    """Height (Y extent), waist girth (:func:`waist_girth`) and volume of a closed rest mesh."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
    return BodyMeasures(
        height=float(vertices[:, 1].max() - vertices[:, 1].min()),
        waist_girth=waist_girth(vertices, faces, waist_y),
        volume=float(mesh.volume),
    )


@dataclass(frozen=True)
class ComponentSummary:
    """What one shape component does at ``-limit`` and ``+limit`` (the other betas zero)."""

    index: int
    explained_variance: float
    limit: float
    height: tuple[float, float]
    waist_girth: tuple[float, float]
    volume: tuple[float, float]
    phenotype: dict[str, tuple[float, float]]
    watertight: tuple[bool, bool]


def summarize_components(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    joints: Float[np.ndarray, "J 3"],
    joint_regressor: Float[np.ndarray, "J V"] | None,
    shape_dirs: Float[np.ndarray, "V 3 S"],
    space: ShapeSpace,
    waist_joint: int,
) -> list[ComponentSummary]:
    """Per component: measures of its bodies at ``±beta_limit``, the waist at joint ``waist_joint``."""
    import trimesh

    out = []
    for k in range(space.num_components):
        measures, tight, pheno = [], [], {}
        for sign in (-1.0, 1.0):
            betas = np.zeros(k + 1)
            betas[k] = sign * space.beta_limit
            offsets = shape_offsets_np(shape_dirs, betas)
            verts = np.asarray(vertices, dtype=np.float64) + offsets
            waist_y = float(shaped_joints_np(joints, joint_regressor, offsets)[waist_joint, 1])
            measures.append(body_measures(verts, faces, waist_y))
            tight.append(bool(trimesh.Trimesh(verts, faces, process=False).is_watertight))
        for p, label in enumerate(space.phenotype_labels):
            step = space.beta_limit * space.phenotype_per_beta[k, p]
            pheno[label] = (float(space.phenotype_default[p] - step), float(space.phenotype_default[p] + step))
        out.append(
            ComponentSummary(
                index=k,
                explained_variance=float(space.explained_variance[k]),
                limit=space.beta_limit,
                height=(measures[0].height, measures[1].height),
                waist_girth=(measures[0].waist_girth, measures[1].waist_girth),
                volume=(measures[0].volume, measures[1].volume),
                phenotype=pheno,
                watertight=(tight[0], tight[1]),
            )
        )
    return out


def random_betas(num: int, limit: float | None, rng: np.random.Generator) -> Float[np.ndarray, " S"]:
    """``num`` betas drawn from the unit normal (the betas' distribution over the sampled bodies),
    clipped to ``[-limit, limit]`` when a limit is given."""
    if num < 1:
        raise InvalidInputError(f"{num} shape components", "a body with shape blendshapes")
    b = rng.standard_normal(num)
    return b if limit is None else np.clip(b, -limit, limit)
