# ruff: noqa: F811 (pytest fixtures imported from stage_one_fixtures)
"""Stage one end to end on small synthetic data, and its input checks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from fite_core.data.scan import load_scan, save_scan
from fite_core.errors import IncompatibleArtefactError, InvalidInputError
from fite_core.template.artefact import load_template
from fite_core.template.config import StageOneConfig
from fite_core.template.inputs import load_outfit_scans
from fite_core.template.quality import volumetric_iou
from fite_core.template.train import train_template
from tests.fite_core.template import stage_one_fixtures as fx
from tests.fite_core.template.stage_one_fixtures import coarse_field, coarse_field_path, data  # noqa: F401 (fixtures)


def _copy_outfit(data, tmp_path, outfit="skirt"):
    dst = tmp_path / outfit
    shutil.copytree(data / outfit / "train", dst)
    return dst


def test_too_few_scans_is_refused(data, tmp_path):
    folder = _copy_outfit(data, tmp_path)
    for extra in sorted(folder.glob("*.npz"))[1:]:
        extra.unlink()
    with pytest.raises(InvalidInputError, match=r"found 1 scan file.*at least 2"):
        load_outfit_scans(folder, fx.body())


def test_scan_not_matching_the_body_names_the_file(data, tmp_path):
    folder = _copy_outfit(data, tmp_path)
    path = sorted(folder.glob("*.npz"))[0]
    scan = load_scan(path)
    moved = scan.__class__(
        pose=scan.pose,
        transl=scan.transl,
        vertices=scan.vertices + [0.0, 0.0, 1.0],
        faces=scan.faces,
        points=scan.points + [0.0, 0.0, 1.0],
        normals=scan.normals,
    )
    save_scan(path, moved)
    with pytest.raises(InvalidInputError, match=r"frame_0000\.npz.*more than 20 cm from the body posed"):
        load_outfit_scans(folder, fx.body())


def test_open_scan_is_refused(data, tmp_path):
    folder = _copy_outfit(data, tmp_path)
    path = sorted(folder.glob("*.npz"))[0]
    scan = load_scan(path)
    save_scan(path, scan.__class__(scan.pose, scan.transl, scan.vertices, scan.faces[:-10], scan.points, scan.normals))
    with pytest.raises(InvalidInputError, match=r"frame_0000\.npz.*not watertight"):
        load_outfit_scans(folder, fx.body())


def test_field_of_another_body_is_refused(coarse_field):
    other = fx.body().__class__(
        vertices=fx.body().vertices * 1.01,
        faces=fx.body().faces,
        weights=fx.body().weights,
        joints=fx.body().joints,
        parents=fx.body().parents,
    )
    with pytest.raises(IncompatibleArtefactError, match="computed for body"):
        coarse_field.check_body(other)


def _chosen_check(history, tolerance):
    """The check keep_best extracts: the latest one within ``tolerance`` of the best before it."""
    best, chosen = -1.0, None
    for step, score in history:
        best = max(best, score)
        if score >= best - tolerance:
            chosen = (step, score)
    return chosen


def test_keep_best_prefers_the_latest_check_within_the_tolerance(data, coarse_field, monkeypatch):
    import fite_core.template.train as train_module
    from fite_core.template.train import TemplateTask

    task = TemplateTask(
        load_outfit_scans(data / "tight", fx.body()), fx.body(), coarse_field, StageOneConfig.preset("cpu")
    )
    scores = iter([0.80, 0.86, 0.85, 0.70, 0.845, 0.90, 0.60])
    monkeypatch.setattr(train_module, "template_fidelity", lambda task, resolution: next(scores))
    chosen = []
    for step in range(100, 800, 100):
        with torch.no_grad():  # mark the weights of this check
            next(task.network.parameters()).fill_(float(step))
        task.keep_if_best(step)
        chosen.append(task.best.step)
    # 0.85 is within 0.02 of 0.86, 0.70 is not, 0.845 is; 0.90 is a new best, 0.60 is not near it
    assert chosen == [100, 200, 300, 300, 500, 600, 600]
    assert task.best.best == 0.90 and task.best.score == 0.90
    assert float(task.best.state[next(iter(task.best.state))].flatten()[0]) == 600.0


@pytest.mark.slow
def test_tiny_stage_one_learns_the_tight_outfit(data, coarse_field, tmp_path):
    """150 cpu-preset steps on 3 small scans: a closed template that overlaps the true shape."""
    from dataclasses import replace

    scans = load_outfit_scans(data / "tight", fx.body())
    config = StageOneConfig.preset("cpu").with_steps(150)
    config = replace(
        config,
        train=replace(config.train, stop_sample_iou=None, checkpoint_every=50),
        extraction=replace(config.extraction, resolution=64, num_points=2000),
    )
    result = train_template(scans, fx.body(), coarse_field, config, checkpoint_path=tmp_path / "c.pt")
    history = result.train.history
    assert np.mean([h["bce"] for h in history[-10:]]) < 0.7 * np.mean([h["bce"] for h in history[:10]])
    t = result.template
    mesh = trimesh.Trimesh(t.vertices, t.faces)
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    gt = trimesh.load(data / "tight" / "gt_canonical.ply")
    score = volumetric_iou(t.vertices, t.faces, np.asarray(gt.vertices), np.asarray(gt.faces), num_points=50_000)
    assert score.iou > 0.6, score
    # keep_best (cpu preset): scored at every check and after the last step; the best one is extracted
    steps = [step for step, _ in result.fidelity]
    assert steps == [100, 150]
    chosen = _chosen_check(result.fidelity, config.train.keep_best_tolerance)
    assert result.template_step == chosen[0] == t.meta["template_step"]
    assert 0.3 < chosen[1] <= 1.0 and t.meta["template_fidelity"] == pytest.approx(chosen[1], abs=1e-4)
    assert t.points.shape == (2000, 3) and t.point_weights.shape == (2000, 24)
    np.testing.assert_allclose(t.point_weights.sum(1), 1.0, atol=1e-3)
    assert t.meta["body_fingerprint"] == fx.body().fingerprint()
    assert t.meta["skinning_fingerprint"] == coarse_field.fingerprint()
    assert load_template(t.save(tmp_path / "t.npz")).outfit == "tight"
    # resumed, the run keeps its earlier checks and best weights (they travel in the checkpoint)
    more = train_template(scans, fx.body(), coarse_field, config.with_steps(200), resume_from=tmp_path / "c.pt")
    assert [step for step, _ in more.fidelity] == [100, 150, 200]
    assert more.fidelity[:2] == result.fidelity
    assert more.template_step == _chosen_check(more.fidelity, config.train.keep_best_tolerance)[0]


def test_template_cli_refuses_a_field_of_another_body(data, coarse_field_path, tmp_path):
    from fite_core.cli.main import app
    from fite_core.skinning import load_skinning_field

    field = load_skinning_field(coarse_field_path)  # a copy of the shared field
    field.body_fingerprint = "0000000000000000"
    field.save(tmp_path / "f.npz", float16=True)
    result = CliRunner().invoke(
        app,
        ["template", str(data / "skirt"), "--skinning", str(tmp_path / "f.npz"), "--out", str(tmp_path / "t.npz")],
    )
    assert result.exit_code == 2, result.output
    assert "computed for body 0000000000000000" in result.stderr
    assert not (tmp_path / "t.npz").exists()


def test_stage_one_presets_round_trip_to_json():
    for name in ("cpu", "paper"):
        json.dumps(StageOneConfig.preset(name).to_dict())
    with pytest.raises(InvalidInputError, match="unknown stage-one preset"):
        StageOneConfig.preset("gpu")


def test_template_quality_against_the_synth_ground_truth(data):
    """The ground truth of a frame scores 1 at its own pose; the canonical mesh is near it; slices count legs."""
    from fite_core.data.mesh_io import load_mesh
    from fite_core.template.quality import template_quality

    folder = data / "skirt"
    gt = load_mesh(folder / "gt_canonical.ply")
    with np.load(folder / "gt_canonical_frames.npz") as frames:
        files = [str(f) for f in frames["files"]]
        deformed = frames["vertices"]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert files == [f["file"] for f in manifest["frames"]]
    assert deformed.shape == (len(files), gt.vertices.shape[0], 3) and deformed.dtype == np.float32
    # the pose-dependent deformation moves the skirt a little, the rest not at all
    shift = np.linalg.norm(deformed - gt.vertices[None], axis=2)
    assert 0.005 < shift.max() < 0.1 and np.median(shift) < 1e-3
    k = int(np.argmax(shift.max(1)))
    pose = np.asarray(manifest["canonical_pose"], dtype=np.float32)
    body_canonical = fx.body().pose(pose, use_pose_blendshapes=False).vertices[0].numpy()
    q = template_quality(
        deformed[k].astype(np.float64), gt.faces, folder, folder / files[k], body_canonical, num_points=20_000
    )
    assert q.template_scan == files[k]
    assert q.at_template_pose is not None and q.at_template_pose.iou == pytest.approx(1.0, abs=1e-3)
    assert 0.8 < q.canonical.iou < 0.999
    assert q.mid_shin_loops == 2  # a skirt leaves the shins bare
    plain = template_quality(gt.vertices, gt.faces, folder, num_points=20_000)
    assert plain.canonical.iou == pytest.approx(1.0) and plain.at_template_pose is None and plain.mid_shin_loops is None


def test_template_quality_needs_a_synth_folder(tmp_path):
    from fite_core.template.quality import template_quality

    with pytest.raises(InvalidInputError, match="no gt_canonical.ply"):
        template_quality(np.zeros((4, 3)), np.zeros((4, 3), dtype=np.int64), tmp_path)


def test_template_quality_cli_scores_a_template_file(data, tmp_path):
    """The ground truth at the template's pose, saved as a template: IoU 1 there, one component."""
    from fite_core.cli.main import app
    from fite_core.data.mesh_io import load_mesh
    from fite_core.template.artefact import Template

    folder = data / "skirt"
    gt = load_mesh(folder / "gt_canonical.ply")
    with np.load(folder / "gt_canonical_frames.npz") as frames:
        vertices = frames["vertices"][0].astype(np.float64)
        assert str(frames["files"][0]) == "train/frame_0000.npz"
    body = fx.body()
    Template(
        vertices=vertices,
        faces=gt.faces,
        vertex_weights=np.full((vertices.shape[0], 24), 1 / 24),
        points=vertices[:100],
        normals=np.tile([0.0, 0.0, 1.0], (100, 1)),
        point_weights=np.full((100, 24), 1 / 24),
        body_vertices=body.vertices,
        template_pose=load_scan(folder / "train/frame_0000.npz").pose,
        meta={"outfit": "skirt", "template_scan": str(folder / "train/frame_0000.npz")},
    ).save(tmp_path / "t.npz")
    runner = CliRunner()
    res = runner.invoke(app, ["template-quality", str(tmp_path / "t.npz"), str(folder), "--points", "20000", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["iou_at_template_pose"] == pytest.approx(1.0, abs=1e-3)
    assert 0.8 < summary["iou_canonical"] <= 1.0
    assert summary["template_scan"] == "train/frame_0000.npz"
    assert summary["components"] == 1 and summary["watertight"] is True
    assert summary["mid_shin_loops"] == 2  # a skirt leaves the shins bare
    bad = runner.invoke(app, ["template-quality", str(tmp_path / "t.npz"), str(tmp_path)])
    assert bad.exit_code == 2 and "no gt_canonical.ply" in bad.output


def test_template_consistency_poses_the_canonical_mesh_to_every_scan(data, coarse_field):
    """The ground truth at the template pose, posed by LBS, matches every scan well; unposed it
    matches none, shrunk it matches worse."""
    from fite_core.data.mesh_io import load_mesh
    from fite_core.template.inputs import OutfitScans
    from fite_core.template.train import TemplateTask, template_consistency

    folder = data / "skirt"
    full = load_outfit_scans(folder, fx.body())
    # without the calibration frame 0, Eq. 7 picks a dance pose: posing matters
    outfit = OutfitScans(full.name, full.paths[1:], full.scans[1:])
    task = TemplateTask(outfit, fx.body(), coarse_field, StageOneConfig.preset("cpu"))
    idx = int(np.abs(outfit.poses[:, 3:]).sum(1).argmin())
    gt = load_mesh(folder / "gt_canonical.ply")
    with np.load(folder / "gt_canonical_frames.npz") as frames:
        files = [str(f) for f in frames["files"]]
        at_pose = frames["vertices"][files.index(f"train/{outfit.paths[idx].name}")].astype(np.float64)
    good = template_consistency(task, at_pose, gt.faces)
    assert good.shape == (len(outfit),) and good[idx] > 0.9 and good.min() > 0.8, good
    scan = outfit.scans[idx]
    unposed = volumetric_iou(at_pose, gt.faces, scan.vertices - scan.transl, scan.faces, 20_000).iou
    centre = at_pose.mean(0)
    shrunk = template_consistency(task, centre + 0.9 * (at_pose - centre), gt.faces)
    assert unposed < good[idx] - 0.1 and shrunk.mean() < good.mean() - 0.1, (good, unposed, shrunk)
    # the evaluation set is drawn once: the same mesh scores the same
    np.testing.assert_array_equal(template_consistency(task, at_pose, gt.faces), good)


def test_scans_validated_before_are_not_checked_again_only_their_digest(data, tmp_path):
    from fite_core.data.scan import file_sha256
    from fite_core.errors import ValidatedFileChangedError

    folder = _copy_outfit(data, tmp_path)
    path = sorted(folder.glob("*.npz"))[0]
    scan = load_scan(path)
    moved = scan.__class__(scan.pose, scan.transl, scan.vertices + [0, 0, 1.0], scan.faces, scan.points, scan.normals)
    save_scan(path, moved)  # its fit no longer matches the body: refused when checked
    validated = {path.name: file_sha256(path)}
    scans = load_outfit_scans(folder, fx.body(), validated=validated)
    np.testing.assert_allclose(scans.scans[0].vertices, moved.vertices, atol=1e-6)  # saved as float32
    save_scan(path, scan)
    with pytest.raises(ValidatedFileChangedError, match=r"frame_0000\.npz: the file's SHA-256"):
        load_outfit_scans(folder, fx.body(), validated=validated)
