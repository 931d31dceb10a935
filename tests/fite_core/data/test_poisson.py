import logging

import numpy as np
import pytest

from fite_core.data.poisson import MIN_POINTS, PoissonConfig, edges_closed, poisson_reconstruct
from fite_core.errors import InvalidInputError
from fite_core.eval.metrics import bbox_diagonal
from tests.fite_core.eval.eval_fixtures import RADIUS, cloud, sphere

SMALL = PoissonConfig(depth=6)


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("nc,nc->n", a, np.cross(b, c)).sum() / 6.0)


@pytest.fixture(scope="module")
def sphere_cloud():
    return cloud(sphere(), 10_000)


def test_sphere_points_give_a_closed_mesh_near_the_sphere(sphere_cloud) -> None:
    mesh = poisson_reconstruct(sphere_cloud.points, sphere_cloud.normals, SMALL)
    assert mesh.is_closed and edges_closed(mesh.faces)
    assert mesh.num_input_points == 10_000
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radii - RADIUS).max() < 0.01 * RADIUS
    assert _volume(mesh.vertices, mesh.faces) == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.02)
    assert bbox_diagonal(mesh.vertices) == pytest.approx(2 * RADIUS * np.sqrt(3), rel=0.01)


def test_faces_follow_the_normals(sphere_cloud) -> None:
    inward = poisson_reconstruct(sphere_cloud.points, -sphere_cloud.normals, SMALL)
    assert _volume(inward.vertices, inward.faces) < 0


def test_normals_need_not_be_unit(sphere_cloud) -> None:
    a = poisson_reconstruct(sphere_cloud.points, sphere_cloud.normals, SMALL)
    b = poisson_reconstruct(sphere_cloud.points, 3.0 * sphere_cloud.normals, SMALL)
    np.testing.assert_allclose(a.vertices, b.vertices)


def test_an_open_patch_is_reported_not_refused(caplog) -> None:
    rng = np.random.default_rng(0)
    points = np.c_[rng.random((3000, 2)), np.zeros(3000)]
    normals = np.tile([0.0, 0.0, 1.0], (3000, 1))
    with caplog.at_level(logging.WARNING, logger="fite_core.data.poisson"):
        mesh = poisson_reconstruct(points, normals, SMALL, source="patch")
    assert not mesh.is_closed
    assert "not closed" in caplog.text and "patch" in caplog.text


def test_edges_closed() -> None:
    tetra = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert edges_closed(tetra)
    assert not edges_closed(tetra[:3])
    assert not edges_closed(np.zeros((0, 3), dtype=np.int64))


@pytest.mark.parametrize(
    ("points", "normals", "match"),
    [
        (np.ones((MIN_POINTS - 1, 3)), np.ones((MIN_POINTS - 1, 3)), "too few"),
        (np.zeros((0, 3)), np.zeros((0, 3)), "empty"),
        (np.full((100, 3), np.inf), np.ones((100, 3)), "NaN/Inf"),
        (np.ones((100, 3)), np.zeros((100, 3)), "zero length"),
    ],
)
def test_bad_clouds_raise(points, normals, match) -> None:
    with pytest.raises(InvalidInputError, match=match):
        poisson_reconstruct(points, normals, SMALL)


def test_bad_config_raises() -> None:
    with pytest.raises(InvalidInputError, match="depth"):
        PoissonConfig(depth=0)
    with pytest.raises(InvalidInputError, match="full_depth"):
        PoissonConfig(depth=6, full_depth=7)
    with pytest.raises(InvalidInputError, match="scale"):
        PoissonConfig(scale=0.9)
