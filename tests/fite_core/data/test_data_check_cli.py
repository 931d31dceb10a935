"""``fite data check``: exit codes, messages and the JSON report for each kind of file."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.data.check import check_file, detect_kind
from fite_core.data.sampling import sample_surface
from tests.fite_core.data.data_fixtures import person_mesh, write_fit_json, write_mesh

runner = CliRunner()
DANCE = "fite_core/data/assets/motions/dance_127f.npz"


def _scan(tmp_path, **changes):
    mesh = person_mesh()
    s = sample_surface(mesh.vertices, mesh.faces, 300, seed=0)
    arrays = dict(
        pose=np.zeros(72),
        transl=np.zeros(3),
        scan_v=mesh.vertices,
        scan_f=mesh.faces,
        scan_pc=s.points,
        scan_n=s.normals,
    )
    arrays.update(changes)
    np.savez(tmp_path / "scan.npz", **arrays)
    return tmp_path / "scan.npz"


def _run(*args):
    return runner.invoke(app, ["data", "check", *map(str, args)])


def test_valid_scan(tmp_path):
    res = _run(_scan(tmp_path))
    assert res.exit_code == 0, res.output
    assert "valid scan" in res.output and "watertight True" in res.output and "points 300" in res.output


def test_invalid_scan_exit_1(tmp_path):
    res = _run(_scan(tmp_path, pose=np.zeros(69)))
    assert res.exit_code == 1
    assert "invalid scan" in res.output
    assert "problem: pose has 69 values" in res.output
    assert "accepted: 72 axis-angle values" in res.output


def test_mesh_repaired_and_strict(tmp_path):
    mesh = person_mesh()
    path = write_mesh(tmp_path / "m.ply", mesh.vertices, mesh.faces[1:])
    res = _run(path)
    assert res.exit_code == 0 and "repaired: filled 1 small hole(s)" in res.output
    res = _run(path, "--no-repair")
    assert res.exit_code == 1 and "not watertight" in res.output


def test_mesh_in_millimetres(tmp_path):
    mesh = person_mesh()
    res = _run(write_mesh(tmp_path / "m.obj", mesh.vertices * 1000, mesh.faces))
    assert res.exit_code == 1 and "millimetres?" in res.output


def test_fit_json_and_npz(tmp_path):
    good = write_fit_json(tmp_path / "f.json", np.zeros(72), [0, 1, 0])
    assert _run(good).exit_code == 0
    bad = write_fit_json(tmp_path / "g.json", np.zeros(70), [0, 1, 0])
    res = _run(bad)
    assert res.exit_code == 1 and "pose has 70 values" in res.output
    np.savez(tmp_path / "f.npz", pose=np.zeros(72), transl=np.zeros(3))
    assert detect_kind(tmp_path / "f.npz") == "fit"
    assert _run(tmp_path / "f.npz").exit_code == 0


def test_pose_sequences(tmp_path):
    res = _run(DANCE)
    assert res.exit_code == 0 and "valid poses" in res.output and "frames 127" in res.output
    assert "fps 60.0" in res.output and "note: kept as is (Y-up" in res.output
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        np.savez(folder / f"{i}.npz", pose=np.zeros(72), transl=np.zeros(3))
    assert _run(folder).exit_code == 0
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as zf:
        zf.writestr("0.npz", b"not an npz")
    res = _run(tmp_path / "s.zip")
    assert res.exit_code == 1 and "0.npz: cannot be parsed as an npz" in res.output


def test_json_report(tmp_path):
    res = _run(DANCE, "--json", "--up-axis", "z")
    assert res.exit_code == 0
    report = json.loads(res.output)
    assert report["valid"] and report["kind"] == "poses" and report["summary"]["frames"] == 127
    assert any("converted to Y-up (Z-up as requested)" in n for n in report["notes"])
    bad = _run(_scan(tmp_path, transl=np.zeros(2)), "--json")
    assert bad.exit_code == 1
    report = json.loads(bad.output)
    assert report["valid"] is False and report["problem"] == "transl has 2 values"
    assert report["accepted"] == "3 values (metres)"


def test_unknown_type_and_missing_file(tmp_path):
    (tmp_path / "x.fbx").write_text("x")
    res = _run(tmp_path / "x.fbx")
    assert res.exit_code == 1 and "unknown file type '.fbx'" in res.output
    assert "accepted: a scan .npz" in res.output and ".ply, .obj" in res.output
    res = _run(tmp_path / "nothing.npz")
    assert res.exit_code == 1 and "file not found" in res.output


def test_npz_of_no_known_layout(tmp_path):
    np.savez(tmp_path / "a.npz", foo=np.zeros(3))
    res = _run(tmp_path / "a.npz")
    assert res.exit_code == 1 and "an npz with keys ['foo']" in res.output


@pytest.mark.parametrize("kind", ["scan", "fit", "poses"])
def test_explicit_kind(tmp_path, kind):
    report = check_file(_scan(tmp_path), kind=kind)
    # a scan npz is also a valid fit; read as a pose sequence it is a single frame
    assert report.valid and report.kind == kind


def test_help():
    res = runner.invoke(app, ["data", "check", "--help"])
    assert res.exit_code == 0 and "--json" in res.output and "exit code 1 when invalid" in res.output
    assert "2 on usage errors" in res.output


def test_body_model_file_gets_a_hint(tmp_path):
    np.savez(tmp_path / "body.npz", v_template=np.zeros((4, 3)), f=np.zeros((4, 3), dtype=np.int32))
    res = _run(tmp_path / "body.npz")
    assert res.exit_code == 1 and "a body model file (inspect it with `fite body info`)" in res.output
