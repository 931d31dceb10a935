"""The shape space of the built-in default body (step 9 of tools/build_default_body.py).

1. Sample Anny bodies: each phenotype parameter of :data:`PHENOTYPE_SAMPLING` independently from a
   Beta(2, 2) distribution stretched over its interval (centred at the default body's value; age
   is kept at the default's), :data:`NUM_SAMPLES` bodies, seeded.
2. Put each body through the default body's own steps: its T-pose (arms straightened from its own
   bones), SMPL joints, SMPL axes, pelvis placement, the kept component, left/right averaging.
   The default phenotype through the same steps gives back the stored default body (checked).
3. PCA of the vertex displacements from the default body (uncentred: the default body is the
   origin, betas = 0): the first :data:`NUM_COMPONENTS` right singular vectors, scaled by the RMS
   of their coefficients over the samples, so that each beta has unit RMS (SMPL's convention),
   each signed so that it raises the phenotype parameter it changes most (beta 0: height).
4. Joints: the joint displacements regressed on the betas (least squares, exact for the PCA), and a
   joint regressor (J x V, each joint a combination of its :data:`REGRESSOR_VERTICES` nearest rest
   vertices, minimum norm) with ``J_regressor · v_template = J`` and
   ``J_regressor · shapedirs = joint directions``; so ``J(β) = J_regressor · v(β)`` as in SMPL.
5. Phenotype per beta (least squares over the samples), and checks of each component's body at
   ``±BETA_LIMIT``: watertight, consistently wound, positive volume, no self-intersection, its
   regressed phenotype inside the sampled interval.

Measured on the committed asset (400 bodies, seed 20): the components explain 98.3, 1.1, 0.5,
0.1 % ... of the variance (99.99 % together; beta 0 is height: 1.36 m at -2, 2.10 m at +2); the
samples projected on them are 0.47 mm RMS off; the phenotypes regressed on the betas have R^2 1.00
(gender, height, proportions), 0.95 (muscle), 0.94 (weight); float16 shapedirs are at most
0.07 mm off at |beta| = 2; the asset grew from 0.34 to 1.07 MB. The pipeline's default body equals
the stored one to 6e-8 m (``--shape-only``) and 0 (full build, same fingerprint).

Plain numpy/scipy plus Anny (through tools/build_default_body.py). Dimension legend: N samples,
V vertices, J joints, S shape components, P phenotype parameters.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from fite_core.body.joints import mirror_joint_permutation
from fite_core.body.model import BodyModel
from fite_core.body.shape_space import ShapeSpace
from tools.body_mesh_ops import MIRROR_X, check_mesh

log = logging.getLogger("build_default_body")

NUM_SAMPLES = 400
NUM_COMPONENTS = 10
SAMPLING_SEED = 20
BETA_DISTRIBUTION = (2.0, 2.0)  # Beta(a, b) over each phenotype interval: mode at its centre
# Anny phenotype -> (low, high) of the sampled interval; each is centred at the default body's
# value (height 0.6, the others 0.5) and inside Anny's range [0, 1]. Age stays at the default.
PHENOTYPE_SAMPLING: dict[str, tuple[float, float]] = {
    "gender": (0.0, 1.0),
    "muscle": (0.0, 1.0),
    "weight": (0.0, 1.0),
    "height": (0.2, 1.0),
    "proportions": (0.0, 1.0),
}
BETA_LIMIT = 2.0  # each component's body at ±this is checked (and the API accepts |beta| <= this)
REGRESSOR_VERTICES = 256
DEFAULT_REPRODUCTION_TOLERANCE = 2e-5  # metres: the pipeline's default body vs. the stored one (float32)
REGRESSOR_TOLERANCE = 1e-5  # metres: J_regressor · v(β) vs. the regressed joints at β = ±BETA_LIMIT
FLOAT16_TOLERANCE = 1e-3  # metres: largest vertex error of float16 shapedirs at ±BETA_LIMIT, all at once


@dataclass(frozen=True)
class Topology:
    """How the kept body relates to Anny's mesh: kept vertex indices and the mirror of each kept vertex."""

    old_index: Int[np.ndarray, " V"]
    mirror: Int[np.ndarray, " V"]


@dataclass(frozen=True)
class ShapeBuild:
    shape_dirs: Float[np.ndarray, "V 3 S"]
    joint_regressor: Float[np.ndarray, "J V"]
    space: ShapeSpace
    sample_error_rms: float  # metres: RMS vertex error of the samples projected on the S components


def sample_phenotypes(num: int, seed: int) -> tuple[tuple[str, ...], Float[np.ndarray, "N P"]]:
    rng = np.random.default_rng(seed)
    labels = tuple(PHENOTYPE_SAMPLING)
    unit = rng.beta(*BETA_DISTRIBUTION, size=(num, len(labels)))
    low = np.array([PHENOTYPE_SAMPLING[k][0] for k in labels])
    high = np.array([PHENOTYPE_SAMPLING[k][1] for k in labels])
    return labels, low + unit * (high - low)


def symmetric_body(
    vertices: Float[np.ndarray, "V 3"], joints: Float[np.ndarray, "J 3"], mirror: Int[np.ndarray, " V"]
) -> tuple[np.ndarray, np.ndarray]:
    perm = mirror_joint_permutation()
    return 0.5 * (vertices + vertices[mirror] * MIRROR_X), 0.5 * (joints + joints[perm] * MIRROR_X)


def joint_regressor(
    rest_vertices: Float[np.ndarray, "V 3"],
    shape_dirs: Float[np.ndarray, "V 3 S"],
    joints: Float[np.ndarray, "J 3"],
    joint_dirs: Float[np.ndarray, "J 3 S"],
    num_vertices: int = REGRESSOR_VERTICES,
) -> Float[np.ndarray, "J V"]:
    """Per joint, minimum-norm weights over its nearest rest vertices with sum 1 that regress the
    rest joint and each component's joint direction exactly (one weight per vertex, all axes)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(rest_vertices)
    num_s = shape_dirs.shape[2]
    reg = np.zeros((len(joints), len(rest_vertices)))
    for j in range(len(joints)):
        _, idx = tree.query(joints[j], k=num_vertices)
        rows = [np.ones((1, num_vertices)), rest_vertices[idx].T]
        rows += [shape_dirs[idx, :, s].T for s in range(num_s)]
        a = np.concatenate(rows, 0)  # (1 + 3 + 3S) x n
        b = np.concatenate([[1.0], joints[j], *[joint_dirs[j, :, s] for s in range(num_s)]])
        w, *_ = np.linalg.lstsq(a, b, rcond=None)
        reg[j, idx] = w
    return reg


def build_shape_space(
    body: BodyModel,
    tpose_of: Callable[[dict[str, float]], tuple[np.ndarray, np.ndarray]],
    default_phenotype: dict[str, float],
    topology: Topology,
    num_samples: int = NUM_SAMPLES,
    num_components: int = NUM_COMPONENTS,
    seed: int = SAMPLING_SEED,
) -> ShapeBuild:
    """The shape space of ``body`` (the default body). ``tpose_of(phenotype)`` gives Anny's body of
    that phenotype in the T-pose and SMPL axes (all Anny vertices, 24 joints)."""

    def kept(phenotype: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        verts, joints = tpose_of({**default_phenotype, **phenotype})
        return symmetric_body(verts[topology.old_index], joints, topology.mirror)

    base_v, base_j = kept({})
    err = max(np.abs(base_v - body.vertices).max(), np.abs(base_j - body.joints).max())
    log.info("shape space: the pipeline's default body is %.2e m from the stored one", err)
    if err > DEFAULT_REPRODUCTION_TOLERANCE:
        raise ValueError(f"the shape pipeline does not reproduce the default body ({err:.2e} m)")

    labels, phenos = sample_phenotypes(num_samples, seed)
    dv = np.zeros((num_samples, body.num_vertices * 3))
    dj = np.zeros((num_samples, body.num_joints * 3))
    for n in range(num_samples):
        v, j = kept(dict(zip(labels, phenos[n].tolist(), strict=True)))
        dv[n], dj[n] = (v - base_v).reshape(-1), (j - base_j).reshape(-1)
        if (n + 1) % 50 == 0:
            log.info("shape space: %d of %d bodies", n + 1, num_samples)
    u, sing, vt = np.linalg.svd(dv, full_matrices=False)
    # signs: each component raises the phenotype it changes most (a positive beta 0 is taller)
    default = np.array([default_phenotype.get(k, 0.5) for k in labels])
    lead = (u.T @ (phenos - default))[:num_components]
    signs = np.sign(lead[np.arange(num_components), np.abs(lead).argmax(1)])
    u[:, :num_components] *= signs
    vt[:num_components] *= signs[:, None]
    scale = sing[:num_components] / np.sqrt(num_samples)  # RMS of each component's coefficient
    betas = u[:, :num_components] * np.sqrt(num_samples)  # unit RMS per column
    shape_dirs = (vt[:num_components] * scale[:, None]).T.reshape(body.num_vertices, 3, num_components)
    explained = sing[:num_components] ** 2 / (sing**2).sum()
    residual = dv - betas @ (vt[:num_components] * scale[:, None])
    rms = float(np.sqrt((residual.reshape(num_samples, -1, 3) ** 2).sum(-1).mean()))
    log.info(
        "shape space: %d components explain %.2f%% of the variance (%s); residual RMS %.2f mm",
        num_components,
        100 * explained.sum(),
        ", ".join(f"{100 * e:.1f}" for e in explained),
        1000 * rms,
    )
    joint_dirs = np.linalg.lstsq(betas, dj, rcond=None)[0].T.reshape(body.num_joints, 3, num_components)
    reg = joint_regressor(base_v, shape_dirs, np.asarray(body.joints), joint_dirs)
    per_beta = np.linalg.lstsq(betas, phenos - default, rcond=None)[0]  # S x P
    fitted = default + betas @ per_beta
    r2 = 1.0 - ((phenos - fitted) ** 2).sum(0) / ((phenos - phenos.mean(0)) ** 2).sum(0)
    log.info(
        "shape space: phenotype from betas, R^2 %s", ", ".join(f"{k} {r:.3f}" for k, r in zip(labels, r2, strict=True))
    )
    space = ShapeSpace(
        beta_limit=BETA_LIMIT,
        explained_variance=explained,
        phenotype_labels=labels,
        phenotype_default=default,
        phenotype_range=np.array([PHENOTYPE_SAMPLING[k] for k in labels]),
        phenotype_per_beta=per_beta,
        num_samples=num_samples,
    )
    check_shape_space(body, shape_dirs, reg, joint_dirs, space)
    return ShapeBuild(shape_dirs=shape_dirs, joint_regressor=reg, space=space, sample_error_rms=rms)


def check_shape_space(
    body: BodyModel,
    shape_dirs: Float[np.ndarray, "V 3 S"],
    reg: Float[np.ndarray, "J V"],
    joint_dirs: Float[np.ndarray, "J 3 S"],
    space: ShapeSpace,
) -> None:
    """Step 5 of the module doc; raises ValueError on the first failure."""
    rest = np.asarray(body.vertices, dtype=np.float64)
    err0 = np.abs(reg @ rest - body.joints).max()
    if err0 > REGRESSOR_TOLERANCE:
        raise ValueError(f"the joint regressor misses the rest joints by {err0:.2e} m")
    half16 = shape_dirs.astype(np.float16).astype(np.float64)
    err16 = np.abs((half16 - shape_dirs).sum(2)).max() * space.beta_limit
    if err16 > FLOAT16_TOLERANCE:
        raise ValueError(f"float16 shapedirs are {err16:.2e} m off")
    log.info("shape space: float16 shapedirs at most %.2e m off at |beta| = %g", err16, space.beta_limit)
    low, high = space.phenotype_range[:, 0], space.phenotype_range[:, 1]
    for k in range(space.num_components):
        for sign in (-1.0, 1.0):
            beta = sign * space.beta_limit
            verts = rest + beta * shape_dirs[..., k]
            errj = np.abs(reg @ verts - (body.joints + beta * joint_dirs[..., k])).max()
            if errj > REGRESSOR_TOLERANCE:
                raise ValueError(f"component {k} at {beta:+g}: joint regressor off by {errj:.2e} m")
            pheno = space.phenotype_default + beta * space.phenotype_per_beta[k]
            if (pheno < low).any() or (pheno > high).any():
                raise ValueError(
                    f"component {k} at {beta:+g}: phenotype {np.round(pheno, 3).tolist()} outside the range"
                )
            try:
                check_mesh(verts, body.faces)
            except ValueError as err:
                raise ValueError(f"component {k} at {beta:+g}: {err}") from None
            log.info(
                "component %d at %+g: height %.3f m, phenotype %s",
                k,
                beta,
                verts[:, 1].max() - verts[:, 1].min(),
                ", ".join(f"{lab} {p:.2f}" for lab, p in zip(space.phenotype_labels, pheno, strict=True)),
            )
