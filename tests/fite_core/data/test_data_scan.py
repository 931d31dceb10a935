"""Scan npz files: validation on load, and scans built from a mesh file plus a fit."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from fite_core.data import validate
from fite_core.data.fit import Fit
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import Scan, load_scan, load_scan_from_mesh, save_scan, scan_from_mesh
from fite_core.data.validate import MESH_CHECK_PRESETS
from fite_core.errors import InvalidInputError, ShapeError
from tests.fite_core.data.data_fixtures import person_mesh, random_pose, write_fit_json, write_mesh


def _arrays(num_points: int = 400, **changes) -> dict[str, np.ndarray]:
    mesh = person_mesh()
    s = sample_surface(mesh.vertices, mesh.faces, num_points, seed=0)
    out = {
        "pose": random_pose(np.random.default_rng(0)),
        "transl": np.array([0.0, 0.9, 0.1]),
        "scan_v": mesh.vertices,
        "scan_f": mesh.faces,
        "scan_pc": s.points,
        "scan_n": s.normals,
    }
    out.update(changes)
    return out


def _write(tmp_path, **changes):
    path = tmp_path / "scan.npz"
    np.savez(path, **_arrays(**changes))
    return path


def test_round_trip(tmp_path):
    a = _arrays()
    scan = Scan(a["pose"], a["transl"], a["scan_v"], a["scan_f"], a["scan_pc"], a["scan_n"])
    back = load_scan(save_scan(tmp_path / "s.npz", scan))
    np.testing.assert_allclose(back.points, a["scan_pc"], atol=1e-6)
    np.testing.assert_array_equal(back.faces, a["scan_f"])
    assert back.repairs == ()
    with np.load(tmp_path / "s.npz", allow_pickle=False) as data:
        assert sorted(data.files) == sorted(["pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"])


def test_missing_keys(tmp_path):
    path = tmp_path / "s.npz"
    a = _arrays()
    del a["scan_n"]
    np.savez(path, **a)
    with pytest.raises(InvalidInputError, match=r"missing keys \['scan_n'\].*accepted: an npz with keys pose"):
        load_scan(path)


def test_unparsable(tmp_path):
    path = tmp_path / "s.npz"
    path.write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(InvalidInputError, match="cannot be parsed as an npz"):
        load_scan(path)


def test_nan_in_points(tmp_path):
    pc = _arrays()["scan_pc"].copy()
    pc[3, 0] = np.nan
    with pytest.raises(InvalidInputError, match=r"scan_pc contains 1 NaN/Inf"):
        load_scan(_write(tmp_path, scan_pc=pc))


def test_wrong_pose_length(tmp_path):
    with pytest.raises(ShapeError, match="pose has 63 values; accepted: 72 axis-angle values"):
        load_scan(_write(tmp_path, pose=np.zeros(63)))


def test_face_index_out_of_range(tmp_path):
    f = _arrays()["scan_f"].copy()
    f[0, 0] = -1
    with pytest.raises(InvalidInputError, match=r"face index out of range: indices span \[-1,"):
        load_scan(_write(tmp_path, scan_f=f))


def test_scan_in_millimetres(tmp_path):
    a = _arrays()
    with pytest.raises(InvalidInputError, match=r"1700 units tall \(millimetres\?\)"):
        load_scan(_write(tmp_path, scan_v=a["scan_v"] * 1000, scan_pc=a["scan_pc"] * 1000))


def test_points_in_other_units_than_mesh(tmp_path):
    a = _arrays()
    with pytest.raises(InvalidInputError, match="400 of 400 scan_pc points lie outside the mesh's bounding box"):
        load_scan(_write(tmp_path, scan_pc=a["scan_pc"] * 100))


def test_normals_not_unit(tmp_path):
    a = _arrays()
    with pytest.raises(InvalidInputError, match="scan_n normals are not unit length"):
        load_scan(_write(tmp_path, scan_n=a["scan_n"] * 3))


def test_points_normals_count_mismatch(tmp_path):
    a = _arrays()
    with pytest.raises(ShapeError, match=r"scan_pc \(400, 3\) and scan_n \(399, 3\) differ"):
        load_scan(_write(tmp_path, scan_n=a["scan_n"][:-1]))


def test_open_scan_repaired_or_refused(tmp_path):
    a = _arrays()
    path = _write(tmp_path, scan_f=a["scan_f"][1:])
    assert load_scan(path).repairs == ("filled 1 small hole(s)",)
    with pytest.raises(InvalidInputError, match="not watertight"):
        load_scan(path, MESH_CHECK_PRESETS["strict"])
    keep = person_mesh().triangles_center[:, 1] < 0.3
    with pytest.raises(InvalidInputError, match="not watertight.*still not closed"):
        load_scan(_write(tmp_path, scan_f=a["scan_f"][keep]))


def test_object_array_refused(tmp_path):
    path = tmp_path / "s.npz"
    np.savez(path, **_arrays(), betas=np.array([None], dtype=object))
    with pytest.raises(InvalidInputError, match="key 'betas' holds an object array"):
        load_scan(path)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_scan_from_mesh_file_and_fit(tmp_path, suffix):
    mesh = person_mesh()
    pose = random_pose(np.random.default_rng(2))
    mesh_path = write_mesh(tmp_path / f"m{suffix}", mesh.vertices, mesh.faces)
    fit_path = write_fit_json(tmp_path / "fit.json", pose, [0.0, 1.0, 0.0])
    scan = load_scan_from_mesh(mesh_path, fit_path, num_points=1000, seed=5)
    assert scan.points.shape == scan.normals.shape == (1000, 3)
    np.testing.assert_allclose(scan.pose, pose)
    again = load_scan_from_mesh(mesh_path, fit_path, num_points=1000, seed=5)
    np.testing.assert_array_equal(scan.points, again.points)
    # it is a valid scan file once saved
    back = load_scan(save_scan(tmp_path / "s.npz", scan))
    assert back.points.shape == (1000, 3)


def test_scan_from_open_mesh_reports_repair(tmp_path):
    mesh = person_mesh()
    scan = scan_from_mesh(mesh.vertices, mesh.faces[1:], Fit(np.zeros(72), np.zeros(3)), 50)
    assert scan.repairs == ("filled 1 small hole(s)",)


def _big_scan_file(tmp_path, num_points: int = 2_000_000):
    """A valid float32 scan file of ``num_points`` points (a surface sample tiled), as scan files are written."""
    mesh = person_mesh()
    s = sample_surface(mesh.vertices, mesh.faces, 100_000, seed=0)
    reps = -(-num_points // 100_000)
    points = np.tile(s.points.astype(np.float32), (reps, 1))[:num_points]
    normals = np.tile(s.normals.astype(np.float32), (reps, 1))[:num_points]
    scan = Scan(
        random_pose(np.random.default_rng(0)), np.array([0.0, 0.9, 0.1]), mesh.vertices, mesh.faces, points, normals
    )
    return save_scan(tmp_path / "big.npz", scan)


def test_large_scan_load_and_save_memory(tmp_path):
    # A scan file costs about its own size in memory to validate and to write back: points and normals
    # stay float32 and are checked in blocks (no float64 copies, no N x 3 temporaries).
    path = _big_scan_file(tmp_path)
    size = path.stat().st_size
    tracemalloc.start()
    try:
        scan = load_scan(path)
        _, load_peak = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        save_scan(tmp_path / "again.npz", scan)
        _, save_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert load_peak < 1.6 * size, f"load_scan peaked at {load_peak / size:.2f} x the file size"
    assert save_peak < 1.6 * size, f"save_scan (scan held) peaked at {save_peak / size:.2f} x the file size"
    assert scan.points.dtype == scan.normals.dtype == np.float32
    assert scan.points.shape == (2_000_000, 3)
    with np.load(tmp_path / "again.npz") as back:
        np.testing.assert_array_equal(back["scan_pc"], scan.points)
        np.testing.assert_array_equal(back["scan_n"], scan.normals)


def test_blockwise_checks_report_as_whole_array_checks(tmp_path, monkeypatch):
    # Blocks of 7 rows: counts and first indices are those of the whole array.
    monkeypatch.setattr(validate, "CHECK_CHUNK_ROWS", 7)
    a = _arrays(num_points=60)
    pc = a["scan_pc"].astype(np.float32)
    pc[20, 1] = np.nan
    pc[50, 2] = np.inf
    with pytest.raises(InvalidInputError, match=r"scan_pc contains 2 NaN/Inf value\(s\) \(first at index \(20, 1\)\)"):
        load_scan(_write(tmp_path, num_points=60, scan_pc=pc))
    n = a["scan_n"].astype(np.float32)
    n[[15, 16, 44]] *= 2.0
    with pytest.raises(
        InvalidInputError, match=r"3 of 60 scan_n normals are not unit length \(e\.g\. #15 has length 2\)"
    ):
        load_scan(_write(tmp_path, num_points=60, scan_n=n))
    pc = a["scan_pc"].astype(np.float32)
    pc[[6, 7, 59]] += 10.0
    with pytest.raises(InvalidInputError, match="3 of 60 scan_pc points lie outside the mesh's bounding box"):
        load_scan(_write(tmp_path, num_points=60, scan_pc=pc))
    with pytest.raises(InvalidInputError, match=r"contains 1 NaN/Inf value\(s\) \(first at index \(\)\)"):
        validate.check_finite("x", np.array(np.nan))


# ---- a scan validated once: read again after a digest check only --------------------------------


def _normalised(tmp_path):
    """A scan as an upload stores it: validated by load_scan, then written by save_scan."""
    return save_scan(tmp_path / "normalised.npz", load_scan(_write(tmp_path)))


def test_a_validated_scan_reads_as_load_scan_reads_it(tmp_path):
    from fite_core.data.scan import file_sha256, load_validated_scan

    path = _normalised(tmp_path)
    checked, trusted = load_scan(path), load_validated_scan(path, file_sha256(path))
    for name in ("pose", "transl", "vertices", "faces", "points", "normals"):
        a, b = getattr(checked, name), getattr(trusted, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert trusted.repairs == checked.repairs == ()


def test_a_validated_scan_that_changed_is_refused_by_its_digest(tmp_path, monkeypatch):
    from fite_core.data import scan as scan_module
    from fite_core.data.scan import file_sha256, load_validated_scan
    from fite_core.errors import ValidatedFileChangedError

    path = _normalised(tmp_path)
    digest = file_sha256(path)
    calls = []
    monkeypatch.setattr(scan_module, "validate_mesh", lambda *a, **k: calls.append(a))
    load_validated_scan(path, digest)
    assert calls == []  # no validation on this path
    a = _arrays()
    np.savez(path, **{**a, "scan_pc": a["scan_pc"] + 1e-3})
    with pytest.raises(ValidatedFileChangedError, match=r"normalised\.npz: the file's SHA-256 is .* not the valid"):
        load_validated_scan(path, digest)


def test_the_betas_of_a_scan_and_of_a_fit_come_with_the_same_read(tmp_path, monkeypatch):
    from fite_core.data import fit as fit_module
    from fite_core.data import scan as scan_module
    from fite_core.data.fit import load_fit
    from fite_core.data.scan import read_scan_file

    reads = []

    def counting(real):
        def read(path, *args, **kwargs):
            reads.append(str(path))
            return real(path, *args, **kwargs)

        return read

    monkeypatch.setattr(scan_module, "read_npz", counting(scan_module.read_npz))
    monkeypatch.setattr(fit_module, "read_npz", counting(fit_module.read_npz))
    path = _write(tmp_path, betas=np.array([0.5, -0.25]))
    read = read_scan_file(path)
    assert read.betas.tolist() == [0.5, -0.25] and read.scan.points.shape == (400, 3)
    assert load_fit(path).betas.tolist() == [0.5, -0.25]
    assert reads == [str(path)] * 2  # one read each
    assert read_scan_file(_write(tmp_path)).betas is None
    with pytest.raises(InvalidInputError, match="betas has shape"):
        read_scan_file(_write(tmp_path, betas=np.zeros((2, 2))))
