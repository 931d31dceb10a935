"""Public API: layout, checks, backends."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite_core.avatar.render import RenderConfig, RenderMesh, render_position_maps
from fite_core.errors import InvalidInputError, ShapeError

REF = RenderConfig(resolution=32, backend="reference")


def test_output_layout(blob_mesh, blob_posed):
    out = render_position_maps(blob_mesh, torch.tensor(blob_posed), REF)
    assert out.maps.shape == (3, 4, 3, 32, 32) and out.maps.dtype == torch.float32
    assert out.masks.shape == (3, 4, 32, 32) and out.masks.dtype == torch.bool
    one = render_position_maps(blob_mesh, blob_posed[0], REF)  # V x 3: a batch of one
    assert one.maps.shape == (1, 4, 3, 32, 32)
    assert torch.equal(one.maps[0], out.maps[0])
    # the head (top rows) is above the feet (bottom rows) in posed y, in every view
    ys = out.maps[0, :, 1]
    for v in range(4):
        rows = out.masks[0, v].any(1).nonzero().flatten()
        top, bottom = rows.min(), rows.max()
        assert ys[v, top][out.masks[0, v, top]].mean() > ys[v, bottom][out.masks[0, v, bottom]].mean()


def test_posed_positions_are_detached(blob_mesh, blob_posed):
    posed = torch.tensor(blob_posed[:1], requires_grad=True)
    out = render_position_maps(blob_mesh, posed, REF)
    assert not out.maps.requires_grad


def test_bad_inputs_have_clear_errors(blob_mesh, blob_posed):
    with pytest.raises(ShapeError, match=r"\(1, 10, 3\).*B x \d+ x 3"):
        render_position_maps(blob_mesh, np.zeros((1, 10, 3)), REF)
    bad = blob_posed[:1].copy()
    bad[0, 5, 1] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        render_position_maps(blob_mesh, bad, REF)
    with pytest.raises(ShapeError, match="faces"):
        RenderMesh(np.zeros((4, 3)), np.zeros((2, 4), dtype=int))
    with pytest.raises(InvalidInputError, match=r"face indices span \[0, 9\]"):
        RenderMesh(np.zeros((4, 3)), np.array([[0, 1, 9]]))
    with pytest.raises(InvalidInputError, match="integer"):
        RenderMesh(np.zeros((4, 3)), np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ShapeError, match="vertices"):
        RenderMesh(np.zeros((4, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidInputError, match="RenderMesh"):
        render_position_maps((np.zeros((4, 3)), np.array([[0, 1, 2]])), np.zeros((4, 3)), REF)


def test_fingerprint_is_stable_and_content_based(blob):
    a = RenderMesh(blob.vertices, blob.faces)
    b = RenderMesh(blob.vertices.copy(), torch.tensor(blob.faces))
    assert a.fingerprint() == b.fingerprint()
    c = RenderMesh(blob.vertices + 1e-3, blob.faces)
    assert c.fingerprint() != a.fingerprint()


def test_empty_view_is_all_background():
    far = np.array([[5.0, 5.0, 0.0], [6.0, 5.0, 0.0], [5.0, 6.0, 0.0]], dtype=np.float32)
    out = render_position_maps(RenderMesh(far, np.array([[0, 1, 2]])), far, REF)
    assert not out.masks.any() and (out.maps == 0).all()
