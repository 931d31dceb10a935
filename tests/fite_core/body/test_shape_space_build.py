"""The shape-space build helpers (tools/body_shape_space.py) on small synthetic data; anny is not needed."""

from __future__ import annotations

import numpy as np

from fite_core.body.joints import mirror_joint_permutation
from tools.body_shape_space import (
    BETA_DISTRIBUTION,
    PHENOTYPE_SAMPLING,
    joint_regressor,
    sample_phenotypes,
    symmetric_body,
)
from tools.build_default_body import ANNY_PHENOTYPE, remap_faces


def test_phenotypes_are_sampled_inside_their_ranges_around_the_default() -> None:
    labels, phenos = sample_phenotypes(2000, seed=1)
    assert labels == tuple(PHENOTYPE_SAMPLING) and "age" not in labels
    low = np.array([PHENOTYPE_SAMPLING[k][0] for k in labels])
    high = np.array([PHENOTYPE_SAMPLING[k][1] for k in labels])
    assert np.all(phenos >= low) and np.all(phenos <= high) and np.all(low >= 0) and np.all(high <= 1)
    default = np.array([ANNY_PHENOTYPE.get(k, 0.5) for k in labels])
    np.testing.assert_allclose(0.5 * (low + high), default)  # each interval is centred at the default body
    np.testing.assert_allclose(phenos.mean(0), default, atol=0.02)
    a, b = BETA_DISTRIBUTION
    beta_std = np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))
    np.testing.assert_allclose(phenos.std(0), beta_std * (high - low), rtol=0.1)
    np.testing.assert_array_equal(sample_phenotypes(10, seed=1)[1], sample_phenotypes(10, seed=1)[1])


def test_the_joint_regressor_reproduces_rest_joints_and_joint_directions() -> None:
    rng = np.random.default_rng(0)
    verts = rng.normal(0.0, 0.3, (600, 3))
    dirs = rng.normal(0.0, 0.01, (600, 3, 4))
    joints = rng.normal(0.0, 0.2, (24, 3))
    joint_dirs = rng.normal(0.0, 0.01, (24, 3, 4))
    reg = joint_regressor(verts, dirs, joints, joint_dirs, num_vertices=64)
    assert reg.shape == (24, 600) and (np.count_nonzero(reg, axis=1) <= 64).all()
    np.testing.assert_allclose(reg.sum(1), 1.0, atol=1e-10)
    np.testing.assert_allclose(reg @ verts, joints, atol=1e-10)
    betas = np.array([1.0, -2.0, 0.5, 2.0])
    shaped = verts + dirs @ betas
    np.testing.assert_allclose(reg @ shaped, joints + joint_dirs @ betas, atol=1e-10)


def test_symmetric_body_averages_with_the_mirror_image() -> None:
    rng = np.random.default_rng(2)
    half = rng.normal(0.0, 0.3, (50, 3))
    half[:, 0] = np.abs(half[:, 0]) + 0.01
    mirrored = half * np.array([-1.0, 1.0, 1.0])
    verts = np.concatenate([half, mirrored]) + rng.normal(0.0, 1e-3, (100, 3))
    mirror = np.concatenate([np.arange(50, 100), np.arange(50)])
    joints = rng.normal(0.0, 0.2, (24, 3))
    v, j = symmetric_body(verts, joints, mirror)
    np.testing.assert_allclose(v[mirror] * np.array([-1.0, 1.0, 1.0]), v, atol=1e-12)
    perm = mirror_joint_permutation()
    np.testing.assert_allclose(j[perm] * np.array([-1.0, 1.0, 1.0]), j, atol=1e-12)


def test_remap_faces_keeps_the_faces_among_the_kept_vertices() -> None:
    faces = np.array([[0, 1, 2], [2, 3, 0], [4, 5, 6]])
    kept = remap_faces(faces, np.array([0, 1, 2, 3]))
    np.testing.assert_array_equal(kept, [[0, 1, 2], [2, 3, 0]])
    np.testing.assert_array_equal(remap_faces(faces, np.array([4, 5, 6])), [[0, 1, 2]])
