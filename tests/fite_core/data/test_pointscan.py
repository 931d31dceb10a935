"""Point scans (no faces) made closed meshes: units and axes, the floor, Poisson, trimming."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fite_core.body.loaders import load_body
from fite_core.data.axes import Z_UP_TO_Y_UP
from fite_core.data.pointscan import (
    FloorConfig,
    ReconstructConfig,
    find_floor,
    reconstruct_point_scan,
    to_project_frame,
    trim_unsupported,
)
from fite_core.data.poisson import PoissonConfig
from fite_core.errors import InvalidInputError
from fite_core.progress import CancelledError, Progress
from fite_core.synthetic.capture import CaptureConfig, simulate_capture
from fite_core.template.quality import volumetric_iou

pytestmark = pytest.mark.xdist_group("pointscan")

# small and quick: 60k dense samples, octree depth 7 (~15 mm cells)
QUICK = ReconstructConfig(poisson=PoissonConfig(depth=7, samples_per_node=4.0))
CAPTURE = CaptureConfig(samples=30_000, views=3, noise=0.003, floor=True, seed=3)


@pytest.fixture(scope="module")
def body() -> tuple[np.ndarray, np.ndarray]:
    b = load_body("default")
    return b.vertices, b.faces


@pytest.fixture(scope="module")
def captured(body: tuple[np.ndarray, np.ndarray]):
    return simulate_capture(*body, CAPTURE)


def test_millimetres_z_up_become_metres_y_up() -> None:
    p = np.array([[100.0, 200.0, 1700.0]])
    n = np.array([[0.0, 0.0, 1.0]])
    q, m = to_project_frame(p, n, units="mm", up="z")
    np.testing.assert_allclose(q, [[0.1, 1.7, -0.2]])
    np.testing.assert_allclose(m, [[0.0, 1.0, 0.0]])
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ [0, 0, 1], [0, 1, 0])
    same, _ = to_project_frame(p, n)
    np.testing.assert_array_equal(same, p)
    with pytest.raises(InvalidInputError, match="units 'inch'"):
        to_project_frame(p, n, units="inch")
    with pytest.raises(InvalidInputError, match="up axis 'x'"):
        to_project_frame(p, n, up="x")


def test_the_floor_is_found_under_the_feet_and_the_soles_are_no_floor(body, captured) -> None:
    plane = find_floor(captured.points, captured.normals)
    assert plane is not None
    assert plane.normal[1] > np.cos(np.deg2rad(2.0))
    assert plane.offset == pytest.approx(body[0][:, 1].min() - 0.002, abs=0.003)
    assert plane.inliers >= 0.9 * captured.num_floor
    bare = simulate_capture(*body, CaptureConfig(samples=60_000, floor=False, seed=3))
    assert find_floor(bare.points, bare.normals) is None  # flat, low soles face down
    assert find_floor(captured.points, captured.normals, FloorConfig(enabled=False)) is None


def test_a_tilted_floor_within_the_limit_is_found_and_a_wall_is_not(captured) -> None:
    tilt = np.deg2rad(8.0)
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    plane = find_floor(captured.points @ rot.T, captured.normals @ rot.T)
    assert plane is not None
    assert np.degrees(np.arccos(plane.normal[1])) == pytest.approx(8.0, abs=1.0)
    side = np.deg2rad(60.0)
    rot = np.array([[1, 0, 0], [0, np.cos(side), -np.sin(side)], [0, np.sin(side), np.cos(side)]])
    assert find_floor(captured.points @ rot.T, captured.normals @ rot.T) is None


def test_a_partial_noisy_scan_on_a_floor_becomes_the_closed_body(body, captured) -> None:
    from fite_core.data.fit import Fit
    from fite_core.data.scan import scan_from_points

    events = []
    fit = Fit(pose=np.zeros(72), transl=np.zeros(3))
    scan = scan_from_points(
        captured.points, captured.normals, fit, num_points=2000, config=QUICK, progress=Progress(events.append)
    )
    assert scan.points.shape == (2000, 3)
    assert scan.repairs[0].startswith("removed a floor plane")
    assert any("screened Poisson" in r for r in scan.repairs)
    assert any("onto it" in r for r in scan.repairs)  # the unseen soles rest on the floor
    floor_height = body[0][:, 1].min() - 0.002
    assert scan.vertices[:, 1].min() > floor_height - 0.004  # nothing reaches through the floor
    interpolated = [r for r in scan.repairs if "interpolated" in r]
    assert interpolated and float(interpolated[0].split("%")[0]) < 5.0
    iou = volumetric_iou(scan.vertices, scan.faces, *body, num_points=50_000)
    assert iou.iou > 0.92, iou
    assert [e.step for e in events if e.stage == "intake.reconstruct"][-1] == 3


def test_a_piece_no_point_supports_is_trimmed_whole() -> None:
    import trimesh

    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    b.apply_translation((3.0, 0.0, 0.0))
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    points = trimesh.sample.sample_surface(a, 5000, seed=0)[0]
    out = trim_unsupported(v, f, points, support_distance=0.05, min_piece_support=0.5)
    assert out.dropped_pieces == 1
    assert out.dropped_area == pytest.approx(6 * 0.25)
    assert len(out.faces) == len(a.faces)
    np.testing.assert_allclose(np.sort(out.vertices, 0), np.sort(a.vertices, 0))
    assert out.interpolated_fraction == 0.0


def test_a_scan_that_sees_too_little_is_refused_and_says_why(body) -> None:
    one = simulate_capture(*body, CaptureConfig(samples=60_000, views=1, floor=False, seed=1))
    cfg = ReconstructConfig(poisson=QUICK.poisson, max_interpolated=0.02)
    with pytest.raises(InvalidInputError, match="farther than 20 mm from every point") as err:
        reconstruct_point_scan(one.points, one.normals, cfg)
    assert "covers at least 98%" in str(err.value)
    with pytest.raises(InvalidInputError, match="999 points"):
        reconstruct_point_scan(one.points[:999], one.normals[:999], cfg)


def test_reconstruction_can_be_cancelled(captured) -> None:
    with pytest.raises(CancelledError):
        reconstruct_point_scan(
            captured.points, captured.normals, QUICK, progress=Progress(cancel_requested=lambda: True)
        )


def test_more_cameras_see_more_and_captures_repeat(body) -> None:
    small = dict(samples=20_000, floor=False)
    fractions = [simulate_capture(*body, CaptureConfig(views=k, **small)).seen_fraction for k in (1, 3, 6)]
    assert fractions[0] < 0.6 < fractions[1] < fractions[2]
    a = simulate_capture(*body, CaptureConfig(views=3, seed=5, **small))
    b = simulate_capture(*body, CaptureConfig(views=3, seed=5, **small))
    np.testing.assert_array_equal(a.points, b.points)
    with pytest.raises(InvalidInputError, match="noise"):
        CaptureConfig(noise=0.5)


def test_fite_data_reconstruct_meshes_a_millimetre_z_up_scan(tmp_path, body, captured) -> None:
    from typer.testing import CliRunner

    from fite_core.cli.main import app
    from fite_core.data.mesh_io import load_mesh, save_points_ply

    to_z_up = Z_UP_TO_Y_UP.T  # inverse of Z_UP_TO_Y_UP: Y up -> Z up
    src = tmp_path / "scan_mm_zup.ply"
    save_points_ply(src, 1000.0 * captured.points @ to_z_up.T, captured.normals @ to_z_up.T)
    out = tmp_path / "mesh.ply"
    args = ["data", "reconstruct", str(src), str(out), "--units", "mm", "--up", "z", "--depth", "7", "--no-progress"]
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["floor"] is not None and report["points"] == len(captured.points)
    mesh = load_mesh(out)  # closed, metres, Y up: the project's own loader accepts it
    assert volumetric_iou(mesh.vertices, mesh.faces, *body, num_points=50_000).iou > 0.9


def test_fite_data_reconstruct_refuses_a_mesh_file_and_a_bad_unit(tmp_path, body) -> None:
    from typer.testing import CliRunner

    from fite_core.cli.main import app
    from fite_core.data.mesh_io import save_mesh_ply

    mesh = save_mesh_ply(tmp_path / "mesh.ply", *body)
    result = CliRunner().invoke(app, ["data", "reconstruct", str(mesh), str(tmp_path / "out.ply"), "--no-progress"])
    assert result.exit_code == 2
    assert "accepted" in result.output and not (tmp_path / "out.ply").exists()
    result = CliRunner().invoke(app, ["data", "reconstruct", str(mesh), str(tmp_path / "o.ply"), "--units", "inch"])
    assert result.exit_code == 2 and "inch" in result.output
