"""Reading PLY/OBJ meshes (one typed error per bad input) and writing PLY points/meshes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite_core.data.mesh_io import (
    load_mesh,
    load_points_ply,
    points_ply_bytes,
    save_mesh_ply,
    save_points_ply,
)
from fite_core.data.validate import MESH_CHECK_PRESETS
from fite_core.errors import InvalidInputError, ResourceLimitError
from tests.fite_core.data.data_fixtures import (
    person_box,
    person_mesh,
    write_ascii_ply,
    write_mesh,
    write_obj,
)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_reads_closed_mesh(tmp_path, suffix):
    mesh = person_mesh()
    path = write_mesh(tmp_path / f"m{suffix}", mesh.vertices, mesh.faces)
    loaded = load_mesh(path)
    assert loaded.watertight and loaded.repairs == ()
    assert loaded.faces.shape == mesh.faces.shape
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    assert loaded.size == pytest.approx(1.7, abs=1e-3)


def test_unparsable_ply(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"this is not a mesh")
    with pytest.raises(InvalidInputError, match=r"cannot be parsed as PLY.*accepted: a triangle mesh as \.ply"):
        load_mesh(path)


def test_unparsable_binary_obj(tmp_path):
    path = tmp_path / "bad.obj"
    path.write_bytes(b"\x00\x01\xff\xfe garbage")
    with pytest.raises(InvalidInputError, match="cannot be parsed as OBJ: binary data"):
        load_mesh(path)


def test_truncated_ply(tmp_path):
    path = tmp_path / "short.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n")
    with pytest.raises(InvalidInputError, match="cannot be parsed as PLY"):
        load_mesh(path)


def test_unknown_suffix_lists_accepted(tmp_path):
    path = tmp_path / "m.stl"
    path.write_bytes(b"solid")
    with pytest.raises(InvalidInputError, match=r"unknown mesh file type '\.stl'.*accepted: \.ply, \.obj"):
        load_mesh(path)


def test_missing_file(tmp_path):
    with pytest.raises(InvalidInputError, match="file not found"):
        load_mesh(tmp_path / "none.ply")


@pytest.mark.parametrize("writer", [write_ascii_ply, write_obj])
def test_nan_vertex(tmp_path, writer):
    mesh = person_mesh()
    v = mesh.vertices.copy()
    v[5, 1] = np.nan
    path = writer(tmp_path / ("m.ply" if writer is write_ascii_ply else "m.obj"), v, mesh.faces)
    with pytest.raises(InvalidInputError, match=r"vertices contains 1 NaN/Inf value\(s\) \(first at index \(5, 1\)\)"):
        load_mesh(path)


def test_inf_vertex(tmp_path):
    mesh = person_mesh()
    v = mesh.vertices.copy()
    v[0, 0] = np.inf
    with pytest.raises(InvalidInputError, match="NaN/Inf.*accepted: finite numbers only"):
        load_mesh(write_ascii_ply(tmp_path / "m.ply", v, mesh.faces))


def test_face_index_out_of_range_ply(tmp_path):
    mesh = person_mesh()
    f = mesh.faces.copy()
    f[3, 2] = len(mesh.vertices) + 7
    path = write_ascii_ply(tmp_path / "m.ply", mesh.vertices, f)
    with pytest.raises(InvalidInputError, match=r"face index out of range.*accepted: F x 3 integer vertex indices in"):
        load_mesh(path)


def test_face_index_out_of_range_obj(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(InvalidInputError, match="face index out of range"):
        load_mesh(path)


def test_empty_obj(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text("# nothing here\n")
    with pytest.raises(InvalidInputError, match="no vertices found: the file is empty"):
        load_mesh(path)


def test_point_cloud_has_no_faces(tmp_path):
    path = tmp_path / "pc.ply"
    save_points_ply(path, np.random.default_rng(0).random((20, 3)), np.tile([0.0, 0.0, 1.0], (20, 1)))
    with pytest.raises(InvalidInputError, match=r"the mesh has no faces \(empty, or a point set\)"):
        load_mesh(path)


def test_all_faces_degenerate(tmp_path):
    # Every triangle is a line: three vertices on one axis.
    v = np.array([[0.0, 0.0, 0.0], [0.0, 0.8, 0.0], [0.0, 1.7, 0.0], [0.0, 1.2, 0.0]])
    f = np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 1, 3]])
    with pytest.raises(InvalidInputError, match="degenerate: all 4 faces have zero area"):
        load_mesh(write_ascii_ply(tmp_path / "m.ply", v, f))


def test_zero_area_collapsed_mesh(tmp_path):
    mesh = person_mesh()
    v = np.zeros_like(mesh.vertices)
    with pytest.raises(InvalidInputError, match="degenerate"):
        load_mesh(write_ascii_ply(tmp_path / "m.ply", v, mesh.faces))


@pytest.mark.parametrize(
    ("scale", "hint"),
    [
        (1000.0, r"1700 units tall \(millimetres\?\)"),
        (100.0, r"170 units tall \(centimetres\?\)"),
        (0.01, "units tall"),
    ],
)
def test_wrong_units(tmp_path, scale, hint):
    mesh = person_mesh()
    path = write_mesh(tmp_path / "m.ply", mesh.vertices * scale, mesh.faces)
    with pytest.raises(InvalidInputError, match=hint + r".*accepted: metres: a person 0.5-2.5 m tall"):
        load_mesh(path)


def test_units_check_can_be_off(tmp_path):
    mesh = person_mesh()
    path = write_mesh(tmp_path / "m.ply", mesh.vertices * 1000.0, mesh.faces)
    assert load_mesh(path, MESH_CHECK_PRESETS["any-mesh"]).faces.shape[0] == len(mesh.faces)


def test_open_mesh_with_large_hole_is_refused(tmp_path):
    mesh = person_mesh()
    keep = mesh.triangles_center[:, 1] < 0.4  # cut away the top: one large hole
    path = write_mesh(tmp_path / "open.ply", mesh.vertices, mesh.faces[keep])
    with pytest.raises(InvalidInputError, match=r"not watertight: \d+ boundary \(hole\) edges.*still not closed"):
        load_mesh(path)


def test_open_mesh_without_repair(tmp_path):
    mesh = person_mesh()
    path = write_mesh(tmp_path / "open.ply", mesh.vertices, mesh.faces[1:])
    with pytest.raises(InvalidInputError, match=r"not watertight: 3 boundary \(hole\) edges.*\(repair is off\)"):
        load_mesh(path, MESH_CHECK_PRESETS["strict"])


def test_small_hole_is_repaired_and_reported(tmp_path):
    mesh = person_mesh()
    path = write_mesh(tmp_path / "open.ply", mesh.vertices, mesh.faces[1:])
    loaded = load_mesh(path)
    assert loaded.watertight
    assert loaded.repairs == ("filled 1 small hole(s)",)
    assert trimesh.Trimesh(loaded.vertices, loaded.faces, process=False).is_watertight


def test_triangle_soup_obj_is_merged(tmp_path):
    box = person_box()
    soup_v = box.vertices[box.faces.reshape(-1)]
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    loaded = load_mesh(write_obj(tmp_path / "soup.obj", soup_v, soup_f))
    assert loaded.watertight
    assert loaded.repairs == (f"merged {len(soup_v) - 8} duplicate vertices",)
    assert len(loaded.vertices) == 8


def test_too_many_faces(tmp_path):
    from fite_core.data.validate import MeshCheckConfig

    mesh = person_mesh()
    path = write_mesh(tmp_path / "m.ply", mesh.vertices, mesh.faces)
    with pytest.raises(ResourceLimitError, match="at most 100 faces"):
        load_mesh(path, MeshCheckConfig(max_faces=100))


def test_points_ply_round_trip_and_layout(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3))
    nrm = rng.normal(size=(50, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    path = save_points_ply(tmp_path / "f.ply", pts, nrm)
    data = path.read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")]
    assert b"format binary_little_endian 1.0" in header
    assert b"element vertex 50" in header
    assert header.count(b"property float") == 6
    body = np.frombuffer(data[len(header) :], dtype="<f4").reshape(50, 6)
    np.testing.assert_array_equal(body[:, :3], pts.astype("<f4"))
    np.testing.assert_array_equal(body[:, 3:], nrm.astype("<f4"))
    assert points_ply_bytes(pts, nrm) == data
    back = load_points_ply(path)
    np.testing.assert_allclose(back.points, pts, atol=1e-6)
    np.testing.assert_allclose(back.normals, nrm, atol=1e-6)
    # trimesh reads the same file as 50 points
    assert len(trimesh.load(path, process=False).vertices) == 50


def test_points_ply_refuses_non_unit_normals(tmp_path):
    path = save_points_ply(tmp_path / "f.ply", np.zeros((4, 3)), np.full((4, 3), 2.0))
    with pytest.raises(InvalidInputError, match="4 of 4 normals are not unit length"):
        load_points_ply(path)


def test_mesh_ply_round_trip(tmp_path):
    mesh = person_mesh()
    path = save_mesh_ply(tmp_path / "m.ply", mesh.vertices, mesh.faces)
    loaded = load_mesh(path)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)


def test_points_ply_ascii_and_malformed(tmp_path):
    path = tmp_path / "a.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 2\n" + "".join(
        f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")
    )
    path.write_text(header + "end_header\n0 0 0 0 0 1\n1 2 3 1 0 0\n")
    cloud = load_points_ply(path)
    np.testing.assert_allclose(cloud.points, [[0, 0, 0], [1, 2, 3]])
    np.testing.assert_allclose(cloud.normals, [[0, 0, 1], [1, 0, 0]])
    path.write_text(header + "end_header\n0 0 0 0 0 1\n")
    with pytest.raises(InvalidInputError, match="truncated"):
        load_points_ply(path)
    path.write_text(header.replace("vertex 2", "vertex two") + "end_header\n")
    with pytest.raises(InvalidInputError, match="malformed PLY header line 'element vertex two'"):
        load_points_ply(path)
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
    with pytest.raises(InvalidInputError, match=r"vertex properties are \['x'\]; accepted: a PLY point cloud"):
        load_points_ply(path)
