"""OSMesa vs the reference rasteriser, and rasterisation vs project_points."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fite_core.avatar.render import REFERENCE_VIEWS, RenderConfig, RenderMesh, project_points, render_position_maps
from fite_core.avatar.render.osmesa import rasterize_osmesa
from fite_core.avatar.render.reference import rasterize_reference
from fite_core.avatar.render.views import REFERENCE_BOX, SUBPIXEL_BITS, view_rotation
from fite_core.body import canonical_pose, default_body_path, load_body

MAX_ABS_ERROR = 1e-4  # metres, on pixels covered by both
MIN_IOU = 0.99


def _compare(mesh: RenderMesh, posed: np.ndarray, resolution: int) -> tuple[float, float]:
    fast = render_position_maps(mesh, posed, RenderConfig(resolution=resolution, backend="osmesa"))
    ref = render_position_maps(mesh, posed, RenderConfig(resolution=resolution, backend="reference"))
    assert fast.backend == "osmesa" and ref.backend == "reference"
    both = fast.masks & ref.masks
    iou = float(both.sum() / (fast.masks | ref.masks).sum())
    err = (fast.maps - ref.maps).abs().amax(2)[both]
    assert both.sum() > 0.05 * both.numel()  # a real silhouette, not an empty image
    assert (fast.maps.abs().amax(2)[~fast.masks] == 0).all() and (ref.maps.abs().amax(2)[~ref.masks] == 0).all()
    return float(err.max()), iou


def test_osmesa_matches_reference_on_human_blob(require_osmesa, blob_mesh, blob_posed):
    err, iou = _compare(blob_mesh, blob_posed, 128)
    assert err <= MAX_ABS_ERROR and iou >= MIN_IOU, (err, iou)


def test_rasterizations_agree_on_faces_and_barycentrics(require_osmesa, blob_mesh):
    """Below the shared interpolation: the same triangle is visible, at the same place in it."""
    cfg = RenderConfig(resolution=128)
    fast = rasterize_osmesa(blob_mesh.vertices, blob_mesh.faces, cfg.views, cfg.box, cfg.resolution)
    ref = rasterize_reference(blob_mesh.vertices, blob_mesh.faces, cfg.views, cfg.box, cfg.resolution)
    assert torch.equal(fast.pixel, ref.pixel)  # both sorted by flat pixel index
    same = fast.face == ref.face
    assert same.float().mean() > 0.999 and fast.face.max() > 255  # beyond what 8 bits could carry
    assert (fast.bary[same] - ref.bary[same]).abs().max() < 1e-3
    assert torch.allclose(fast.bary.sum(1), torch.ones(len(fast.bary)), atol=1e-6)


def test_osmesa_matches_reference_at_paper_resolution(require_osmesa, blob_mesh, blob_posed):
    err, iou = _compare(blob_mesh, blob_posed[:1], 256)
    assert err <= MAX_ABS_ERROR and iou >= MIN_IOU, (err, iou)


def test_osmesa_matches_reference_when_mesh_leaves_the_box(require_osmesa, blob, blob_posed):
    """Parts outside the box (x and depth) are clipped alike; nothing spills into other views' tiles."""
    shifted = RenderMesh(blob.vertices + np.array([0.6, 0.2, 0.55], dtype=np.float32), blob.faces)
    err, iou = _compare(shifted, blob_posed[:1], 128)
    assert err <= MAX_ABS_ERROR and iou >= MIN_IOU, (err, iou)


@pytest.mark.skipif(not default_body_path().is_file(), reason="built-in default body not built yet")
def test_osmesa_matches_reference_on_default_body(require_osmesa):
    body = load_body("default")
    canonical = body.pose(canonical_pose()).vertices[0].numpy()
    rng = np.random.default_rng(3)
    poses = np.tile(canonical_pose(), (2, 1)) + 0.3 * rng.standard_normal((2, 72)).astype(np.float32)
    poses[:, :3] = 0.0  # root orientation removed
    posed = body.pose(poses).vertices.numpy()
    err, iou = _compare(RenderMesh(canonical, body.faces), posed, 128)
    assert err <= MAX_ABS_ERROR and iou >= MIN_IOU, (err, iou)


def _facing_square(view_index: int, half: float = 0.3, depth: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """A square facing the camera of a view, as canonical vertices (4) and faces (2)."""
    corners_view = np.array([[-half, -half, depth], [half, -half, depth], [half, half, depth], [-half, half, depth]])
    corners_view[:, 1] -= 0.25  # off-centre in y, so a flipped row order cannot pass
    rot = view_rotation(REFERENCE_VIEWS[view_index])
    return (corners_view @ rot).astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("backend", ["osmesa", "reference"])
def test_projected_point_samples_the_pixel_where_it_is_rasterised(backend, request):
    if backend == "osmesa":
        request.getfixturevalue("require_osmesa")
    """Maps coloured by canonical position, sampled bilinearly at project_points(p), give back p."""
    rng = np.random.default_rng(0)
    res = 64
    for v in range(len(REFERENCE_VIEWS)):
        verts, faces = _facing_square(v)
        maps = render_position_maps(RenderMesh(verts, faces), verts, RenderConfig(resolution=res, backend=backend))
        assert maps.masks[0, (v + 1) % 4].sum() < maps.masks[0, v].sum()  # other views see it slanted
        # random points well inside the square (one pixel away from the silhouette)
        ab = rng.uniform(0.1, 0.9, size=(200, 2))
        pts = verts[0] + ab[:, :1] * (verts[1] - verts[0]) + ab[:, 1:] * (verts[3] - verts[0])
        pts_t = torch.tensor(pts)
        uv = project_points(pts_t, REFERENCE_VIEWS[v]).float()
        sampled = F.grid_sample(maps.maps[:, v], uv[None, None], mode="bilinear", align_corners=False)
        # exact up to the subpixel snapping of vertices (at most 2^-9 pixel per axis)
        pixel = max(REFERENCE_BOX.x_max - REFERENCE_BOX.x_min, REFERENCE_BOX.y_max - REFERENCE_BOX.y_min) / res
        assert (sampled[0, :, 0].T - pts_t.float()).abs().max() < pixel / 2**SUBPIXEL_BITS
        nearest = F.grid_sample(maps.masks[:, v, None].float(), uv[None, None], mode="nearest", align_corners=False)
        assert (nearest == 1).all()
