"""Small meshes, fits and motions written by the data-format tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

PERSON_SCALE = np.array([0.25, 0.85, 0.15])  # an ellipsoid 0.5 x 1.7 x 0.3 m


def person_mesh(subdivisions: int = 2) -> trimesh.Trimesh:
    """A closed, outward-oriented ellipsoid of a person's size (1.7 m tall)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(mesh.vertices * PERSON_SCALE, mesh.faces, process=False)


def person_box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(0.4, 1.7, 0.3))
    return trimesh.Trimesh(box.vertices, box.faces, process=False)


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    return path


def write_ascii_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}"]
    lines += [f"property float {c}" for c in "xyz"]
    lines += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(repr(float(x)) for x in v) for v in vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in np.asarray(vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def random_pose(rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    return rng.normal(0.0, scale, 72)


def write_fit_json(path: Path, pose, transl) -> Path:
    import json

    path.write_text(json.dumps({"pose": list(map(float, pose)), "transl": list(map(float, transl))}))
    return path
