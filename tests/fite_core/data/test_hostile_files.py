"""Hostile input files (issue 12, item 5): each is refused with a typed error saying what is wrong and
what is accepted, never a RecursionError, MemoryError or a silent acceptance.

Every file is generated in the test (a few bytes each)."""

from __future__ import annotations

import io
import re
import zipfile

import igl
import numpy as np
import pytest
import trimesh
from numpy.lib import format as npy_format

from fite_core.body import load_body
from fite_core.data import npz as npz_module
from fite_core.data.check import check_file, detect_kind
from fite_core.data.fit import load_fit, read_fit_betas
from fite_core.data.npz import read_npz
from fite_core.data.poses import builtin_motion, load_pose_sequence, read_frame_zip
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import load_scan
from fite_core.data.validate import NORMALS_FLIPPED
from fite_core.data.zips import escaping_name
from fite_core.errors import InvalidInputError, ResourceLimitError

DEEP = 100_000


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _frame_bytes(seed: int = 0) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, pose=np.random.default_rng(seed).normal(0, 0.2, 72), transl=np.zeros(3))
    return buf.getvalue()


# ------------------------------------------------------------------------ 1. deeply nested JSON


@pytest.mark.parametrize(
    "text",
    [
        "[" * DEEP,  # unterminated: the parser recurses before it finds the end
        '{"pose": ' + "[" * DEEP + "]" * DEEP + ', "transl": [0, 0, 0]}',
        '{"poses": [[0]], "transl": [[0, 0, 0]], "up_axis": ' + "[" * DEEP + "]" * DEEP + "}",
    ],
    ids=["brackets", "in-pose", "in-up-axis"],
)
def test_deeply_nested_json_refused_by_every_reader(tmp_path, text):
    path = tmp_path / "deep.json"
    path.write_text(text)
    for read in (load_fit, read_fit_betas, load_pose_sequence, detect_kind):
        with pytest.raises(InvalidInputError, match=r"JSON nested too deeply.*accepted: .*nested a few levels deep"):
            read(path)
    report = check_file(path)
    assert not report.valid and report.problem.startswith("JSON nested too deeply")


def test_json_nested_just_below_the_parser_limit_is_refused_cleanly(tmp_path):
    # Parsed by json.loads, then walked by the readers (numpy, error messages): still one typed error.
    depth = 990
    nested = "[" * depth + "]" * depth
    path = tmp_path / "deep.json"
    path.write_text(f'{{"pose": {nested}, "transl": [0, 0, 0], "poses": {nested}, "up_axis": {nested}}}')
    for read in (load_fit, load_pose_sequence):
        with pytest.raises(InvalidInputError):
            read(path)
    assert not check_file(path).valid


# -------------------------------------------------------------- 2. npz headers declaring huge shapes


def _forged_npz(path, shape=(100_000, 100_000, 3)) -> None:
    """An npz whose ``pose`` member declares ``shape`` float64 (224 GiB) and holds 16 bytes."""
    header = io.BytesIO()
    npy_format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("pose.npy", header.getvalue() + bytes(16))
        zf.writestr("transl.npy", _npy_bytes(np.zeros(3)))


def test_npz_header_declaring_a_huge_shape_is_refused_before_allocating(tmp_path):
    path = tmp_path / "forged.npz"
    _forged_npz(path)
    message = r"key 'pose' declares shape \(100000, 100000, 3\) of float64 \(223.5 GiB\) but its member holds only 16"
    for read in (load_fit, load_pose_sequence, read_fit_betas, detect_kind):
        with pytest.raises(InvalidInputError, match=message):
            read(path)
    with pytest.raises(InvalidInputError, match="accepted: x, whole arrays as numpy writes them"):
        read_npz(path, "x", keys=())  # refused even when the member is not asked for
    report = check_file(path)
    assert not report.valid and "declares shape (100000, 100000, 3)" in report.problem


def test_npz_array_over_the_size_limit_is_a_resource_limit(tmp_path, monkeypatch):
    path = tmp_path / "big.npz"
    np.savez(path, pose=np.zeros(72), transl=np.zeros(3), blob=np.zeros((64, 1024)))  # 512 KiB, really there
    with pytest.raises(ResourceLimitError, match=r"key 'blob' declares shape \(64, 1024\) of float64 \(512 KiB\)"):
        read_npz(path, "x", max_array_bytes=100_000)
    monkeypatch.setattr(npz_module, "MAX_ARRAY_BYTES", 100_000)  # the module-wide default cap
    with pytest.raises(ResourceLimitError, match=r"over the limit of 97.66 KiB.*arrays of at most 97.66 KiB each"):
        load_fit(path)
    monkeypatch.undo()
    assert load_fit(path).pose.shape == (72,)


def test_npz_raw_member_over_the_size_limit_is_refused(tmp_path):
    # numpy hands back a non-.npy member's raw bytes: held to the same cap (a zip bomb would be one).
    path = tmp_path / "raw.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("pose.npy", _npy_bytes(np.zeros(72)))
        zf.writestr("notes", bytes(1 << 20))
    with pytest.raises(ResourceLimitError, match=r"member 'notes' unpacks to 1 MiB"):
        read_npz(path, "x", max_array_bytes=1 << 16)


def test_pickled_object_array_still_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, pose=np.array([{"a": 1}], dtype=object), transl=np.zeros(3))
    with pytest.raises(InvalidInputError, match="key 'pose' holds an object array"):
        load_fit(path)


# ------------------------------------------------------------------- 3. zip members escaping the folder


@pytest.mark.parametrize(
    ("member", "why"),
    [
        ("../frame_1.npz", "a path leading out of the archive"),
        ("frames/../../frame_1.npz", "a path leading out of the archive"),
        ("/tmp/frame_1.npz", "an absolute path"),
        ("..\\frame_1.npz", "a path leading out of the archive"),
        ("C:/frame_1.npz", "a path with a drive letter"),
    ],
)
def test_zip_of_frames_with_escaping_member_refused(tmp_path, member, why):
    path = tmp_path / "seq.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("frame_0.npz", _frame_bytes(0))
        zf.writestr(member, _frame_bytes(1))
    assert escaping_name(member) is not None
    with pytest.raises(InvalidInputError, match=re.escape(f"member {member!r} is {why}")):
        read_frame_zip(path)
    report = check_file(path)
    assert not report.valid and "not accepted" in report.problem and "no absolute paths" in report.accepted


def test_zip_of_frames_with_plain_names_still_read(tmp_path):
    path = tmp_path / "seq.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("take/frame_0.npz", _frame_bytes(0))
        zf.writestr("take/frame..1.npz", _frame_bytes(1))  # '..' inside a name is not a parent folder
    assert read_frame_zip(path).num_frames == 2


# ------------------------------------------------------------------- 4. incomplete scans read as fits


def test_npz_with_some_scan_keys_is_an_incomplete_scan_not_a_fit(tmp_path):
    path = tmp_path / "partial.npz"
    np.savez(path, pose=np.zeros(72), transl=np.zeros(3), scan_v=np.zeros((4, 3)), scan_f=np.zeros((1, 3), int))
    message = r"looks like an incomplete scan: it has \['scan_v', 'scan_f'\] but lacks \['scan_pc', 'scan_n'\]"
    for read in (detect_kind, load_fit):
        with pytest.raises(InvalidInputError, match=message):
            read(path)
    report = check_file(path)
    assert not report.valid and report.kind == "unknown" and "lacks ['scan_pc', 'scan_n']" in report.problem
    assert "a complete scan npz" in report.accepted
    with pytest.raises(InvalidInputError, match=r"missing keys \['scan_pc', 'scan_n'\]"):
        load_scan(path)
    assert not check_file(path, kind="fit").valid


def test_fit_npz_without_scan_keys_still_a_fit(tmp_path):
    path = tmp_path / "fit.npz"
    np.savez(path, pose=np.zeros(72), transl=np.zeros(3), betas=np.zeros(10))
    assert detect_kind(path) == "fit" and load_fit(path).transl.shape == (3,)


# --------------------------------------------------------------- 5. inward faces with inward normals


def _body_scan(tmp_path, reverse_faces: bool, negate_normals: bool):
    """A synthetic scan of the built-in body in a dance pose (13k vertices, closed, outward), written with
    its faces reversed (facing inward) and/or its normals negated."""
    body = load_body("default")
    pose = builtin_motion("dance").poses[40]
    vertices = body.pose(pose).vertices[0].numpy().astype(np.float64)
    faces = np.asarray(body.faces)
    s = sample_surface(vertices, faces, 3000, seed=0)
    path = tmp_path / "scan.npz"
    np.savez(
        path,
        pose=pose,
        transl=np.zeros(3),
        scan_v=vertices.astype(np.float32),
        scan_f=(faces[:, ::-1] if reverse_faces else faces).astype(np.int32),
        scan_pc=s.points.astype(np.float32),
        scan_n=(-s.normals if negate_normals else s.normals).astype(np.float32),
    )
    return path


def _mean_cosine_with_outward_faces(scan) -> float:
    """Mean dot of the scan's normals with the face normal at the nearest surface point (libigl)."""
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    assert mesh.volume > 0  # the loaded mesh faces outward
    _, triangles, _ = igl.point_mesh_squared_distance(scan.points.astype(np.float64), scan.vertices, scan.faces)
    return float(np.einsum("ij,ij->i", mesh.face_normals[triangles], scan.normals).mean())


def test_inward_scan_loads_with_its_normals_flipped_with_the_faces(tmp_path):
    path = _body_scan(tmp_path, reverse_faces=True, negate_normals=True)
    scan = load_scan(path)
    assert scan.repairs == ("turned inward-facing faces outward", NORMALS_FLIPPED)
    assert "normals flipped with the faces" in NORMALS_FLIPPED
    assert _mean_cosine_with_outward_faces(scan) > 0.9
    with np.load(path) as raw:  # the same points, the file's normals negated
        np.testing.assert_array_equal(scan.points, raw["scan_pc"])
        np.testing.assert_array_equal(scan.normals, -raw["scan_n"])
    report = check_file(path)
    assert report.valid and NORMALS_FLIPPED in report.repairs


def test_outward_normals_of_an_inward_mesh_are_kept(tmp_path):
    scan = load_scan(_body_scan(tmp_path, reverse_faces=True, negate_normals=False))
    assert scan.repairs == ("turned inward-facing faces outward",)
    assert _mean_cosine_with_outward_faces(scan) > 0.9


def test_normals_pointing_into_an_outward_mesh_are_refused(tmp_path):
    path = _body_scan(tmp_path, reverse_faces=False, negate_normals=True)
    message = r"scan_n normals point into the mesh \(mean cosine -0.9\d.*accepted: unit normals pointing out"
    with pytest.raises(InvalidInputError, match=message):
        load_scan(path)
    assert not check_file(path).valid
    assert load_scan(_body_scan(tmp_path, reverse_faces=False, negate_normals=False)).repairs == ()
