import numpy as np
import pytest
import torch
import trimesh

from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.config import SamplingConfig
from fite_core.template.sampling import (
    inside_mask,
    sample_training_set,
    winding_numbers,
    winding_numbers_reference,
)

RADIUS = 0.4


def _sphere_scan(transl=(0.0, 0.0, 0.0), seed=0) -> Scan:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    shift = np.asarray(transl, dtype=np.float64)
    rng = np.random.default_rng(seed)
    dirs = rng.standard_normal((3000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return Scan(
        pose=np.zeros(72),
        transl=shift,
        vertices=np.asarray(mesh.vertices) + shift,
        faces=np.asarray(mesh.faces),
        points=RADIUS * dirs + shift,
        normals=dirs,
    )


def test_points_inside_a_sphere_are_labelled_inside():
    scan = _sphere_scan()
    rng = np.random.default_rng(1)
    q = rng.uniform(-0.8, 0.8, (4000, 3))
    r = np.linalg.norm(q, axis=1)
    clear = np.abs(r - RADIUS) > 0.01  # away from the polygonal surface
    inside = inside_mask(scan.vertices, scan.faces, q)
    np.testing.assert_array_equal(inside[clear], (r < RADIUS)[clear])
    # the fast winding number agrees with the exact one
    np.testing.assert_allclose(
        winding_numbers(scan.vertices, scan.faces, q[:500]),
        winding_numbers_reference(scan.vertices, scan.faces, q[:500]),
        atol=0.02,
    )


def test_training_set_counts_labels_translation_and_seed():
    cfg = SamplingConfig(surface_points=500, uniform_points=100)
    scans = [_sphere_scan((1.0, 2.0, 3.0)), _sphere_scan((-1.0, 0.0, 0.5), seed=1)]
    samples = sample_training_set(scans, cfg, np.random.default_rng(0), scan_indices=[4, 7])
    assert samples.points.shape == (2, 600, 3) and samples.labels.shape == (2, 600)
    assert samples.points.dtype == torch.float32 and samples.scan_index.tolist() == [4, 7]
    near = samples.points[:, :500].norm(dim=-1)
    # translation removed: near-surface points sit around the sphere at the origin (noise sigma 2.5 cm)
    assert abs(float(near.mean()) - RADIUS) < 0.01 and float((near - RADIUS).abs().max()) < 0.15
    uniform = samples.points[:, 500:]
    assert float(uniform.abs().max()) <= 1.8 and float(uniform.abs().max()) > 1.5
    r = samples.points.norm(dim=-1)
    expected = (r < RADIUS).float()
    clear = (r - RADIUS).abs() > 0.01
    assert torch.equal(samples.labels[clear], expected[clear])
    assert 0.2 < float(samples.labels[:, :500].mean()) < 0.8  # noise puts about half inside
    again = sample_training_set(scans, cfg, np.random.default_rng(0), scan_indices=[4, 7])
    assert torch.equal(again.points, samples.points)
    other = sample_training_set(scans, cfg, np.random.default_rng(1), scan_indices=[4, 7])
    assert not torch.equal(other.points, samples.points)
    batch = samples.select([1])
    assert batch.scan_index.tolist() == [7] and torch.equal(batch.points[0], samples.points[1])


def test_vertices_as_the_surface_source():
    cfg = SamplingConfig(surface_points=3000, uniform_points=0, surface_source="vertices")
    samples = sample_training_set([_sphere_scan()], cfg)  # 642 vertices: drawn with replacement
    assert samples.points.shape == (1, 3000, 3)


def test_bad_inputs_are_explained():
    with pytest.raises(InvalidInputError, match="at least one scan"):
        sample_training_set([])
    with pytest.raises(InvalidInputError, match="one index per scan"):
        sample_training_set([_sphere_scan()], scan_indices=[0, 1])
    with pytest.raises(ShapeError, match="Q x 3"):
        inside_mask(np.zeros((4, 3)), np.zeros((4, 3), dtype=np.int64), np.zeros((5, 2)))
