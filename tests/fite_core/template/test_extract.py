import numpy as np
import pytest
import torch

from fite_core.errors import InvalidInputError
from fite_core.template.artefact import Template, load_template
from fite_core.template.extract import Cube, evaluate_grid, even_surface_points, mesh_level_set, template_pose_index


def _two_spheres(points: torch.Tensor) -> torch.Tensor:
    """Logit > 0 inside a big sphere at the origin and a small one far away."""
    big = 0.5 - points.norm(dim=-1)
    small = 0.05 - (points - torch.tensor([0.7, 0.0, 0.0])).norm(dim=-1)
    return 10 * torch.maximum(big, small)


def test_level_set_is_closed_largest_component_with_outward_normals():
    cube = Cube(centre=np.zeros(3), side=2.0)
    grid = evaluate_grid(_two_spheres, cube, 64, chunk=5000)
    surface = mesh_level_set(grid, cube)
    mesh = surface.mesh
    assert surface.dropped_components == 1
    assert mesh.is_watertight and mesh.volume > 0
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), 0.5, atol=0.01)
    assert abs(mesh.volume - 4 / 3 * np.pi * 0.5**3) / (4 / 3 * np.pi * 0.5**3) < 0.02


def test_level_set_touching_the_cube_is_still_closed():
    cube = Cube(centre=np.zeros(3), side=0.8)  # the sphere of radius 0.5 is cut by the cube
    grid = evaluate_grid(_two_spheres, cube, 32, chunk=5000)
    assert mesh_level_set(grid, cube).mesh.is_watertight


def test_empty_level_set_is_explained():
    cube = Cube(centre=np.zeros(3), side=2.0)
    with pytest.raises(InvalidInputError, match="no 0.0 level set"):
        mesh_level_set(np.full((16, 16, 16), -1.0), cube)


def test_even_points_are_on_the_surface_and_spread():
    cube = Cube(centre=np.zeros(3), side=2.0)
    mesh = mesh_level_set(evaluate_grid(_two_spheres, cube, 48, chunk=50000), cube).mesh
    pts, normals = even_surface_points(mesh, 2000, seed=0)
    assert pts.shape == (2000, 3)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 0.5, atol=0.02)
    assert (np.einsum("nc,nc->n", normals, pts / np.linalg.norm(pts, axis=1, keepdims=True)) > 0.9).all()
    # evenness: the nearest-neighbour distance varies much less than for plain random samples
    from scipy.spatial import cKDTree

    nn = cKDTree(pts).query(pts, k=2)[0][:, 1]
    rand = mesh.sample(2000, seed=0) if "seed" in mesh.sample.__code__.co_varnames else mesh.sample(2000)
    nn_rand = cKDTree(rand).query(rand, k=2)[0][:, 1]
    assert nn.std() / nn.mean() < 0.8 * nn_rand.std() / nn_rand.mean()
    again, _ = even_surface_points(mesh, 2000, seed=0)
    np.testing.assert_array_equal(pts, again)


def test_template_pose_is_the_smallest_non_root_l1_norm():
    poses = np.ones((4, 72))
    poses[2, 3:] = 0.1
    poses[1, :3] = 0.0  # the root does not count
    assert template_pose_index(poses) == 2
    with pytest.raises(InvalidInputError, match="T x 72"):
        template_pose_index(np.zeros((3, 69)))


def test_template_artefact_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    t = Template(
        vertices=rng.random((10, 3)),
        faces=np.array([[0, 1, 2], [2, 3, 4]]),
        vertex_weights=rng.random((10, 24)),
        points=rng.random((5, 3)),
        normals=rng.random((5, 3)),
        point_weights=rng.random((5, 24)),
        body_vertices=rng.random((7, 3)),
        template_pose=np.zeros(72),
        meta={"outfit": "dress", "body_fingerprint": "abc"},
    )
    again = load_template(t.save(tmp_path / "t.npz"))
    assert again.outfit == "dress" and again.meta["format"] == "fite-template/1"
    np.testing.assert_allclose(again.point_weights, t.point_weights, rtol=1e-6)
    with pytest.raises(InvalidInputError, match="made for body abc"):
        again.check_body("xyz")
    np.savez(tmp_path / "bad.npz", verts_mesh=np.zeros((3, 3)))
    with pytest.raises(InvalidInputError, match="template lacks keys"):
        load_template(tmp_path / "bad.npz")
