"""End to end on the stand-in body: a known pose and shape recovered from a tight-clothing scan (fast
settings, loose tolerances), the files written, cancellation, and the CLI's bad inputs (exit 2)."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.data import load_fit, load_scan, save_mesh_ply
from fite_core.errors import CancelledError, InvalidInputError
from fite_core.jobs import register_config
from fite_core.progress import Progress
from fite_core.register import load_register_scan, prepare_scan, register_scans, write_registration
from fite_core.register.result import RegistrationResult
from tests.fite_core.register.register_fixtures import (
    clothed_scan,
    known_pose,
    posed_mesh,
    shaped_standin,
    small_config,
)

runner = CliRunner()
TRANSL = np.array([0.2, 1.0, -0.3])
BETAS = np.array([0.06, 0.0])


@functools.cache
def _registered() -> tuple[RegistrationResult, object]:
    torch.manual_seed(0)
    body = shaped_standin()
    scan = clothed_scan(body, known_pose(), TRANSL, BETAS, name="posed")
    return register_scans([scan], body, small_config()), scan


def _joints(pose: np.ndarray, transl: np.ndarray, betas: np.ndarray | None) -> np.ndarray:
    body = shaped_standin()
    b = None if betas is None else torch.as_tensor(betas[None])
    out = body.pose(torch.as_tensor(pose[None]), torch.as_tensor(transl[None]), betas=b, dtype=torch.float64)
    return out.joints[0].numpy()


def test_a_known_pose_and_shape_are_recovered():
    result, _ = _registered()
    reg = result.scans[0]
    mpjpe = np.linalg.norm(
        _joints(reg.fit.pose, reg.fit.transl, result.betas) - _joints(known_pose(), TRANSL, BETAS), axis=1
    )
    assert mpjpe.mean() < 0.04, mpjpe.round(3)
    assert result.betas is not None
    body = shaped_standin()
    true_height, mean_height = body.shaped(BETAS).height, body.height
    assert abs(mean_height / true_height - 1) > 0.05  # the mean shape is 6 % off...
    assert abs(body.shaped(result.betas).height / true_height - 1) < 0.02  # ...the fitted one within 2 %
    r = reg.residual
    assert r.outside_fraction < 0.1 and r.scan_to_body_median_mm < 20.0
    assert r.start == "fresh" and result.calibration == "posed"


def test_the_outputs_are_files_the_project_reads(tmp_path):
    result, scan = _registered()
    written = write_registration(result, [scan], shaped_standin(), tmp_path)
    names = {str(p.relative_to(tmp_path)) for p in written}
    assert names == {"posed.fit.json", "train/posed.npz", "body.npz", "registration.json"}
    fit = load_fit(tmp_path / "posed.fit.json")
    assert np.allclose(fit.pose, result.scans[0].fit.pose)
    assert json.loads((tmp_path / "posed.fit.json").read_text())["betas"] == pytest.approx(list(result.betas))
    npz = load_scan(tmp_path / "train" / "posed.npz")
    assert np.allclose(npz.pose, fit.pose, atol=1e-6)
    report = json.loads((tmp_path / "registration.json").read_text())
    assert report["calibration"] == "posed" and report["scans"][0]["name"] == "posed"
    assert report["config"]["preset"] == "fast"


def test_cancellation_stops_the_fit():
    body = shaped_standin()
    scan = clothed_scan(body, known_pose(), TRANSL, None, name="c")
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(CancelledError):
        register_scans([scan], body, small_config(), progress=Progress(cancel_requested=cancel))


def test_register_refuses_bad_inputs():
    body = shaped_standin()
    scan = clothed_scan(body, known_pose(), TRANSL, None, name="a")
    with pytest.raises(InvalidInputError, match="no scans"):
        register_scans([], body, small_config())
    with pytest.raises(InvalidInputError, match="twice"):
        register_scans([scan, scan], body, small_config())
    with pytest.raises(InvalidInputError, match="calibration"):
        register_scans([scan], body, small_config(), calibration="b")
    with pytest.raises(InvalidInputError, match="steps"):
        register_config("fast", steps=0)
    with pytest.raises(InvalidInputError, match="preset"):
        register_config("slow")


def test_a_z_up_millimetre_mesh_reads_as_the_y_up_metre_one(tmp_path):
    body = shaped_standin()
    verts = posed_mesh(body, known_pose(), TRANSL, None)
    z_up_mm = np.column_stack([verts[:, 0], -verts[:, 2], verts[:, 1]]) * 1000.0  # inverse of Z-up -> Y-up
    save_mesh_ply(tmp_path / "zup.ply", z_up_mm, body.faces)
    save_mesh_ply(tmp_path / "yup.ply", verts, body.faces)
    prep = small_config().prep
    a = load_register_scan(tmp_path / "zup.ply", prep, up="z", units="mm")
    b = load_register_scan(tmp_path / "yup.ply", prep)
    assert np.allclose(a.vertices, b.vertices, atol=1e-6)
    with pytest.raises(InvalidInputError, match="--units"):
        load_register_scan(tmp_path / "zup.ply", prep, up="z")  # millimetres read as metres: 1700 m tall


# ---------------------------------------------------------------------------- CLI
def _cli(*args: str):
    return runner.invoke(app, ["register", *args])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--up", "x"], "--up 'x'; accepted: y | z"),
        (["--units", "ft"], "--units 'ft'; accepted: m | cm | mm"),
        (["--preset", "slow"], "unknown register preset"),
        (["--steps", "0"], "steps = 0"),
    ],
)
def test_cli_refuses_bad_options(tmp_path, args, message):
    res = _cli(str(tmp_path / "a.ply"), "--out", str(tmp_path / "out"), *args)
    assert res.exit_code == 2 and message in res.stderr, res.stderr
    assert not (tmp_path / "out").exists()


def test_cli_refuses_bad_scan_files(tmp_path):
    missing = _cli(str(tmp_path / "none.ply"), "--out", str(tmp_path / "out"), "--no-progress")
    assert missing.exit_code == 2 and "file not found" in missing.stderr
    (tmp_path / "a.txt").write_text("hello")
    suffix = _cli(str(tmp_path / "a.txt"), "--out", str(tmp_path / "out"), "--no-progress")
    assert suffix.exit_code == 2 and "unknown scan file type '.txt'" in suffix.stderr
    (tmp_path / "bad.ply").write_bytes(b"not a ply at all")
    garbage = _cli(str(tmp_path / "bad.ply"), "--out", str(tmp_path / "out"), "--no-progress")
    assert garbage.exit_code == 2 and "bad.ply" in garbage.stderr and "Traceback" not in garbage.output
    assert not (tmp_path / "out").exists()


def test_cli_names_the_units_of_a_millimetre_scan(tmp_path):
    body = shaped_standin()
    save_mesh_ply(tmp_path / "mm.ply", posed_mesh(body, known_pose(), TRANSL, None) * 1000.0, body.faces)
    res = _cli(str(tmp_path / "mm.ply"), "--out", str(tmp_path / "out"), "--no-progress", "--preset", "fast")
    assert res.exit_code == 2 and "--units m|cm|mm" in res.stderr, res.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_holes_noise_and_a_floor_do_not_break_it():
    """A point set with four holes of 10 cm radius, 3 mm of noise and a floor plane under it."""
    body = shaped_standin()
    clean = clothed_scan(body, known_pose(), TRANSL, None, name="rough")
    rng = np.random.default_rng(5)
    centres = clean.points[rng.choice(len(clean.points), size=4, replace=False)]
    dist = np.linalg.norm(clean.points[:, None, :] - centres[None], axis=2).min(1)
    seen = dist > 0.1
    points = clean.points[seen] + rng.normal(0.0, 0.003, size=(int(seen.sum()), 3))
    bottom = clean.points[:, 1].min() - 0.003
    floor = np.column_stack([rng.uniform(-1, 1, 1500) + TRANSL[0], np.full(1500, bottom), rng.uniform(-1, 1, 1500)])
    pts = np.vstack([points, floor])
    nrm = np.vstack([clean.normals[seen], np.tile([0.0, 1.0, 0.0], (1500, 1))])
    config = small_config()
    scan = prepare_scan("rough", pts, nrm, config.prep)
    assert scan.floor_points >= 1500 and scan.vertices is None and seen.mean() < 0.95
    result = register_scans([scan], body, config)
    reg = result.scans[0]
    true_joints = _joints(known_pose(), TRANSL, None)
    mpjpe = np.linalg.norm(_joints(reg.fit.pose, reg.fit.transl, result.betas) - true_joints, axis=1)
    assert mpjpe.mean() < 0.06, mpjpe.round(3)


def test_cli_registers_a_mesh_and_writes_what_fite_template_reads(tmp_path):
    """`fite register` end to end on one mesh of the stand-in body (its fitted body.npz as --body)."""
    result, scan = _registered()
    write_registration(result, [scan], shaped_standin(), tmp_path / "first")
    body = shaped_standin()
    save_mesh_ply(tmp_path / "walk.ply", posed_mesh(body, known_pose(), TRANSL, BETAS), body.faces)
    args = ["--out", str(tmp_path / "out"), "--body", str(tmp_path / "first" / "body.npz"), "--preset", "fast"]
    res = _cli(str(tmp_path / "walk.ply"), *args, "--steps", "20", "--no-progress")
    assert res.exit_code == 0, res.output
    assert "1 scans registered to" in res.stdout and "walk: " in res.stdout and "mm outside on average" in res.stdout
    names = {str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out").rglob("*") if p.is_file()}
    assert names == {"walk.fit.json", "train/walk.npz", "body.npz", "registration.json"}
    report = json.loads((tmp_path / "out" / "registration.json").read_text())
    assert [s["name"] for s in report["scans"]] == ["walk"] and report["calibration"] == "walk"
