"""Data-format figures: surface sampling throughput, scan/mesh/motion loading times (medians)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import trimesh

from bench.timing import median_seconds
from fite_core.data.mesh_io import load_mesh, save_mesh_ply
from fite_core.data.poses import builtin_motion
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import Scan, load_scan, save_scan

SUBDIVISIONS = 6  # an icosphere of 81920 faces, scaled to a person's size
NUM_POINTS = 200_000
SCALE = np.array([0.25, 0.85, 0.15])


def run() -> list[dict]:
    sphere = trimesh.creation.icosphere(subdivisions=SUBDIVISIONS)
    v, f = sphere.vertices * SCALE, np.asarray(sphere.faces)
    figures = []
    sec = median_seconds(lambda: sample_surface(v, f, NUM_POINTS, seed=0), repeats=5)
    figures.append(
        {
            "name": "data.sample_surface",
            "value": round(NUM_POINTS / sec / 1e6, 3),
            "unit": "Mpoints/s",
            "faces": len(f),
            "points": NUM_POINTS,
        }
    )
    with tempfile.TemporaryDirectory() as tmp:
        s = sample_surface(v, f, 50_000, seed=0)
        scan_path = save_scan(Path(tmp) / "scan.npz", Scan(np.zeros(72), np.zeros(3), v, f, s.points, s.normals))
        sec = median_seconds(lambda: load_scan(scan_path), repeats=5)
        figures.append(
            {"name": "data.load_scan", "value": round(sec * 1e3, 1), "unit": "ms", "faces": len(f), "points": 50_000}
        )
        mesh_path = save_mesh_ply(Path(tmp) / "mesh.ply", v, f)
        sec = median_seconds(lambda: load_mesh(mesh_path), repeats=5)
        figures.append({"name": "data.load_mesh_ply", "value": round(sec * 1e3, 1), "unit": "ms", "faces": len(f)})
        holed = save_mesh_ply(Path(tmp) / "holed.ply", v, f[1:])
        sec = median_seconds(lambda: load_mesh(holed), repeats=3)
        figures.append(
            {"name": "data.load_mesh_ply_with_repair", "value": round(sec * 1e3, 1), "unit": "ms", "faces": len(f) - 1}
        )
    sec = median_seconds(lambda: builtin_motion("dance"), repeats=5)
    figures.append({"name": "data.load_builtin_dance", "value": round(sec * 1e3, 2), "unit": "ms", "frames": 127})
    return figures
