import numpy as np
import pytest

from fite_core.errors import CancelledError
from fite_core.eval.distance import (
    MeshDistance,
    nearest_neighbours,
    nearest_neighbours_reference,
    point_mesh_distance,
    point_mesh_distance_reference,
)
from fite_core.progress import Progress
from tests.fite_core.eval.eval_fixtures import sphere

TRIANGLE_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
TRIANGLE_F = np.array([[0, 1, 2]])


@pytest.mark.parametrize(
    ("point", "expected_sq", "expected_closest"),
    [
        ((0.2, 0.2, 0.5), 0.25, (0.2, 0.2, 0.0)),  # above the interior: distance to the plane
        ((0.5, -1.0, 0.0), 1.0, (0.5, 0.0, 0.0)),  # beside edge (0,0)-(1,0)
        ((-1.0, -1.0, 1.0), 3.0, (0.0, 0.0, 0.0)),  # beyond vertex 0
        ((1.0, 1.0, 0.0), 0.5, (0.5, 0.5, 0.0)),  # beside the hypotenuse
        ((2.0, 0.0, 1.0), 2.0, (1.0, 0.0, 0.0)),  # beyond vertex 1
    ],
)
def test_reference_and_fast_on_one_triangle(point, expected_sq, expected_closest) -> None:
    p = np.array([point])
    for result in (
        point_mesh_distance_reference(p, TRIANGLE_V, TRIANGLE_F),
        point_mesh_distance(p, TRIANGLE_V, TRIANGLE_F),
    ):
        assert result.sq_distances[0] == pytest.approx(expected_sq, abs=1e-12)
        np.testing.assert_allclose(result.points[0], expected_closest, atol=1e-12)
        assert result.index[0] == 0


def test_fast_matches_reference_on_a_bumpy_mesh() -> None:
    mesh = sphere(subdivisions=2)
    rng = np.random.default_rng(0)
    v = mesh.vertices * (1.0 + 0.1 * rng.random((len(mesh.vertices), 1)))  # not convex any more
    near = v[mesh.faces[rng.integers(0, len(mesh.faces), 150)]].mean(1) + 0.02 * rng.normal(size=(150, 3))
    far = rng.normal(size=(50, 3))
    points = np.concatenate([near, far])
    fast = MeshDistance(v, mesh.faces).query(points, chunk_size=17)
    ref = point_mesh_distance_reference(points, v, mesh.faces)
    np.testing.assert_allclose(fast.sq_distances, ref.sq_distances, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(fast.points, ref.points, atol=1e-9)
    np.testing.assert_allclose(((fast.points - points) ** 2).sum(1), fast.sq_distances, rtol=1e-9, atol=1e-14)


def test_chunks_are_checked_for_cancellation() -> None:
    mesh = sphere(subdivisions=1)
    with pytest.raises(CancelledError):
        MeshDistance(mesh.vertices, mesh.faces).query(
            np.zeros((10, 3)), progress=Progress(cancel_requested=lambda: True)
        )


def test_nearest_neighbours_match_brute_force() -> None:
    rng = np.random.default_rng(1)
    query, ref = rng.random((500, 3)), rng.random((300, 3))
    fast, slow = nearest_neighbours(query, ref), nearest_neighbours_reference(query, ref)
    np.testing.assert_array_equal(fast.index, slow.index)
    np.testing.assert_allclose(fast.sq_distances, slow.sq_distances, rtol=1e-12)
    np.testing.assert_array_equal(fast.points, ref[fast.index])
