import numpy as np
import pytest

from fite_core.data.poisson import PoissonConfig
from fite_core.data.validate import OrientedCloud
from fite_core.errors import InvalidInputError
from fite_core.eval.config import EvalConfig
from fite_core.eval.inputs import TriangleMesh
from fite_core.eval.metrics import (
    bbox_diagonal,
    chamfer_l2,
    cosine_similarity,
    frame_metrics,
    mesh_metrics,
    mesh_metrics_reference,
    point_metrics,
    point_metrics_reference,
    protocol_metrics,
)
from tests.fite_core.eval.eval_fixtures import RADIUS, box, cloud, scaled, sphere, sphere_chamfer

SAMPLES = EvalConfig(mode="protocol", num_samples=20_000)
EPSILON = 0.02


def test_chamfer_formula_follows_the_notes() -> None:
    # per direction mean((d / diag)^2), then the mean of the two directions
    score = chamfer_l2(np.array([1.0, 9.0]), np.array([4.0]), diagonal=2.0)
    assert score.pred_to_gt == pytest.approx((1.0 / 4 + 9.0 / 4) / 2)
    assert score.gt_to_pred == pytest.approx(4.0 / 4)
    assert score.value == pytest.approx(0.5 * (1.25 + 1.0))


def test_cosine_formula_takes_the_absolute_value_of_each_mean() -> None:
    # (|mean_1| + |mean_2|) / 2: not the mean of absolute values (which would give 1 here)
    score = cosine_similarity(np.array([1.0, -1.0, 1.0]), np.array([-1.0, -1.0]))
    assert score.pred_to_gt == pytest.approx(1.0 / 3)
    assert score.gt_to_pred == pytest.approx(-1.0)
    assert score.value == pytest.approx((1.0 / 3 + 1.0) / 2)


# the box scores a little below 1: near its edges a sample's nearest neighbour can lie on the
# perpendicular face (dot 0), ~1.5% of the samples at 20k
@pytest.mark.parametrize(("shape", "min_cosine"), [(sphere, 0.999), (box, 0.98)])
def test_identical_meshes_score_zero_and_one(shape, min_cosine) -> None:
    mesh = shape()
    m = mesh_metrics(mesh, mesh, SAMPLES)
    assert m.chamfer < 1e-20
    assert m.cosine_pred_to_gt > min_cosine and m.cosine_gt_to_pred > min_cosine


def test_scaled_sphere_gives_the_analytic_chamfer() -> None:
    gt = sphere()
    m = mesh_metrics(scaled(gt, 1.0 + EPSILON), gt, SAMPLES)
    assert m.diagonal == pytest.approx(2 * RADIUS * np.sqrt(3), rel=1e-3)
    assert m.chamfer == pytest.approx(sphere_chamfer(EPSILON), rel=0.02)
    assert m.chamfer_pred_to_gt == pytest.approx(sphere_chamfer(EPSILON), rel=0.02)
    assert m.chamfer_gt_to_pred == pytest.approx(sphere_chamfer(EPSILON), rel=0.02)
    assert m.cosine > 0.99


def test_flipped_orientation_gives_minus_one_each_way_and_one_overall() -> None:
    gt = sphere()
    flipped = TriangleMesh(vertices=gt.vertices, faces=gt.faces[:, ::-1])
    m = mesh_metrics(flipped, gt, SAMPLES)
    assert m.cosine_pred_to_gt < -0.99 and m.cosine_gt_to_pred < -0.99
    assert m.cosine == pytest.approx(0.5 * (abs(m.cosine_pred_to_gt) + abs(m.cosine_gt_to_pred)))
    assert m.cosine > 0.99


def test_half_flipped_prediction_cancels_in_the_mean() -> None:
    # half of the predicted normals flipped: each direction's mean is ~0, so the score is ~0, not ~1
    gt = sphere()
    pred = cloud(gt, 20_000)
    flip = np.where(pred.points[:, 2] > 0, -1.0, 1.0)[:, None]
    m = point_metrics(
        OrientedCloud(pred.points, pred.normals * flip), gt, EvalConfig(mode="points", num_samples=20_000)
    )
    assert abs(m.cosine_pred_to_gt) < 0.05 and abs(m.cosine_gt_to_pred) < 0.05
    assert m.cosine < 0.05


def test_fast_and_reference_agree() -> None:
    gt = sphere(subdivisions=2)
    pred = scaled(box(subdivisions=1), 1.5)
    cfg = EvalConfig(num_samples=300, seed=3)
    fast, ref = mesh_metrics(pred, gt, cfg), mesh_metrics_reference(pred, gt, cfg)
    for name in ("chamfer", "cosine", "chamfer_pred_to_gt", "chamfer_gt_to_pred", "cosine_pred_to_gt"):
        assert getattr(fast, name) == pytest.approx(getattr(ref, name), rel=1e-9, abs=1e-15), name
    points = cloud(pred, 400)
    cfg = EvalConfig(mode="points", num_samples=300, seed=3)
    fast, ref = point_metrics(points, gt, cfg), point_metrics_reference(points, gt, cfg)
    for name in ("chamfer", "cosine", "chamfer_pred_to_gt", "chamfer_gt_to_pred", "cosine_gt_to_pred"):
        assert getattr(fast, name) == pytest.approx(getattr(ref, name), rel=1e-9, abs=1e-15), name


def test_point_variant_on_a_perfect_prediction_shows_only_the_spacing_floor() -> None:
    gt = sphere()
    n = 20_000
    m = point_metrics(cloud(gt, n), gt, EvalConfig(mode="points", num_samples=20_000))
    assert m.chamfer_pred_to_gt < 1e-10  # the points lie on the GT's faces
    spacing2 = 4 * np.pi * RADIUS**2 / n  # area per point
    floor = spacing2 / np.pi / bbox_diagonal(gt.vertices) ** 2  # mean squared nearest-point distance
    assert m.chamfer_gt_to_pred == pytest.approx(floor, rel=0.1)
    assert m.cosine > 0.99


def test_point_variant_on_a_scaled_sphere() -> None:
    gt = sphere()
    n = 50_000
    m = point_metrics(cloud(scaled(gt, 1.0 + EPSILON), n), gt, EvalConfig(mode="points", num_samples=20_000))
    assert m.chamfer_pred_to_gt == pytest.approx(sphere_chamfer(EPSILON), rel=0.02)
    # GT -> pred: the radial gap plus the lateral offset to the nearest point (the spacing floor)
    floor = 4 * np.pi * (RADIUS * (1 + EPSILON)) ** 2 / n / np.pi / bbox_diagonal(gt.vertices) ** 2
    assert m.chamfer_gt_to_pred == pytest.approx(sphere_chamfer(EPSILON) + floor, rel=0.03)


def test_protocol_on_a_point_cloud_of_a_scaled_sphere() -> None:
    gt = sphere()
    epsilon = 0.03
    cfg = EvalConfig(num_samples=20_000, poisson=PoissonConfig(depth=7))
    m = protocol_metrics(cloud(scaled(gt, 1.0 + epsilon), 20_000), gt, cfg)
    assert m.pred_closed is True
    assert m.chamfer == pytest.approx(sphere_chamfer(epsilon), rel=0.03)
    assert m.cosine > 0.99


def test_same_seed_same_figures() -> None:
    gt = sphere(subdivisions=3)
    pred = scaled(gt, 1.01)
    assert mesh_metrics(pred, gt, EvalConfig(num_samples=2000)) == mesh_metrics(pred, gt, EvalConfig(num_samples=2000))


@pytest.mark.parametrize(
    ("points", "normals", "match"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3)), "points is empty"),
        (np.full((5, 3), np.nan), np.ones((5, 3)), "NaN"),
        (np.ones((5, 3)), np.ones((4, 3)), "one normal per point"),
        (np.ones((5, 3)), np.zeros((5, 3)), "zero length"),
        (np.ones((5, 2)), np.ones((5, 2)), "shape"),
    ],
)
def test_bad_frames_raise(points, normals, match) -> None:
    gt = sphere(subdivisions=1)
    with pytest.raises(InvalidInputError, match=match):
        frame_metrics(points, normals, gt.vertices, gt.faces, EvalConfig(mode="points", num_samples=10), source="f0")


def test_bad_ground_truth_raises() -> None:
    with pytest.raises(InvalidInputError, match="no faces"):
        frame_metrics(np.ones((5, 3)), np.ones((5, 3)), np.eye(3), np.zeros((0, 3), int), EvalConfig(mode="points"))
