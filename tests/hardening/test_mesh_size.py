"""Meshes are refused by what they declare before they are parsed (fite_core.data.mesh_io.check_declared_size):
a real ten-million-face PLY costs its header to refuse, not gigabytes; truncated PLY bodies and OBJ
files over the face limit are refused by counting, before trimesh reads them."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from fite_core.data.mesh_io import check_declared_size, load_mesh
from fite_core.data.validate import MeshCheckConfig
from fite_core.errors import InvalidInputError, ResourceLimitError
from tests.hardening.corpus import binary_ply, obj_text, ply_header, write_ten_million_face_ply


def test_a_real_ten_million_face_ply_is_refused_from_its_header(tmp_path: Path):
    path = write_ten_million_face_ply(tmp_path / "big.ply")
    assert path.stat().st_size > 150 * 2**20
    tracemalloc.start()
    try:
        with pytest.raises(ResourceLimitError, match="declares 10000000 faces.*at most 5000000 faces"):
            load_mesh(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20, peak  # the header, not the 180 MB file (nor the gigabytes of parsing it)


def tetra() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_a_binary_ply_shorter_than_its_header_says_is_truncated():
    v, f = tetra()
    data = binary_ply(v, f)
    check_declared_size(data, "ply", 100, "t.ply")  # whole: fine
    with pytest.raises(InvalidInputError, match="truncated, its header declares 4 vertices and 4 faces"):
        check_declared_size(data[:-1], "ply", 100, "t.ply")
    # the header alone with the file's size (what load_mesh reads first) decides the same
    head = ply_header(4, 4)
    check_declared_size(head, "ply", 100, "t.ply", file_size=len(data))
    with pytest.raises(InvalidInputError, match="truncated"):
        check_declared_size(head, "ply", 100, "t.ply", file_size=len(data) - 1)


def test_ascii_ply_and_obj_counts():
    ascii_ply = ply_header(4, 4, fmt="ascii") + b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n"
    with pytest.raises(InvalidInputError, match="need at least 8 lines"):
        check_declared_size(ascii_ply, "ply", 100, "a.ply")
    check_declared_size(ascii_ply + b"3 1 2 3\n", "ply", 100, "a.ply")
    v, f = tetra()
    check_declared_size(obj_text(v, f), "obj", 4, "t.obj")
    with pytest.raises(ResourceLimitError, match="declares 4 faces.*at most 3 faces"):
        check_declared_size(obj_text(v, f), "obj", 3, "t.obj")


def test_the_limit_is_the_mesh_check_configs(tmp_path: Path):
    v, f = tetra()
    path = tmp_path / "t.ply"
    path.write_bytes(binary_ply(v * 0.5, f))
    with pytest.raises(ResourceLimitError, match="at most 3 faces"):
        load_mesh(path, MeshCheckConfig(max_faces=3, check_units=False))
    assert load_mesh(path, MeshCheckConfig(check_units=False)).faces.shape == (4, 3)
