"""The diffused skinning solve on a small synthetic body: constraints, reference solve, errors."""

from __future__ import annotations

import numpy as np
import pytest

from fite_core.body import canonical_pose
from fite_core.body.model import BodyModel
from fite_core.errors import CancelledError, InvalidInputError, ResourceLimitError
from fite_core.progress import Progress
from fite_core.skinning import SkinningConfig, compute_diffused_skinning, nearest_point_skinning, pose_canonical
from fite_core.skinning.metrics import evaluate_field, mirror_error
from fite_core.skinning.reference import solve_direct
from fite_core.skinning.solver import build_hierarchy, solve_grid, solver_samples
from fite_core.skinning.surface import normal_offset_samples, sample_surface
from fite_core.skinning.system import build_level
from tests.fite_core.skinning.skinning_fixtures import make_body

SMALL = SkinningConfig(resolution=24, num_surface_samples=5000)


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return make_body()


@pytest.fixture(scope="module")
def mesh(body):
    return pose_canonical(body, canonical_pose())


@pytest.fixture(scope="module")
def field(body):
    return compute_diffused_skinning(body, canonical_pose(), SMALL)


def test_field_constraints(field, body):
    w = field.weights
    assert w.shape == (24, 24, 24, 24)
    assert w.dtype == np.float32
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert np.abs(w.astype(np.float64).sum(0) - 1.0).max() <= 1e-5
    assert field.body_fingerprint == body.fingerprint()
    assert field.solve_info["fallback_nodes"] == 0
    assert field.solve_info["levels"] == [24, 12, 6]


def test_cube_is_the_margin_box(field, mesh):
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    np.testing.assert_allclose(field.cube.centre, (lo + hi) / 2)
    assert field.cube.side == pytest.approx((hi - lo).max() * 1.1)


def test_field_fits_the_surface_and_is_symmetric(field, mesh):
    fig = evaluate_field(field, mesh, num_points=4000)
    assert fig.surface_l1_mean < 0.25  # 24³ over a 1.5 m body: 7 cm voxels
    assert fig.mirror_l1_mean is not None and fig.mirror_l1_mean <= 0.02
    assert fig.shell_max_jump < fig.baseline_shell_max_jump


def test_mirror_error_detects_asymmetry(field, mesh):
    broken = type(field)(
        weights=field.weights[::-1].copy(),  # joints in reverse order: not a mirror pair
        cube=field.cube,
        body_fingerprint=field.body_fingerprint,
        canonical_pose=field.canonical_pose,
        config=field.config,
    )
    assert mirror_error(broken, mesh, 2000, np.random.default_rng(0)) > 0.1


def test_multigrid_matches_direct_solve(mesh):
    cfg = SkinningConfig(resolution=16, num_surface_samples=3000).replace(
        solver={"refine_margin": None, "fine_tolerance": 1e-7, "max_fine_iterations": 60}
    )
    sol = solve_grid(mesh, cfg)
    assert sol.levels == (16, 8)
    samples = solver_samples(mesh, cfg)
    assert (samples.offsets > 0).any()  # the normal-offset layers are part of the system
    ref = solve_direct(build_level(samples, sol.cube, cfg, dtype=np.dtype(np.float64)))
    err = np.abs(sol.values - ref).max()
    assert err < 1e-3 * np.abs(ref).max()


def test_box_refinement_agrees_with_whole_grid_near_the_body(mesh):
    base = SkinningConfig(resolution=32, num_surface_samples=3000)
    boxed = solve_grid(mesh, base.replace(solver={"refine_margin": 3}))
    whole = solve_grid(mesh, base.replace(solver={"refine_margin": None}))
    hier = build_hierarchy(mesh, base.replace(solver={"refine_margin": 3}))
    assert not hier.boxes[0].frame.is_full
    from fite_core.skinning.field import SkinningField

    def q(values):
        f = SkinningField(np.ascontiguousarray(np.moveaxis(values, 3, 0)), boxed.cube, "x", canonical_pose(), base)
        return f.query_numpy(mesh.vertices)

    assert np.abs(q(boxed.values) - q(whole.values)).sum(1).mean() < 0.02


def test_clamped_fallback_uses_nearest_points(mesh):
    from fite_core.skinning.grid import GridCube
    from fite_core.skinning.solver import clamp_and_normalise

    cube = GridCube(mesh.vertices.mean(0), 2.0, 4)
    values = np.full((4, 4, 4, mesh.num_joints), -1.0, dtype=np.float32)
    values[0, 0, 0, 3] = 2.0
    n_bad = clamp_and_normalise(values, cube, mesh, 1e-6)
    assert n_bad == 4**3 - 1
    flat = values.reshape(-1, mesh.num_joints)
    np.testing.assert_allclose(flat.sum(1), 1.0, atol=1e-6)
    assert flat[0, 3] == 1.0
    ref = nearest_point_skinning(mesh, cube.node_positions().reshape(-1, 3)[1:])
    np.testing.assert_allclose(flat[1:], ref, atol=1e-6)


def test_nearest_point_reference(mesh):
    np.testing.assert_allclose(nearest_point_skinning(mesh, mesh.vertices[:50]), mesh.weights[:50], atol=1e-9)
    tri = mesh.vertices[mesh.faces[10]]
    centre = tri.mean(0)
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    normal /= np.linalg.norm(normal)
    w = nearest_point_skinning(mesh, (centre + 0.002 * normal)[None])
    np.testing.assert_allclose(w[0], mesh.weights[mesh.faces[10]].mean(0), atol=1e-6)


def test_progress_and_cancellation(body):
    events = []
    compute_diffused_skinning(
        body, canonical_pose(), SkinningConfig(resolution=16, num_surface_samples=500), Progress(events.append)
    )
    stages = {e.stage for e in events}
    assert {"skinning.setup", "skinning.solve"} <= stages
    assert events[-1].step == events[-1].total
    with pytest.raises(CancelledError):
        compute_diffused_skinning(
            body,
            canonical_pose(),
            SkinningConfig(resolution=16, num_surface_samples=500),
            Progress(cancel_requested=lambda: True),
        )


def _with(body: BodyModel, **changes) -> BodyModel:
    fields = dict(
        vertices=body.vertices, faces=body.faces, weights=body.weights, joints=body.joints, parents=body.parents
    )
    fields.update(changes)
    return BodyModel(**fields)


def test_rejects_open_mesh(body):
    open_body = _with(body, faces=body.faces[1:])
    with pytest.raises(InvalidInputError, match="not watertight"):
        compute_diffused_skinning(open_body, canonical_pose(), SMALL)


def test_rejects_weights_not_summing_to_one(body):
    bad = _with(body, weights=body.weights * 1.01)
    with pytest.raises(InvalidInputError, match="sum"):
        compute_diffused_skinning(bad, canonical_pose(), SMALL)


def test_rejects_small_resolution_with_memory_figure(body):
    with pytest.raises(ResourceLimitError, match=r"below the minimum 16 .*GiB"):
        compute_diffused_skinning(body, canonical_pose(), SMALL.replace(resolution=8))


def test_rejects_memory_limit(body):
    with pytest.raises(ResourceLimitError, match=r"would need about .* GiB"):
        compute_diffused_skinning(body, canonical_pose(), SMALL.replace(resolution=512, max_memory_gb=4.0))


def test_rejects_resolution_that_cannot_be_coarsened(body):
    with pytest.raises(ResourceLimitError, match="halves down to 37"):
        compute_diffused_skinning(body, canonical_pose(), SMALL.replace(resolution=37))


def test_rejects_bad_pose(body):
    with pytest.raises(InvalidInputError, match="canonical pose"):
        compute_diffused_skinning(body, np.zeros(69), SMALL)


def test_normal_offset_samples_keep_targets_outside_and_clear_of_other_parts(mesh):
    import igl

    cfg = SkinningConfig(resolution=16, num_surface_samples=3000, include_vertices=False)
    surface = sample_surface(mesh, cfg.num_surface_samples, False, np.random.default_rng(0))
    moved = normal_offset_samples(mesh, surface, (0.02, 0.06), 0.5, 0.1)
    assert set(np.unique(moved.offsets)) == {0.02, 0.06}
    assert np.all(moved.scales == 0.5)
    # every kept sample is its source moved along the normal, with the source's targets
    src = {tuple(np.round(p, 9)): i for i, p in enumerate(surface.points)}
    back = moved.points - moved.offsets[:, None] * moved.normals
    ids = np.array([src[tuple(np.round(p, 9))] for p in back])
    np.testing.assert_array_equal(moved.weights, surface.weights[ids])
    np.testing.assert_array_equal(moved.gradients, surface.gradients[ids])
    v, f = mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64)
    assert np.all(igl.fast_winding_number(v, f, moved.points) < 0.5)
    dist = np.sqrt(igl.point_mesh_squared_distance(moved.points, v, f)[0])
    assert np.all(dist >= 0.9 * moved.offsets - 1e-9)
    # between the legs and under the arms some 6 cm samples are dropped, fewer at 2 cm
    kept = {d: (moved.offsets == d).sum() / surface.count for d in (0.02, 0.06)}
    assert 0.5 < kept[0.06] < kept[0.02] <= 1.0
    combined = surface.concat(moved)
    assert combined.surface_area == pytest.approx(surface.areas.sum())


def test_normal_offsets_make_the_field_flatter_along_the_normal(mesh):
    body = make_body()
    plain = compute_diffused_skinning(body, canonical_pose(), SMALL.replace(normal_offsets_m=()))
    fig_plain = evaluate_field(plain, mesh, num_points=4000)
    fig_off = evaluate_field(compute_diffused_skinning(body, canonical_pose(), SMALL), mesh, num_points=4000)
    assert fig_off.offset_l1_mean["5cm"] < 0.8 * fig_plain.offset_l1_mean["5cm"]
