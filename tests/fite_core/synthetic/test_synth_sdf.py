import math

import numpy as np
import pytest

from fite_core.errors import InvalidInputError
from fite_core.synthetic.canonical_body import synthetic_canonical
from fite_core.synthetic.sdf import (
    EllipseLoft,
    Grid,
    body_sdf,
    body_sdf_reference,
    capsule_sdf,
    ellipse_sdf_2d,
    loft_sdf,
    round_cone_sdf,
    smooth_union,
)
from tests.fite_core.synthetic.synth_fixtures import standin


def test_grid_covers_box_with_padding():
    lo, hi = np.array([-0.5, -1.0, -0.2]), np.array([0.5, 0.8, 0.3])
    g = Grid.around(lo, hi, resolution=36, padding_cells=2)
    pts = g.points()
    assert pts.shape == (g.size, 3)
    assert np.all(pts.min(0) <= lo - 1.9 * g.spacing) and np.all(pts.max(0) >= hi + 1.9 * g.spacing)
    assert g.spacing == pytest.approx(1.8 / 36)
    np.testing.assert_allclose(g.to_world(np.array([[1.0, 2.0, 3.0]]))[0], pts.reshape(*g.shape, 3)[1, 2, 3])
    with pytest.raises(InvalidInputError, match="at least 8"):
        Grid.around(lo, hi, resolution=4)


def test_body_sdf_fast_matches_reference():
    body = standin()
    canon = synthetic_canonical(body, 15.0)
    g = Grid.around(canon.vertices.min(0), canon.vertices.max(0), resolution=40)
    pts = g.points()
    band, near_band = 0.06, 0.03
    fast = body_sdf(pts, canon.vertices, canon.faces, band=band, near_band=near_band)
    ref = body_sdf_reference(pts, canon.vertices, canon.faces, band=band)
    inside_band = np.abs(ref) < band
    assert inside_band.sum() > 1000 and (ref < 0).sum() > 200
    np.testing.assert_allclose(fast.values[inside_band], ref[inside_band], atol=1e-9)
    clear = np.abs(ref) > 1e-4  # the fast winding number may differ only right at the surface
    assert np.array_equal(np.sign(fast.values[clear]), np.sign(ref[clear]))
    assert np.all(np.abs(fast.values[~inside_band]) == band)
    # every point within near_band has closest-point data, and the closest points are that far
    assert set(np.flatnonzero(np.abs(ref) < near_band - 1e-9)) <= set(fast.near.tolist())
    dist = np.linalg.norm(pts[fast.near] - fast.near_closest, axis=1)
    np.testing.assert_allclose(dist, np.abs(fast.values[fast.near]), atol=1e-9)


def test_body_sdf_rejects_inverted_bands():
    body = standin()
    with pytest.raises(InvalidInputError, match="near_band"):
        body_sdf(np.zeros((1, 3)), body.vertices, body.faces, band=0.01, near_band=0.02)


def test_capsule_and_round_cone_are_exact_where_they_should_be():
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    pts = np.array([[0.3, 0.5, 0.0], [0.0, 1.5, 0.0], [0.0, -0.2, 0.0], [0.05, 0.5, 0.0]])
    np.testing.assert_allclose(capsule_sdf(pts, a, b, 0.1), [0.2, 0.4, 0.1, -0.05])
    np.testing.assert_allclose(round_cone_sdf(pts, a, b, 0.1, 0.1), capsule_sdf(pts, a, b, 0.1))
    # the taper: radius 0.2 at a, 0.0 at b -> 0.1 half-way
    assert round_cone_sdf(np.array([[0.1, 0.5, 0.0]]), a, b, 0.2, 0.0)[0] == pytest.approx(0.0, abs=1e-12)


def test_smooth_union_is_a_rounded_minimum():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, 1000), rng.uniform(-1, 1, 1000)
    k = 0.2
    s = smooth_union(x, y, k)
    assert np.all(s <= np.minimum(x, y) + 1e-15)
    assert np.all(s >= np.minimum(x, y) - k / 4 - 1e-15)
    far = np.abs(x - y) >= k
    np.testing.assert_array_equal(s[far], np.minimum(x, y)[far])
    np.testing.assert_array_equal(smooth_union(x, y, 0.0), np.minimum(x, y))


def test_ellipse_sdf_sign_and_zero_set():
    t = np.linspace(0, 2 * math.pi, 50)
    a, b = np.full(50, 0.4), np.full(50, 0.15)
    on = ellipse_sdf_2d(a * np.cos(t), b * np.sin(t), a, b)
    np.testing.assert_allclose(on, 0.0, atol=1e-12)
    assert ellipse_sdf_2d(np.zeros(1), np.zeros(1), a[:1], b[:1])[0] == pytest.approx(-0.15)
    assert np.all(ellipse_sdf_2d(1.1 * a * np.cos(t), 1.1 * b * np.sin(t), a, b) > 0)
    assert np.all(ellipse_sdf_2d(0.9 * a * np.cos(t), 0.9 * b * np.sin(t), a, b) < 0)
    # a circle: exact distance
    r = np.full(3, 0.3)
    np.testing.assert_allclose(ellipse_sdf_2d(np.array([0.5, 0.0, 0.1]), np.zeros(3), r, r), [0.2, -0.3, -0.2])


def test_loft_sdf_inside_outside():
    loft = EllipseLoft(
        heights=np.array([0.0, -0.5]),
        centres=np.zeros((2, 2)),
        semi_axes=np.array([[0.2, 0.1], [0.4, 0.2]]),
        fold_count=0,
        fold_depth=np.zeros(2),
        edge_radius=0.01,
    )
    pts = np.array([[0.0, -0.25, 0.0], [0.0, 0.1, 0.0], [0.0, -0.6, 0.0], [0.5, -0.25, 0.0], [0.29, -0.25, 0.0]])
    d = loft_sdf(pts, loft)
    assert d[0] < 0 and d[1] == pytest.approx(0.1, abs=1e-9) and d[2] == pytest.approx(0.1, abs=1e-9)
    assert d[3] == pytest.approx(0.2, abs=0.01)  # semi-axis 0.3 at mid-height
    assert abs(d[4]) < 0.011
