"""The .glb as three.js reads it (GLTFLoader from the viewer's node_modules, run by node): one mesh, a
morph target per frame with its normals, target names, and an animation clip that shows frame k at
t = k / fps. The viewer's npm packages (``make viewer``, part of ``make install``) and node are needed:
without them this test fails saying so (never skipped)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from fite_core.export import MeshAnimation, write_glb

ROOT = Path(__file__).resolve().parents[3]
THREE = ROOT / "api" / "http" / "viewer" / "node_modules" / "three"
SCRIPT = Path(__file__).with_name("threejs_load.mjs")
FPS = 30.0


def read_with_threejs(path: Path, time_s: float) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.fail("node is not installed (the viewer's build needs Node.js and npm: `make system-deps`)")
    if not (THREE / "examples" / "jsm" / "loaders" / "GLTFLoader.js").is_file():
        pytest.fail(f"three.js is missing at {THREE}: install the viewer's packages with `make viewer`")
    out = subprocess.run(
        [node, str(SCRIPT), str(THREE), str(path), str(time_s)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_threejs_plays_the_frames_of_the_glb(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    frames = 6
    shift = np.linspace(0.0, 0.5, frames)[:, None, None] * np.array([1.0, 0.0, 0.0])
    vertices = (np.asarray(sphere.vertices)[None] * (1.0 + 0.1 * np.arange(frames))[:, None, None] + shift).astype(
        np.float32
    )
    anim = MeshAnimation(vertices, vertices.copy(), np.asarray(sphere.faces), FPS)
    path = write_glb(tmp_path / "sphere.glb", anim)
    for k in (0, 3, 5):
        seen = read_with_threejs(path, k / FPS + 0.25 / FPS)
        assert (seen["vertices"], seen["faces"]) == (len(sphere.vertices), len(sphere.faces))
        assert seen["targets"] == seen["normalTargets"] == seen["names"] == frames
        assert seen["clip"] == "frames" and seen["duration"] == pytest.approx(frames / FPS, abs=1e-5)
        if k == 0:  # target 0 is frame 0 itself: any weights show the base
            np.testing.assert_allclose(seen["vertex0"], vertices[0, 0], atol=1e-6)
        else:
            assert [i for i, _ in seen["active"]] == [k] and seen["active"][0][1] == 1
            np.testing.assert_allclose(seen["vertex0"], vertices[k, 0], atol=1e-6)
