"""Body-surface geometric features (the `pop` baseline): adjacency and interpolation against their slow
references, vertex codes reproduced at vertices and blended linearly inside faces, gradients to every
code a point's face touches, smoothing layers shared across outfits, the factory's parameter groups."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from fite_core.avatar.artefact import OutfitEntry
from fite_core.avatar.config import AvatarNetConfig
from fite_core.avatar.decoder import GeometricFeatures
from fite_core.avatar.surface_features import (
    OutfitSurface,
    SurfaceFeatures,
    build_geometric_features,
    interpolate,
    interpolate_reference,
    locate_points,
    mesh_adjacency,
    mesh_adjacency_reference,
)
from fite_core.errors import InvalidInputError, ShapeError
from tests.fite_core.avatar.avatar_fixtures import TINY

G = 6


def _mesh() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=0.5)  # 162 vertices, 320 faces


def _points_on_faces(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random points strictly inside random faces: (points, face ids, barycentric coordinates)."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, len(mesh.faces), n)
    bary = rng.dirichlet(np.ones(3), n) * 0.9 + 0.1 / 3  # away from the edges
    pts = np.einsum("nk,nkc->nc", bary, mesh.vertices[mesh.faces[face]])
    return pts, face, bary


def _features(num_layers: int, seed: int = 0, **points: np.ndarray) -> SurfaceFeatures:
    m = _mesh()
    torch.manual_seed(seed)
    surfaces = {name: OutfitSurface(m.vertices, m.faces, p) for name, p in points.items()}
    return SurfaceFeatures(surfaces, G, 0.01, num_layers)


def test_adjacency_matches_the_dense_reference() -> None:
    m = _mesh()
    adj = mesh_adjacency(m.faces, len(m.vertices))
    fast = adj.matrix.to_dense().numpy()
    assert np.array_equal(adj.transpose.to_dense().numpy(), fast.T)
    ref = mesh_adjacency_reference(m.faces, len(m.vertices))
    assert np.abs(fast - ref).max() < 1e-6
    assert np.allclose(ref.sum(1), 1.0) and np.count_nonzero(ref) == 2 * len(m.edges_unique)
    assert np.array_equal(ref > 0, (ref > 0).T)  # symmetric pattern: one-ring neighbours both ways
    # a vertex on no face has an empty row (its neighbour mean is 0), not a division by zero
    lone = mesh_adjacency(np.array([[0, 1, 2]]), 4).matrix.to_dense().numpy()
    assert np.allclose(lone[3], 0.0) and np.allclose(lone[:3].sum(1), 1.0)


def test_points_are_located_on_their_faces() -> None:
    m = _mesh()
    pts, face, bary = _points_on_faces(m, 40)
    loc = locate_points(m.vertices, m.faces, pts)
    assert loc.corners.shape == (40, 3) and loc.bary.shape == (40, 3)
    assert np.array_equal(loc.corners, m.faces[face]) and np.abs(loc.bary - bary).max() < 1e-9
    assert np.allclose(loc.bary.sum(1), 1.0)
    with pytest.raises(ShapeError, match="points have shape"):
        locate_points(m.vertices, m.faces, pts[:, :2])


def test_interpolation_reproduces_vertex_codes_and_is_linear_inside_a_face() -> None:
    m = _mesh()
    g = torch.Generator().manual_seed(1)
    codes = torch.randn(len(m.vertices), G, generator=g, dtype=torch.float64)
    pts, _, _ = _points_on_faces(m, 30)
    loc = locate_points(m.vertices, m.faces, pts)
    corners, bary = torch.as_tensor(loc.corners), torch.as_tensor(loc.bary)
    fast = interpolate(codes, corners, bary)
    assert fast.shape == (30, G)
    assert torch.allclose(fast, interpolate_reference(codes, corners, bary), atol=1e-12)
    # at a vertex (one-hot coordinates) the row is that vertex's code
    at = torch.as_tensor(m.faces[:5])
    one_hot = torch.eye(3, dtype=torch.float64)[torch.tensor([0, 1, 2, 1, 0])]
    picked = at[torch.arange(5), torch.tensor([0, 1, 2, 1, 0])]
    assert torch.equal(interpolate(codes, at, one_hot), codes[picked])
    # linear in the barycentric coordinates: the midpoint of two points of a face gets the mean row
    f = torch.as_tensor(m.faces[[7, 7]])
    b1, b2 = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64), torch.tensor([0.6, 0.1, 0.3], dtype=torch.float64)
    two = interpolate(codes, f, torch.stack([b1, b2]))
    mid = interpolate(codes, f[:1], ((b1 + b2) / 2)[None])
    assert torch.allclose(mid[0], two.mean(0), atol=1e-12)
    # the module without smoothing: rows at the mesh's vertices are the codes themselves
    sf = _features(0, a=m.vertices[:12])
    assert torch.allclose(sf("a"), sf.codes["a"][:12], atol=1e-6)


def test_module_shapes_and_smoothing_against_the_dense_reference() -> None:
    m = _mesh()
    pts_a, _, _ = _points_on_faces(m, 25, seed=1)
    pts_b, _, _ = _points_on_faces(m, 9, seed=2)
    sf = _features(3, a=pts_a, b=pts_b)
    assert sf.outfits == ["a", "b"] and sf("a").shape == (25, G) and sf("b").shape == (9, G)
    assert sf.codes["a"].shape == (len(m.vertices), G)
    assert 0.005 < float(sf.codes["a"].detach().std()) < 0.02  # N(0, 0.01²)
    dense = torch.as_tensor(mesh_adjacency_reference(m.faces, len(m.vertices)), dtype=torch.float32)
    x = sf.codes["a"]
    for layer in sf.layers:  # the reference: each layer spelled out with the dense matrix
        x = layer.self_weight(x) + layer.neighbour_weight(dense @ x)
    assert torch.allclose(sf.smoothed("a"), x, atol=1e-7)
    assert torch.allclose(sf.smoothed("a", lambda y: dense @ y), x, atol=1e-7)
    corners, bary = sf.located("a")
    assert torch.allclose(sf("a"), interpolate_reference(x, corners, bary), atol=1e-7)
    # the backward pass through the sparse product (its kept transpose) against the dense one
    w = torch.randn(25, G, generator=torch.Generator().manual_seed(4))
    grads = []
    for neighbours in (None, lambda y: dense @ y):
        sf.zero_grad()
        (interpolate(sf.smoothed("a", neighbours), corners, bary) * w).sum().backward()
        grads.append([p.grad.clone() for p in (sf.codes["a"], *sf.network_parameters())])
    assert all(torch.allclose(f, r, atol=1e-6, rtol=1e-5) for f, r in zip(*grads, strict=True))
    with pytest.raises(InvalidInputError, match="unknown outfit 'c'"):
        sf("c")


@pytest.mark.parametrize("layers", [0, 3])
def test_gradients_reach_every_code_of_the_faces_used(layers: int) -> None:
    m = _mesh()
    pts, face, _ = _points_on_faces(m, 50, seed=3)
    sf = _features(layers, a=pts)
    used = torch.arange(0, 50, 5)  # a step's subset of the points
    (sf("a")[used] ** 2).sum().backward()
    grad = sf.codes["a"].grad
    touched = np.unique(m.faces[face[used.numpy()]])
    assert (grad[touched].abs().sum(1) > 0).all()
    if layers == 0:  # without smoothing exactly those codes (the smoothing spreads it to their rings)
        others = np.setdiff1d(np.arange(len(m.vertices)), touched)
        assert torch.equal(grad[others], torch.zeros_like(grad[others]))
    else:
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sf.network_parameters())


def test_smoothing_layers_are_shared_and_codes_are_per_outfit() -> None:
    m = _mesh()
    pts, _, _ = _points_on_faces(m, 20)
    sf = _features(3, a=pts, b=pts)
    assert len(sf.layers) == 3 and sum(p.numel() for p in sf.network_parameters()) == 3 * 2 * G * G
    assert sf.codes["a"] is not sf.codes["b"] and not torch.equal(sf.codes["a"], sf.codes["b"])
    # the same points, other codes: other rows; one layer changed: both outfits' rows change
    a0, b0 = sf("a").detach().clone(), sf("b").detach().clone()
    assert not torch.allclose(a0, b0)
    with torch.no_grad():
        sf.layers[1].neighbour_weight.weight.add_(0.5)
    assert not torch.allclose(sf("a"), a0) and not torch.allclose(sf("b"), b0)
    # a loss on outfit b alone moves the shared layers and b's codes, never a's
    sf.zero_grad()
    sf("b").pow(2).sum().backward()
    assert sf.codes["a"].grad is None and sf.codes["b"].grad.abs().sum() > 0
    assert sf.layers[0].self_weight.weight.grad.abs().sum() > 0


def _entry(name: str, mesh: trimesh.Trimesh, points: np.ndarray) -> OutfitEntry:
    n, v = points.shape[0], len(mesh.vertices)
    return OutfitEntry(
        name=name,
        vertices=np.asarray(mesh.vertices, np.float32),
        faces=np.asarray(mesh.faces, np.int64),
        vertex_weights=np.full((v, 2), 0.5, np.float32),
        points=points.astype(np.float32),
        normals=np.zeros((n, 3), np.float32),
        point_weights=np.full((n, 2), 0.5, np.float32),
        geom=np.zeros((n, TINY.geom_dim), np.float32),
    )


def test_the_factory_builds_the_selected_kind_with_its_learning_rates() -> None:
    m = _mesh()
    entries = [_entry("a", m, _points_on_faces(m, 15)[0]), _entry("b", m, _points_on_faces(m, 8, 1)[0])]
    per_point = build_geometric_features(entries, TINY, lr_geom=5e-4, lr_net=3e-4)
    assert isinstance(per_point.module, GeometricFeatures) and per_point.module("b").shape == (8, TINY.geom_dim)
    assert [g["lr"] for g in per_point.param_groups] == [5e-4]
    surface_cfg = replace(TINY, geom_features="body_surface")
    surface = build_geometric_features(entries, surface_cfg, lr_geom=5e-4, lr_net=3e-4)
    sf = surface.module
    assert isinstance(sf, SurfaceFeatures) and sf("a").shape == (15, TINY.geom_dim) and len(sf.layers) == 3
    codes, layers = surface.param_groups
    assert codes["lr"] == 5e-4 and {id(p) for p in codes["params"]} == {id(p) for p in sf.codes.values()}
    assert layers["lr"] == 3e-4 and {id(p) for p in layers["params"]} == {id(p) for p in sf.layers.parameters()}
    # every parameter is in exactly one group
    assert sum(len(g["params"]) for g in surface.param_groups) == len(list(sf.parameters()))
    no_layers = build_geometric_features(entries, replace(surface_cfg, geom_smoothing_layers=0), 1e-3, 1e-3)
    assert len(no_layers.param_groups) == 1


def test_the_config_selects_and_saves_the_kind() -> None:
    cfg = AvatarNetConfig(geom_features="body_surface", geom_smoothing_layers=2)
    assert AvatarNetConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in AvatarNetConfig().to_dict().items() if k not in ("geom_features", "geom_smoothing_layers")}
    assert AvatarNetConfig.from_dict(old).geom_features == "per_point"  # avatars saved before the field
    with pytest.raises(InvalidInputError, match=re.escape("per_point | body_surface")):
        AvatarNetConfig(geom_features="uv_map")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="geom_smoothing_layers"):
        AvatarNetConfig(geom_smoothing_layers=-1)
