"""The OSMesa fast path: float precision, background, staleness, threads, fork, unavailability."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from fite_core.avatar.render import RenderConfig, RendererUnavailable, RenderMesh, posmap, render_position_maps
from fite_core.avatar.render import osmesa as osm
from fite_core.errors import FiteError

CFG = RenderConfig(resolution=64, backend="osmesa")


def _quad(z: float = 0.0) -> RenderMesh:
    v = np.array([[-0.4, -0.9, z], [0.4, -0.9, z], [0.4, 0.5, z], [-0.4, 0.5, z]], dtype=np.float32)
    return RenderMesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def test_float_values_survive(require_osmesa):
    """Values far outside [0, 1] come back to float32 precision (8-bit read-back or clamping would not)."""
    values = np.array([-123.456789, 0.000123456, 7.25], dtype=np.float32)
    out = render_position_maps(_quad(), np.tile(values, (4, 1)), CFG)
    covered = out.maps[0].permute(0, 2, 3, 1)[out.masks[0]]
    assert covered.shape[0] > 100
    assert np.allclose(covered.numpy(), values, rtol=1e-6, atol=1e-9)
    assert (out.maps[0].permute(0, 2, 3, 1)[~out.masks[0]] == 0).all()  # background 0


def test_new_poses_and_new_meshes_are_not_stale(require_osmesa, blob_mesh, blob_posed):
    """Same mesh, new attributes: new values; another mesh: its own rasterisation."""
    a = render_position_maps(blob_mesh, blob_posed[:1], CFG)
    b = render_position_maps(blob_mesh, blob_posed[1:2], CFG)
    assert (a.masks == b.masks).all()
    assert not np.allclose(a.maps.numpy(), b.maps.numpy())
    batch = render_position_maps(blob_mesh, blob_posed[:2], CFG)
    assert np.array_equal(batch.maps[0].numpy(), a.maps[0].numpy())
    assert np.array_equal(batch.maps[1].numpy(), b.maps[0].numpy())
    quad = _quad()
    q = render_position_maps(quad, quad.vertices, CFG)
    assert q.masks[0].sum() != a.masks[0].sum()
    moved = RenderMesh(blob_mesh.vertices + np.float32(0.05), blob_mesh.faces)
    assert not torch.equal(render_position_maps(moved, blob_posed[:1], CFG).masks, a.masks)


def test_render_from_another_thread(require_osmesa, blob_mesh):
    args = (blob_mesh.vertices, blob_mesh.faces, CFG.views, CFG.box, CFG.resolution)
    main = osm.rasterize_osmesa(*args)
    result: list = []
    t = threading.Thread(target=lambda: result.append(osm.rasterize_osmesa(*args)))
    t.start()
    t.join()
    assert torch.equal(result[0].pixel, main.pixel) and torch.equal(result[0].face, main.face)
    assert torch.equal(result[0].bary, main.bary)


def test_unavailable_osmesa_raises_or_falls_back(monkeypatch, blob_mesh, blob_posed):
    def broken() -> None:
        raise RendererUnavailable("OSError: libOSMesa.so: cannot open shared object file")

    monkeypatch.setattr(osm, "_context", None)
    monkeypatch.setattr(osm, "_context_failure", None)
    monkeypatch.setattr(osm, "_load_gl", broken)
    with pytest.raises(RendererUnavailable, match="libosmesa6") as info:
        render_position_maps(blob_mesh, blob_posed[:1], CFG)
    assert isinstance(info.value, FiteError)
    assert "PyOpenGL==3.1.10" in str(info.value) and "PYOPENGL_PLATFORM=osmesa" in str(info.value)
    monkeypatch.setattr(posmap, "_warned_fallback", False)
    out = render_position_maps(blob_mesh, blob_posed[:1], RenderConfig(resolution=32, backend="auto"))
    assert out.backend == "reference" and out.masks.any()


def test_wrong_pyopengl_platform_is_reported_in_a_fresh_process():
    code = (
        "from fite_core.avatar.render import RendererUnavailable, osmesa_available, resolve_backend\n"
        "assert not osmesa_available()\n"
        "try:\n    resolve_backend('osmesa')\nexcept RendererUnavailable as e:\n    print(e)\n"
    )
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "PYOPENGL_PLATFORM is 'egl'" in out.stdout and "libosmesa6" in out.stdout


_FORK_CHILD = """
import os, sys
import numpy as np
from fite_core.avatar.render import RenderConfig, RendererUnavailable, RenderMesh, render_position_maps
v = np.array([[-0.4, -0.9, 0], [0.4, -0.9, 0], [0.4, 0.5, 0], [-0.4, 0.5, 0]], dtype=np.float32)
mesh = RenderMesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
render_position_maps(mesh, v, RenderConfig(resolution=32, backend="osmesa"))
pid = os.fork()
if pid == 0:
    try:
        render_position_maps(mesh, v, RenderConfig(resolution=32, backend="osmesa"))
        os._exit(3)
    except RendererUnavailable as e:
        os._exit(2 if "fork" in str(e) else 4)
    os._exit(5)
_, status = os.waitpid(pid, 0)
print("child", os.waitstatus_to_exitcode(status))
"""


def test_forked_child_gets_an_error_not_a_hang(require_osmesa):
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", _FORK_CHILD], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "child 2" in out.stdout
