# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""The `pop` and `lbs` baselines: POP's settings, FITE's budget, the LBS maths against a direct evaluation,
and `fite avatar train --baseline pop`."""

import copy
import json
from dataclasses import fields

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fite_core.avatar.animate import animate
from fite_core.avatar.artefact import load_avatar
from fite_core.avatar.config import AvatarTrainConfig, LossConfig
from fite_core.avatar.surface_features import SurfaceFeatures, build_geometric_features
from fite_core.body.canonical import canonical_pose
from fite_core.body.lbs import relative_transforms
from fite_core.cli.main import app
from fite_core.data import builtin_motion
from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import (
    POP_RESIDUAL_SCALE,
    animate_lbs,
    check_trained_baseline,
    pop_config,
    pop_points_for_preset,
    pop_template,
    train_pop_baseline,
    training_budget,
)
from fite_core.template.config import STAGE_ONE_PRESETS
from fite_core.train.loop import load_checkpoint
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import (  # noqa: F401 (fixtures)
    TINY_TRAIN,
    stage2_data,
    trained,
    with_steps,
)

POP_POINTS = 500
runner = CliRunner()


def test_pop_template_is_the_canonical_body(stage2_data):
    body = stage2_data.body
    t = pop_template(body, POP_POINTS)
    assert t.points.shape == (POP_POINTS, 3) and t.point_weights.shape == (POP_POINTS, body.num_joints)
    assert np.allclose(t.point_weights.sum(1), 1.0, atol=1e-6)
    assert np.array_equal(t.vertex_weights, body.weights)
    assert t.body_fingerprint == body.fingerprint() and t.meta["baseline"] == "pop"
    with pytest.raises(InvalidInputError, match="num_points"):
        pop_template(body, 0)


def test_pop_settings_are_pops_and_the_budget_is_fites():
    fite = AvatarTrainConfig.preset("cpu")
    pop = pop_config(fite)
    assert pop.net.residual_scale == POP_RESIDUAL_SCALE == 0.02 and fite.net.residual_scale == 0.01
    assert not pop.net.use_corrector and fite.net.use_corrector
    budget = ("steps", "batch_size", "lr_net", "lr_geom", "points_per_step", "gt_points_per_step", "render")
    assert all(getattr(pop, k) == getattr(fite, k) for k in budget)
    assert pop.net.unet == fite.net.unet and pop.net.decoder == fite.net.decoder
    assert pop.net.geom_features == "body_surface" and pop.net.geom_smoothing_layers == 3
    assert fite.net.geom_features == "per_point" and pop.net.geom_dim == fite.net.geom_dim
    assert pop.net.geom_init_std == fite.net.geom_init_std == 0.01
    # the same loss weights, POP's schedule
    rates = ("normal_warmup", "normal_ramp", "residual_decay")
    same = [f.name for f in fields(LossConfig) if "fraction" not in f.name and f.name not in rates]
    assert "residual" in same and all(getattr(pop.loss, k) == getattr(fite.loss, k) for k in same)
    assert pop.loss.normal_warmup == 1e-6 and pop.loss.normal_start_fraction == 0.5
    # as many points as the same preset's FITE template
    assert pop_points_for_preset("cpu") == STAGE_ONE_PRESETS["cpu"].extraction.num_points == 6000
    assert pop_points_for_preset("paper") == 50_000
    assert check_trained_baseline("pop") == "pop"
    with pytest.raises(InvalidInputError, match="unknown baseline 'body'"):
        check_trained_baseline("body")


def test_pop_loss_schedule_is_pops_in_steps():
    """POP: normal x 1e-6 until epoch 250 of 500, then x 1.05 every 400; residual 2e3, then x 0.85 every 400
    from 250. In steps: half the run, then every 0.8 of it (never reached within the run, as in POP's 500 epochs)."""
    loss = pop_config(AvatarTrainConfig.preset("cpu")).loss
    total = 1500
    assert loss.normal_weight_at(0, total) == loss.normal_weight_at(749, total) == pytest.approx(1e-6)
    assert loss.normal_weight_at(750, total) == loss.normal_weight_at(total - 1, total) == 1.0
    assert all(loss.residual_weight_at(s, total) == 2e3 for s in (0, 749, 750, total - 1))
    # past the first period (a step count beyond the run: the step equivalent of POP's epoch 650)
    assert loss.normal_weight_at(1950, total) == pytest.approx(1.05)
    assert loss.residual_weight_at(1950, total) == pytest.approx(2e3 * 0.85)
    assert loss.residual_weight_at(1949, total) == 2e3
    fite = AvatarTrainConfig.preset("cpu").loss
    assert fite.normal_weight_at(749, total) == 0.0 and fite.residual_weight_at(1950, total) == 2e3


def test_pop_baseline_trains_without_a_corrector_and_animates(stage2_data):
    d = stage2_data
    dance = builtin_motion("dance")
    with single_thread():
        result = train_pop_baseline(d.scans, with_steps(TINY_TRAIN, 2), d.body, [POP_POINTS, 400])
        frames = animate(result.avatar, "skirt", dance.poses[:2], dance.transl[:2])
    avatar = result.avatar
    assert avatar.summary["baseline"] == "pop" and avatar.summary["template_points"] == {"tight": 500, "skirt": 400}
    assert not any(k.startswith("corrector.") for k in avatar.state)
    assert avatar.net_config.residual_scale == 0.02 and not avatar.net_config.use_corrector
    assert avatar.net_config.geom_features == "body_surface"
    assert avatar.outfit("skirt").geom.shape == (400, avatar.net_config.geom_dim)
    assert result.train.history[-1]["correction"] == 0.0
    assert frames.points.shape == (2, 400, 3) and np.isfinite(frames.points).all()
    text = training_budget(avatar)
    assert "2 steps x batch 2, every outfit in every batch" in text and "no corrector" in text
    assert "400/500 points per outfit" in text
    assert "body-surface features (3 smoothing layers)" in text
    with pytest.raises(InvalidInputError, match="one point count per outfit"):
        train_pop_baseline(d.scans, with_steps(TINY_TRAIN, 1), d.body, [POP_POINTS])


def test_the_budget_names_each_outfits_stage_one_steps(trained):
    """Per outfit, in the avatar's order (two outfits with the same count are both named)."""
    avatar = copy.deepcopy(trained.avatar)  # the fixture is shared
    for entry, steps in zip((avatar.outfit(n) for n in avatar.outfit_names), (700, 700), strict=True):
        entry.meta["train_steps"] = steps
    names = avatar.outfit_names
    assert f"after stage one ({names[0]} 700, {names[1]} 700 template steps)" in training_budget(avatar)


def test_lbs_baseline_matches_direct_lbs(stage2_data, trained):
    d = stage2_data
    dance = builtin_motion("dance")
    frames = animate_lbs(trained.avatar, "tight", dance.poses[:3], dance.transl[:3], batch_size=2)
    entry = trained.avatar.outfit("tight")
    assert frames.points.shape == (3, entry.num_points, 3)
    assert np.allclose(np.linalg.norm(frames.normals, axis=-1), 1.0, atol=1e-5)
    # direct: body transforms of the pose relative to the canonical pose, blended per point
    poses = torch.as_tensor(np.concatenate([canonical_pose()[None], dance.poses[:3]]), dtype=torch.float64)
    a = d.body.pose(poses, use_pose_blendshapes=False, dtype=torch.float64).transforms
    rel = relative_transforms(a[:1].expand(3, -1, -1, -1), a[1:]).numpy()
    blended = np.einsum("nj,bjrc->bnrc", entry.point_weights.astype(np.float64), rel)
    want = np.einsum("bnrc,nc->bnr", blended[..., :3, :3], entry.points) + blended[..., :3, 3] + dance.transl[:3, None]
    assert np.abs(frames.points - want).max() < 1e-4


def test_cli_trains_pop_with_the_templates_point_counts(stage2_data, tmp_path):
    d = stage2_data
    dirs = [str(x) for x in d.dirs]
    tpls = []
    for x, t in zip(d.dirs, d.templates, strict=True):
        tpls += ["--templates", str(t.save(tmp_path / f"{x.name}.npz"))]
    out = tmp_path / "pop.pt"
    args = ["avatar", "train", *dirs, *tpls, "--baseline", "pop", "--preset", "tiny", "--steps", "1", "--json"]
    res = runner.invoke(app, [*args, "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["baseline"] == "pop"
    pop = load_avatar(out)
    assert [pop.outfit(n).num_points for n in ("tight", "skirt")] == [t.points.shape[0] for t in d.templates]
    res = runner.invoke(app, ["avatar", "train", *dirs, "--baseline", "body", "--out", str(tmp_path / "b.pt")])
    assert res.exit_code == 2 and "unknown baseline 'body'" in res.output and "pop" in res.output
    res = runner.invoke(app, ["avatar", "train", *dirs, "--points", "10", "--out", str(tmp_path / "b.pt")])
    assert res.exit_code == 2 and "--points goes with --baseline pop" in " ".join(res.output.split())
    assert not (tmp_path / "b.pt").exists()


def test_pop_avatar_stores_the_surface_features_rows_and_reloads(stage2_data, tmp_path):
    """The baked per-point rows are the trained module's output; the avatar saves and loads with them,
    and its training moved the vertex codes and the shared smoothing layers."""
    d = stage2_data
    ckpt = tmp_path / "pop.ckpt"
    with single_thread():
        result = train_pop_baseline(d.scans, with_steps(TINY_TRAIN, 3), d.body, POP_POINTS, checkpoint_path=ckpt)
    avatar = result.avatar
    entries = [avatar.outfit(n) for n in avatar.outfit_names]
    cfg = pop_config(TINY_TRAIN)
    fresh = build_geometric_features(entries, cfg.net, cfg.lr_geom, cfg.lr_net).module
    assert isinstance(fresh, SurfaceFeatures)
    before = {k: v.clone() for k, v in fresh.state_dict().items()}
    fresh.load_state_dict(load_checkpoint(ckpt)["modules"]["geom"])
    assert set(before) == set(fresh.state_dict())  # codes and layers only: the meshes' tensors are rebuilt
    assert all(not torch.equal(before[k], v) for k, v in fresh.state_dict().items() if k.startswith("layers."))
    with torch.no_grad():
        for e in entries:
            assert torch.allclose(fresh(e.name), torch.as_tensor(e.geom), atol=1e-6), e.name
    path = avatar.save(tmp_path / "pop.pt")
    back = load_avatar(path)
    assert back.net_config == avatar.net_config and back.net_config.geom_features == "body_surface"
    for n in avatar.outfit_names:
        assert np.array_equal(back.outfit(n).geom, avatar.outfit(n).geom)
    dance = builtin_motion("dance")
    with single_thread():
        a = animate(avatar, "tight", dance.poses[:1], dance.transl[:1])
        b = animate(back, "tight", dance.poses[:1], dance.transl[:1])
    assert np.allclose(a.points, b.points, atol=1e-6)
