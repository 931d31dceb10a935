"""End to end: the written data set (files, split, scans, manifest), determinism, bad input, CLI."""

import json
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from fite_core.body import canonical_pose, load_body
from fite_core.cli.main import app
from fite_core.data.mesh_io import load_mesh
from fite_core.data.scan import load_scan
from fite_core.errors import InvalidInputError, ResourceLimitError
from fite_core.synthetic import SynthConfig, generate
from fite_core.synthetic.extract import section_loops
from fite_core.synthetic.garment import pose_outfit, pose_outfit_reference
from fite_core.synthetic.poses import load_motion, spread_frames
from tests.fite_core.synthetic.synth_fixtures import built, default_body, standin

FRAMES = 4
OUTFITS = ("tight", "skirt", "dress")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    result = generate(out, ",".join(OUTFITS), frames=FRAMES, seed=0, body=default_body(), config="test")
    return out, result


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_interleaved_split(dataset):
    out, result = dataset
    assert [o.name for o in result.outfits] == list(OUTFITS)
    for o in result.outfits:
        d = out / o.name
        assert sorted(p.name for p in (d / "train").iterdir()) == ["frame_0000.npz", "frame_0002.npz"]
        assert sorted(p.name for p in (d / "test").iterdir()) == ["frame_0001.npz", "frame_0003.npz"]
        assert (d / "gt_canonical.ply").is_file() and (d / "body.npz").is_file()
        manifest = json.loads((d / "manifest.json").read_text())
        assert manifest["outfit"] == o.name and manifest["seed"] == 0
        frames = manifest["frames"]
        motion_frames = [f["motion_frame"] for f in frames]
        assert motion_frames == spread_frames(FRAMES, load_motion().num_frames).tolist()
        assert [f["split"] for f in frames] == ["train", "test", "train", "test"]
        # every test frame lies between two training frames of the motion (or after the last one)
        train = [f["motion_frame"] for f in frames if f["split"] == "train"]
        for f in frames:
            if f["split"] == "test" and f["index"] + 1 < len(frames):
                assert train[f["index"] // 2] < f["motion_frame"] < train[f["index"] // 2 + 1]
        assert manifest["split"]["train"] == ["train/frame_0000.npz", "train/frame_0002.npz"]
        assert manifest["canonical_pose"][5] == pytest.approx(np.radians(15.0))
        assert manifest["body"]["fingerprint"] == default_body().fingerprint()
        assert manifest["config"]["preset"] == "test" and manifest["points_per_scan"] == 2000
        assert manifest["parameters"]["name"] == o.name
        assert manifest["canonical_mesh"]["faces"] == o.canonical_faces


def test_every_scan_is_closed_with_equal_sample_counts(dataset):
    out, _ = dataset
    motion = load_motion()
    counts = set()
    for path in sorted(out.rglob("frame_*.npz")):
        scan = load_scan(path)
        tm = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, path
        counts.add(scan.points.shape[0])
        np.testing.assert_allclose(np.linalg.norm(scan.normals, axis=1), 1.0, atol=1e-5)
        on_surface = igl.point_mesh_squared_distance(scan.points, scan.vertices, scan.faces)[0]
        assert np.sqrt(on_surface).max() < 1e-5
        k = int(path.stem.split("_")[1])
        frame = spread_frames(FRAMES, motion.num_frames)[k]
        np.testing.assert_allclose(scan.transl, motion.transl[frame], atol=1e-6)
        joints = canonical_pose() if k == 0 else motion.poses[frame]  # frame 0: the calibration scan
        assert 0 < np.abs(scan.pose[3:] - joints[3:]).max() < 0.2  # perturbed, but slightly
        np.testing.assert_array_equal(scan.pose[:3], motion.poses[frame][:3].astype(np.float32))
    assert counts == {SynthConfig.from_preset("test").points_per_scan}


def test_artefacts_load_with_the_project_readers(dataset):
    out, _ = dataset
    for name in OUTFITS:
        mesh = load_mesh(out / name / "gt_canonical.ply")
        assert mesh.watertight and not mesh.repairs
        _, _, outfits = built("default", "test")
        np.testing.assert_allclose(mesh.vertices, outfits[name].vertices, atol=1e-6)
        body = load_body(out / name / "body.npz")
        assert body.fingerprint() == default_body().fingerprint()


def test_posed_tight_stays_on_the_posed_body(dataset):
    out, _ = dataset
    body = default_body()
    for path in sorted((out / "tight").rglob("frame_*.npz")):
        scan = load_scan(path)
        posed_body = body.pose(scan.pose, scan.transl).vertices[0].numpy().astype(np.float64)
        d = np.sqrt(igl.point_mesh_squared_distance(scan.vertices, posed_body, body.faces)[0])
        assert np.percentile(d, 99) < 0.02 and d.max() < 0.05, path


def test_posed_dress_does_not_tear_or_explode(dataset):
    out, _ = dataset
    _, _, outfits = built("default", "test")
    co = outfits["dress"]
    e = np.concatenate([co.faces[:, [0, 1]], co.faces[:, [1, 2]], co.faces[:, [2, 0]]])
    for path in sorted((out / "dress").rglob("frame_*.npz")):
        scan = load_scan(path)
        length = np.linalg.norm(scan.vertices[e[:, 0]] - scan.vertices[e[:, 1]], axis=1)
        assert length.max() < 0.2, path  # test preset cells are 2.4 cm; no edge pulled across the body
        extent = np.ptp(scan.vertices, axis=0)
        assert extent.max() < 2.2, path


def test_posing_fast_matches_reference_and_is_identity_at_canonical():
    canon, _, outfits = built("default", "test")
    co = outfits["skirt"]
    rng = np.random.default_rng(5)
    motion = load_motion()
    pose = motion.poses[40] + 0.03 * rng.standard_normal(72)
    fast = pose_outfit(co, canon, pose, motion.transl[40])
    np.testing.assert_allclose(fast, pose_outfit_reference(co, canon, pose, motion.transl[40]), atol=1e-10)
    same = pose_outfit(co, canon, canon.pose, np.zeros(3))
    np.testing.assert_allclose(same, co.vertices, atol=1e-10)


def test_same_seed_same_bytes_other_seed_other_poses(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    generate(again, ",".join(OUTFITS), frames=FRAMES, seed=0, body=default_body(), config="test")
    first, second = _files(out), _files(again)
    assert first.keys() == second.keys() and len(first) == 3 * (FRAMES + 4)  # + body, gt mesh, gt frames, manifest
    assert all(first[k] == second[k] for k in first)
    # an outfit does not depend on the others built with it
    alone = tmp_path / "alone"
    generate(alone, "tight", frames=FRAMES, seed=0, body=default_body(), config="test")
    assert all(v == first[f"tight/{k}"] for k, v in _files(alone / "tight").items() if k != "manifest.json")
    other = tmp_path / "other"
    generate(other, "tight", frames=FRAMES, seed=1, body=default_body(), config="test")
    a, b = load_scan(out / "tight/test/frame_0001.npz"), load_scan(other / "tight/test/frame_0001.npz")
    assert not np.allclose(a.pose, b.pose) and not np.allclose(a.points, b.points)


def test_frame_0_is_a_calibration_scan_in_the_canonical_pose(dataset, tmp_path):
    out, _ = dataset
    manifest = json.loads((out / "dress" / "manifest.json").read_text())
    assert [f["joints"] for f in manifest["frames"]] == ["canonical pose"] + ["motion"] * (FRAMES - 1)
    canonical = np.asarray(manifest["canonical_pose"])
    first = load_scan(out / "dress/train/frame_0000.npz")
    # joints 1..23: the canonical pose plus the usual noise (0.03 rad); root and translation: the motion's
    assert np.abs(first.pose[3:] - canonical[3:]).max() < 0.2
    motion = load_motion()
    np.testing.assert_allclose(first.pose[:3], motion.poses[0, :3], atol=1e-6)
    np.testing.assert_allclose(first.transl, motion.transl[0], atol=1e-6)
    # Eq. 7 picks it, and there the ground truth is close to gt_canonical.ply (no hem swing)
    from fite_core.template.extract import template_pose_index

    train = [load_scan(out / "dress" / f) for f in manifest["split"]["train"]]
    assert template_pose_index(np.stack([s.pose for s in train])) == 0
    gt_frames = np.load(out / "dress" / "gt_canonical_frames.npz")
    canon_mesh = load_mesh(out / "dress" / "gt_canonical.ply")
    assert np.abs(gt_frames["vertices"][0] - canon_mesh.vertices).max() < 0.01
    # without it, frame 0 is the motion's, and every other frame is unchanged
    plain = tmp_path / "plain"
    config = SynthConfig.from_preset("test", rest_frame=False)
    generate(plain, "dress", frames=FRAMES, seed=0, body=default_body(), config=config)
    np.testing.assert_allclose(load_scan(plain / "dress/train/frame_0000.npz").pose[3:], motion.poses[0, 3:], atol=0.2)
    assert (plain / "dress/test/frame_0001.npz").read_bytes() == (out / "dress/test/frame_0001.npz").read_bytes()


def test_a_shorter_rerun_leaves_no_stale_frames(tmp_path):
    generate(tmp_path, "tight", frames=4, seed=0, body=default_body(), config="test")
    generate(tmp_path, "tight", frames=2, seed=0, body=default_body(), config="test")
    names = sorted(str(p.relative_to(tmp_path / "tight")) for p in (tmp_path / "tight").rglob("frame_*.npz"))
    assert names == ["test/frame_0001.npz", "train/frame_0000.npz"]


def test_a_body_model_file_can_be_dressed(tmp_path):
    path = standin().save(tmp_path / "standin.npz")
    result = generate(tmp_path / "out", "dress", frames=2, seed=0, body=path, config="test")
    mesh = load_mesh(result.outfits[0].directory / "gt_canonical.ply")
    canon, _, _ = built("standin", "test")
    y = float(np.mean([canon.joint(n)[1] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle")]))
    assert section_loops(mesh.vertices, mesh.faces, y) == 1


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (
            {"outfits": "tight,pants"},
            "unknown outfit 'pants'; accepted: a comma-separated list of outfit names out of tight, skirt, dress",
        ),
        ({"outfits": ""}, "no outfit named"),
        ({"frames": 1}, "frames = 1; accepted: 2 to 127 frames"),
        ({"frames": 0}, "frames = 0"),
        ({"frames": 500}, "at most the 127 frames"),
        ({"frames": 2.5}, "an integer number of frames"),
        ({"seed": -1}, "seed = -1; accepted: a non-negative integer"),
        ({"config": "huge"}, "unknown synth preset 'huge'; accepted: one of default, test"),
        ({"body": "/nonexistent/body.npz"}, "does not exist"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(tmp_path, kwargs, message):
    args = {"outfits": "tight", "frames": 2, "seed": 0, "body": default_body(), "config": "test"} | kwargs
    with pytest.raises(InvalidInputError) as err:
        generate(tmp_path, **args)
    assert message in str(err.value)
    assert not any(tmp_path.iterdir())  # nothing written


def test_config_overrides_are_checked():
    assert SynthConfig.from_preset("test", points_per_scan=99).points_per_scan == 99
    with pytest.raises(InvalidInputError, match="unknown SynthConfig fields"):
        SynthConfig.from_preset("test", colour="red")
    with pytest.raises(InvalidInputError, match="at least 1 point"):
        SynthConfig.from_preset("test", points_per_scan=0)
    with pytest.raises(ResourceLimitError, match="at most 384 cells"):
        SynthConfig.from_preset("test", resolution=2000)
    with pytest.raises(InvalidInputError, match="at least 16 cells"):
        SynthConfig.from_preset("test", resolution=4)


def test_another_motion_file_can_be_used(tmp_path):
    motion = load_motion()
    path = tmp_path / "short.npz"
    np.savez(path, poses=motion.poses[:3], trans=motion.transl[:3])
    config = SynthConfig.from_preset("test", motion=str(path))
    result = generate(tmp_path / "out", "tight", frames=3, body=default_body(), config=config)
    assert result.motion_frames == (0, 1, 2)
    with pytest.raises(InvalidInputError, match="at most the 3 frames of the motion short.npz"):
        generate(tmp_path / "out2", "tight", frames=4, body=default_body(), config=config)
    np.savez(tmp_path / "bad.npz", poses=motion.poses[:3, :69], trans=motion.transl[:3])
    with pytest.raises(InvalidInputError, match="poses"):
        generate(
            tmp_path / "out3",
            "tight",
            frames=2,
            config=SynthConfig.from_preset("test", motion=str(tmp_path / "bad.npz")),
        )


def test_cli_synth(tmp_path):
    runner = CliRunner()
    out = tmp_path / "s"
    args = ["synth", str(out), "--outfits", "skirt", "--frames", "2", "--preset", "test", "--points", "500"]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["outfits"][0]["name"] == "skirt" and summary["outfits"][0]["train"] == 1
    assert load_scan(out / "skirt" / "test" / "frame_0001.npz").points.shape == (500, 3)
    bad = runner.invoke(app, ["synth", str(tmp_path / "t"), "--outfits", "jeans", "--frames", "2"])
    assert bad.exit_code == 2
    assert "unknown outfit 'jeans'" in bad.output and "tight, skirt, dress" in bad.output
    bad = runner.invoke(app, ["synth", str(tmp_path / "t"), "--frames", "1"])
    assert bad.exit_code == 2 and "frames = 1" in bad.output


def test_cancellation_stops_before_the_manifest(tmp_path):
    from fite_core.errors import CancelledError
    from fite_core.progress import Progress

    events = []
    progress = Progress(callback=events.append, cancel_requested=lambda: any("frames" in e.stage for e in events))
    with pytest.raises(CancelledError):
        generate(tmp_path, "tight", frames=4, seed=0, body=default_body(), config="test", progress=progress)
    assert [e.stage for e in events][:2] == ["synth.body_sdf", "synth.body_sdf"]
    assert len(list(tmp_path.rglob("frame_*.npz"))) == 1 and not (tmp_path / "tight" / "manifest.json").exists()


def test_a_body_off_the_smpl_skeleton_is_refused(tmp_path):
    import dataclasses

    body = dataclasses.replace(standin(), joint_names=tuple(f"joint_{i}" for i in range(24)), _cache={})
    with pytest.raises(InvalidInputError, match="SMPL skeleton"):
        generate(tmp_path, "tight", frames=2, body=body, config="test")


def test_scan_geometry_is_the_outfit_posed_by_the_stored_fit(dataset):
    out, _ = dataset
    canon, _, outfits = built("default", "test")
    for name in OUTFITS:
        scan = load_scan(out / name / "test" / "frame_0003.npz")
        again = pose_outfit(outfits[name], canon, scan.pose, scan.transl)
        np.testing.assert_allclose(again, scan.vertices, atol=2e-6)
