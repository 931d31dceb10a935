import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fite_core.avatar.render import (
    REFERENCE_BOX,
    REFERENCE_VIEWS,
    RenderBox,
    RenderConfig,
    View,
    pixel_coordinates,
    project_points,
    project_to_views,
)
from fite_core.avatar.render.views import view_rotation
from fite_core.errors import InvalidInputError, ShapeError


def test_view_rotation_is_yaw_then_tilt():
    r = view_rotation(View(90.0, 0.0))
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0])  # yaw +90 about y takes +z to +x
    r = view_rotation(View(0.0, 30.0))
    assert np.allclose(r @ [0, 1, 0], [0, math.cos(math.radians(30)), math.sin(math.radians(30))])
    r = view_rotation(View(45.0, 30.0))
    c, s = math.cos(math.radians(45)), math.sin(math.radians(45))
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert np.allclose(r, view_rotation(View(0.0, 30.0)) @ ry)
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)


def test_reference_views_and_box():
    assert [(v.yaw_deg, v.tilt_deg) for v in REFERENCE_VIEWS] == [(45, 30), (135, -30), (225, 30), (315, -30)]
    b = REFERENCE_BOX
    assert (b.x_min, b.x_max, b.y_min, b.y_max, b.z_min, b.z_max) == (-0.8, 0.8, -1.25, 0.75, -1.0, 1.0)


def test_box_corners_map_to_grid_sample_corners():
    front = View(0.0, 0.0)
    b = REFERENCE_BOX
    pts = torch.tensor([[b.x_min, b.y_max, 0.0], [b.x_max, b.y_min, 0.0], [0.0, (b.y_min + b.y_max) / 2, 0.5]])
    uv = project_points(pts[None], front)[0]
    assert torch.allclose(uv, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]), atol=1e-6)


def test_projection_matches_pixel_centres_under_grid_sample():
    """A point at the centre of pixel (i, j) samples exactly that pixel with align_corners=False."""
    res = 16
    h = w = res
    img = torch.arange(h * w, dtype=torch.float64).reshape(1, 1, h, w)
    view = REFERENCE_VIEWS[1]
    rot = torch.tensor(view_rotation(view))
    rows, cols = torch.meshgrid(torch.arange(h).double(), torch.arange(w).double(), indexing="ij")
    b = REFERENCE_BOX
    qx = b.x_min + (cols.flatten() + 0.5) * (b.x_max - b.x_min) / w
    qy = b.y_max - (rows.flatten() + 0.5) * (b.y_max - b.y_min) / h
    q = torch.stack([qx, qy, torch.full_like(qx, 0.3)], -1).to(torch.float64)
    p = q @ rot  # back to canonical: p = R^T q
    uv = project_points(p, view)
    sampled = F.grid_sample(img, uv[None, None], mode="bilinear", align_corners=False).flatten()
    assert torch.allclose(sampled, torch.arange(h * w, dtype=torch.float64))
    pix = pixel_coordinates(p, view, b, h, w)
    assert torch.allclose(pix[:, 0], cols.flatten() + 0.5) and torch.allclose(pix[:, 1], rows.flatten() + 0.5)


def test_project_to_views_shape_and_batch():
    pts = torch.randn(2, 5, 3)
    out = project_to_views(pts)
    assert out.shape == (2, 4, 5, 2)
    assert torch.allclose(out[:, 2], project_points(pts, REFERENCE_VIEWS[2]))


def test_project_points_rejects_bad_shape():
    with pytest.raises(ShapeError, match=r"\(5, 2\)"):
        project_points(torch.zeros(5, 2), REFERENCE_VIEWS[0])


def test_config_presets_and_round_trip():
    assert RenderConfig.preset("cpu").resolution == 128
    assert RenderConfig.preset("paper").resolution == 256
    cfg = RenderConfig.preset("paper", backend="reference")
    assert RenderConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.cache_key() == RenderConfig.preset("paper").cache_key()  # backend does not change pixels
    assert cfg.cache_key() != RenderConfig.preset("cpu").cache_key()
    with pytest.raises(InvalidInputError, match="preset"):
        RenderConfig.preset("huge")
    with pytest.raises(InvalidInputError, match="auto"):
        RenderConfig(backend="vulkan")
    with pytest.raises(InvalidInputError, match="resolution"):
        RenderConfig(resolution=0)
    with pytest.raises(InvalidInputError, match="empty"):
        RenderBox(x_min=1.0, x_max=-1.0)
