"""Grid, surface and system maths of the skinning solver against slow, clear references."""

from __future__ import annotations

from dataclasses import replace

import igl
import numpy as np
import pytest

from fite_core.body import canonical_pose
from fite_core.skinning import SkinningConfig, pose_canonical
from fite_core.skinning.grid import GridCube, prolongation_1d, restriction_1d, trilinear_stencil
from fite_core.skinning.multigrid import Multigrid, frame_prolongation, frame_restriction, transfer_3d
from fite_core.skinning.reference import data_term_reference
from fite_core.skinning.surface import (
    face_areas_normals,
    face_gradient_operator,
    sample_surface,
    vertex_weight_gradients,
)
from fite_core.skinning.system import (
    Frame,
    assemble_matrix,
    build_level,
    coarse_frame,
    crop_level,
    neumann_laplacian_matrix,
    zero_padding,
)
from tests.fite_core.skinning.skinning_fixtures import make_body

CFG = SkinningConfig(resolution=16, num_surface_samples=3000)


@pytest.fixture(scope="module")
def mesh():
    return pose_canonical(make_body(), canonical_pose())


@pytest.fixture(scope="module")
def samples(mesh):
    return sample_surface(mesh, 3000, True, np.random.default_rng(0))


def test_trilinear_stencil_weights_and_gradients():
    cube = GridCube(np.array([0.1, -0.2, 0.3]), 2.0, 9)
    rng = np.random.default_rng(0)
    pts = cube.corner + 0.1 + rng.random((50, 3)) * (cube.side - 0.2)
    st = trilinear_stencil(cube, pts)
    np.testing.assert_allclose(st.weights.sum(1), 1.0, atol=1e-12)
    values = rng.random(cube.num_nodes)

    def f(p):
        s = trilinear_stencil(cube, p)
        return (s.weights * values[s.nodes]).sum(1)

    eps = 1e-6
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        fd = (f(pts + d) - f(pts - d)) / (2 * eps) * cube.side  # per unit-cube coordinate
        np.testing.assert_allclose((st.grad_weights[:, a] * values[st.nodes]).sum(1), fd, rtol=1e-5, atol=1e-5)


def test_trilinear_clamps_outside_and_zeroes_gradient():
    cube = GridCube(np.zeros(3), 1.0, 4)
    st = trilinear_stencil(cube, np.array([[5.0, 0.0, 0.0]]))
    inner = trilinear_stencil(cube, np.array([[0.5 - cube.spacing / 2, 0.0, 0.0]]))
    np.testing.assert_allclose(st.weights, inner.weights)
    assert np.all(st.grad_weights[:, 0] == 0.0)


def test_prolongation_restriction_transpose_and_reproduction():
    p = prolongation_1d(6).matrix()
    np.testing.assert_allclose(restriction_1d(6).matrix(), p.T)
    np.testing.assert_allclose(p.sum(1), 1.0)
    coarse = np.arange(6.0) ** 3
    fine_pos = (np.arange(12) + 0.5) / 2 - 0.5
    cubic = prolongation_1d(6, cubic=True).matrix() @ coarse
    np.testing.assert_allclose(cubic[3:-3], fine_pos[3:-3] ** 3, atol=1e-9)  # exact for cubics inside
    linear = p @ np.arange(6.0)
    np.testing.assert_allclose(linear[1:-1], fine_pos[1:-1])


def test_face_gradient_matches_libigl(mesh):
    g = face_gradient_operator(mesh.vertices, mesh.faces)
    ref = igl.grad(mesh.vertices, mesh.faces)
    np.testing.assert_allclose((g @ mesh.weights), ref @ mesh.weights, atol=1e-8)


def test_vertex_gradients_tangential_and_exact_for_linear_function(mesh):
    lin = mesh.vertices @ np.array([0.3, -1.0, 2.0])
    fake = replace(mesh, weights=np.stack([lin, -lin], 1))  # two "joints" with linear weights
    g = vertex_weight_gradients(fake)
    area, normal = face_areas_normals(mesh.vertices, mesh.faces)
    vn = np.zeros_like(mesh.vertices)
    np.add.at(vn, mesh.faces.reshape(-1), np.repeat(normal * area[:, None], 3, axis=0))
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    assert np.abs(np.einsum("vc,vc->v", vn, g[:, :, 0])).max() < 1e-9
    tangential = np.array([0.3, -1.0, 2.0])[None] - vn * (vn @ np.array([0.3, -1.0, 2.0]))[:, None]
    err = np.linalg.norm(g[:, :, 0] - tangential, axis=1)
    assert np.median(err) < 0.05 * np.linalg.norm([0.3, -1.0, 2.0])


def test_samples_cover_surface(mesh, samples):
    area, _ = face_areas_normals(mesh.vertices, mesh.faces)
    assert samples.areas.sum() == pytest.approx(area.sum(), rel=1e-9)
    np.testing.assert_allclose(samples.weights.sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(samples.gradients.sum(2), 0.0, atol=1e-6)  # weights sum to one
    assert np.abs(np.einsum("mc,mcj->mj", samples.normals, samples.gradients)).max() < 1e-9


def test_data_stencil_matches_explicit_rows(mesh, samples):
    cube = GridCube(mesh.vertices.mean(0), 2.0, 12)
    lvl = build_level(samples, cube, CFG)
    d_ref, b_ref = data_term_reference(samples, cube, CFG)
    d = lvl.data_matrix()
    assert abs(d - d_ref).max() < 1e-9 * abs(d_ref).max()
    np.testing.assert_allclose(lvl.rhs.reshape(-1, lvl.num_columns), b_ref, rtol=1e-5, atol=1e-4)


def test_matrix_free_apply_matches_assembled_matrix(mesh, samples):
    cube = GridCube(mesh.vertices.mean(0), 2.0, 10)
    lvl = build_level(samples, cube, CFG, dtype=np.dtype(np.float64))
    x = np.random.default_rng(1).standard_normal((10, 10, 10, lvl.num_columns))
    out, tmp = np.empty_like(x), np.empty_like(x)
    lvl.apply(x, out, tmp)
    ref = assemble_matrix(lvl) @ x.reshape(-1, lvl.num_columns)
    np.testing.assert_allclose(out.reshape(-1, lvl.num_columns), ref, rtol=1e-10, atol=1e-8)
    k = neumann_laplacian_matrix(10)
    assert abs(k @ np.ones(1000)).max() < 1e-12  # Neumann: constants in the kernel


def test_box_operator_is_the_restriction_of_the_full_one(mesh, samples):
    cube = GridCube(mesh.vertices.mean(0), 2.0, 16)
    full = build_level(samples, cube, CFG, dtype=np.dtype(np.float64))
    box = build_level(samples, cube, CFG, refine_margin=1, dtype=np.dtype(np.float64))
    fr = box.frame
    assert not fr.is_full
    x = np.random.default_rng(2).standard_normal(fr.shape + (box.num_columns,))
    zero_padding(x, fr)
    out, tmp = np.empty_like(x), np.empty_like(x)
    box.apply(x, out, tmp)
    big = np.zeros((16,) * 3 + (box.num_columns,))
    big[fr.global_slices()] = x
    ref, t2 = np.empty_like(big), np.empty_like(big)
    full.apply(big, ref, t2)
    inner = fr.interior()
    target = tuple(slice(g.start + i.start, g.start + i.stop) for g, i in zip(fr.global_slices(), inner, strict=True))
    np.testing.assert_allclose(out[inner], ref[target], rtol=1e-10, atol=1e-8)
    # the cropped level of the same box is the same operator
    crop = crop_level(full, fr)
    out2 = np.empty_like(x)
    crop.apply(x, out2, tmp)
    np.testing.assert_allclose(out2[inner], out[inner], rtol=1e-10, atol=1e-8)


def test_frame_transfers_match_full_transfers_inside_the_box():
    fine = Frame(16, (2, 0, 1), (12, 16, 14), (True, False, True), (True, False, True))
    coarse = coarse_frame(fine, 8)
    assert coarse is not None
    x = np.random.default_rng(3).standard_normal(coarse.shape + (3,))
    zero_padding(x, coarse)
    big = np.zeros((8, 8, 8, 3))
    big[coarse.global_slices()] = x
    full = transfer_3d(big, frame_prolongation(Frame.full(16), Frame.full(8)), np.empty((16, 16, 16, 3)))
    part = transfer_3d(x, frame_prolongation(fine, coarse), np.empty(fine.shape + (3,)))
    inner = fine.interior()
    target = tuple(slice(g.start + i.start, g.start + i.stop) for g, i in zip(fine.global_slices(), inner, strict=True))
    np.testing.assert_allclose(part[inner], full[target], atol=1e-12)
    # restriction is the transpose of prolongation on the frames' unknowns
    y = np.random.default_rng(4).standard_normal(fine.shape + (3,))
    zero_padding(y, fine)
    ry = transfer_3d(y, frame_restriction(fine, coarse), np.empty(coarse.shape + (3,)))
    assert (ry * x).sum() == pytest.approx((part * y).sum(), rel=1e-10)


def test_vcycle_is_symmetric(mesh, samples):
    cube = GridCube(mesh.vertices.mean(0), 2.0, 16)
    levels = [build_level(samples, cube.with_resolution(r), CFG, dtype=np.dtype(np.float64)) for r in (16, 8)]
    mg = Multigrid(levels, CFG.solver)
    rng = np.random.default_rng(5)
    a, b = (rng.standard_normal(levels[0].shape) for _ in range(2))
    ma = mg.vcycle(0, a, np.empty_like(a)).copy()
    mb = mg.vcycle(0, b, np.empty_like(b))
    assert (b * ma).sum() == pytest.approx((a * mb).sum(), rel=1e-8)
    assert (a * ma).sum() > 0
