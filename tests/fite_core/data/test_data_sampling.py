"""Area-weighted seeded surface sampling with unit normals; the fast path against the reference."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite_core.data.sampling import resample_points, sample_surface, sample_surface_reference
from fite_core.errors import InvalidInputError
from tests.fite_core.data.data_fixtures import person_box, person_mesh


@pytest.mark.parametrize("normals", ["face", "interpolated"])
def test_fast_path_matches_reference(normals):
    mesh = person_mesh(subdivisions=1)
    fast = sample_surface(mesh.vertices, mesh.faces, 300, seed=3, normals=normals)
    ref = sample_surface_reference(mesh.vertices, mesh.faces, 300, seed=3, normals=normals)
    np.testing.assert_array_equal(fast.face_index, ref.face_index)
    np.testing.assert_allclose(fast.points, ref.points, atol=1e-12)
    np.testing.assert_allclose(fast.normals, ref.normals, atol=1e-12)


def test_count_seed_and_unit_normals():
    mesh = person_mesh()
    a = sample_surface(mesh.vertices, mesh.faces, 1000, seed=7)
    b = sample_surface(mesh.vertices, mesh.faces, 1000, seed=7)
    c = sample_surface(mesh.vertices, mesh.faces, 1000, seed=8)
    assert a.points.shape == a.normals.shape == (1000, 3)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.allclose(a.points, c.points)
    np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1.0, atol=1e-12)


def test_samples_lie_on_faces_with_their_normals():
    mesh = person_mesh()
    s = sample_surface(mesh.vertices, mesh.faces, 500, seed=0)
    tri = mesh.vertices[mesh.faces[s.face_index]]
    # on the plane of their face, normal = that face's normal
    np.testing.assert_allclose(
        np.einsum("nc,nc->n", s.points - tri[:, 0], mesh.face_normals[s.face_index]), 0.0, atol=1e-12
    )
    np.testing.assert_allclose(s.normals, mesh.face_normals[s.face_index], atol=1e-9)
    # inside the triangle: barycentric coordinates all >= 0
    bary = trimesh.triangles.points_to_barycentric(tri, s.points)
    assert (bary > -1e-9).all()


def test_interpolated_normals_on_sphere_are_radial():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    s = sample_surface(sphere.vertices, sphere.faces, 2000, seed=1, normals="interpolated")
    radial = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    assert np.einsum("nc,nc->n", s.normals, radial).min() > 0.999


def test_area_weighting():
    # Two triangles of areas 1 and 3 (a 3:1 ratio of samples expected)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]], dtype=float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    s = sample_surface(v, f, 20000, seed=0)
    frac = (s.face_index == 1).mean()
    assert frac == pytest.approx(0.75, abs=0.01)


def test_uniform_density_on_box():
    box = person_box()
    s = sample_surface(box.vertices, box.faces, 40000, seed=2)
    # fraction of samples on the two large faces (|z| = 0.15) = their share of the area
    areas = box.area_faces
    on_z = np.abs(np.abs(s.points[:, 2]) - 0.15) < 1e-9
    expected = areas[np.abs(np.abs(box.triangles_center[:, 2]) - 0.15) < 1e-9].sum() / areas.sum()
    assert on_z.mean() == pytest.approx(expected, abs=0.01)


def test_zero_area_faces_are_never_sampled():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], dtype=float)
    f = np.array([[0, 1, 3], [0, 1, 2], [1, 3, 0]])  # faces 0 and 2 are collinear
    s = sample_surface(v, f, 500, seed=0)
    assert set(s.face_index.tolist()) == {1}


def test_bad_requests():
    mesh = person_mesh(subdivisions=0)
    with pytest.raises(InvalidInputError, match="num_points = 0; accepted: 1 to"):
        sample_surface(mesh.vertices, mesh.faces, 0)
    with pytest.raises(InvalidInputError, match=r"normals = 'vertex'; accepted: one of \('face', 'interpolated'\)"):
        sample_surface(mesh.vertices, mesh.faces, 10, normals="vertex")
    with pytest.raises(InvalidInputError, match="degenerate"):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)


def test_resample_points_fixed_count():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3))
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    fewer = resample_points(p, n, 40, seed=1)
    assert fewer.points.shape == (40, 3) and len(np.unique(fewer.points, axis=0)) == 40
    more = resample_points(p, n, 250, seed=1)
    assert more.points.shape == (250, 3) and len(np.unique(more.points, axis=0)) == 100
    np.testing.assert_array_equal(resample_points(p, n, 40, seed=1).points, fewer.points)
