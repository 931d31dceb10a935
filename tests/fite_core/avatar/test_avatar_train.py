# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""Stage two end to end on two synthetic outfits with STAND-IN templates (see avatar_stage2_fixtures)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from fite_core.avatar.animate import animate, write_animation
from fite_core.avatar.artefact import load_avatar
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.train import train_avatar
from fite_core.data import builtin_motion, load_points_ply
from fite_core.errors import CancelledError, IncompatibleArtefactError, InvalidInputError, ShapeError
from fite_core.eval.baselines import lbs_frames
from fite_core.progress import Progress
from fite_core.template.artefact import Template
from fite_core.train import load_checkpoint
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import (  # noqa: F401 (fixtures)
    TINY_TRAIN,
    stage2_data,
    trained,
    with_steps,
)


def test_train_save_load_animate_dance(trained, tmp_path):
    avatar = trained.avatar
    assert avatar.outfit_names == ["tight", "skirt"]
    assert trained.train.steps_done == 6 and np.isfinite(trained.train.final_loss)
    path = avatar.save(tmp_path / "a.pt")
    loaded = load_avatar(path)
    assert loaded.outfit_names == ["tight", "skirt"]
    for name in loaded.outfit_names:
        assert np.array_equal(loaded.outfit(name).geom, avatar.outfit(name).geom)
    assert np.abs(loaded.outfit("skirt").geom).max() > 0  # trained features were stored
    dance = builtin_motion("dance")
    with single_thread():
        frames = animate(loaded, "skirt", dance.poses[:3], dance.transl[:3], batch_size=2)
        again = animate(avatar, "skirt", dance.poses[:3], dance.transl[:3])
    n = loaded.outfit("skirt").num_points
    assert frames.points.shape == (3, n, 3) and frames.normals.shape == (3, n, 3)
    assert np.isfinite(frames.points).all() and np.isfinite(frames.normals).all()
    assert np.allclose(np.linalg.norm(frames.normals, axis=-1), 1.0, atol=1e-5)
    assert np.allclose(frames.points, again.points, atol=1e-6)  # reload is exact
    files = write_animation(tmp_path / "anim", frames)
    assert [f.name for f in files] == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply"]
    cloud = load_points_ply(files[1])
    assert np.allclose(cloud.points, frames.points[1], atol=1e-6)


def test_cancel_then_resume_matches_uninterrupted_run(stage2_data, tmp_path):
    d = stage2_data
    cfg = with_steps(TINY_TRAIN, 4)
    steps_seen: list[int] = []

    def cancel_after_two() -> bool:
        return len(steps_seen) >= 2

    def on_event(ev) -> None:
        if ev.stage == "avatar.train" and ev.step > 0 and ev.step not in steps_seen:
            steps_seen.append(ev.step)

    ckpt = tmp_path / "run.ckpt"
    with single_thread():
        straight = train_avatar(d.scans, d.templates, cfg, d.body)
        with pytest.raises(CancelledError):
            progress = Progress(callback=on_event, cancel_requested=cancel_after_two)
            train_avatar(d.scans, d.templates, cfg, d.body, progress=progress, checkpoint_path=ckpt)
        assert load_checkpoint(ckpt)["step"] == 2
        resumed = train_avatar(d.scans, d.templates, cfg, d.body, resume_from=ckpt)
    assert resumed.train.steps_done == 4
    for k, v in straight.avatar.state.items():
        assert torch.allclose(v.float(), resumed.avatar.state[k].float(), atol=1e-6), k
    for name in ("tight", "skirt"):
        assert np.allclose(straight.avatar.outfit(name).geom, resumed.avatar.outfit(name).geom, atol=1e-6)


def test_zero_features_give_lbs_of_template(stage2_data):
    d = stage2_data
    with single_thread():
        avatar = train_avatar(d.scans, d.templates, with_steps(TINY_TRAIN, 0), d.body).avatar
    entry = avatar.outfit("tight")
    avatar.outfits["tight"] = replace(entry, geom=np.zeros_like(entry.geom), _mesh=[])
    dance = builtin_motion("dance")
    with single_thread():
        frames = animate(avatar, "tight", dance.poses[:3], dance.transl[:3])
    ref = lbs_frames(avatar.outfit("tight"), avatar.skeleton, dance.poses[:3], dance.transl[:3])
    assert np.abs(frames.points - ref.points).max() < 1e-5


def test_unknown_outfit_lists_the_outfits(trained):
    with pytest.raises(InvalidInputError, match="no outfit 'dress'.*tight, skirt"):
        animate(trained.avatar, "dress", np.zeros((1, 72)))


def test_bad_poses_are_rejected(trained, tmp_path):
    bad = np.zeros((2, 72))
    bad[1, 5] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        animate(trained.avatar, "tight", bad)
    with pytest.raises(ShapeError, match="T x 72"):
        animate(trained.avatar, "tight", np.zeros((2, 69)))
    with pytest.raises(ShapeError, match="one translation"):
        animate(trained.avatar, "tight", np.zeros((2, 72)), np.zeros((3, 3)))


def test_template_of_another_body_is_incompatible(stage2_data):
    d = stage2_data
    other = Template(**{**d.templates[1].__dict__, "meta": {**d.templates[1].meta, "body_fingerprint": "0123"}})
    with pytest.raises(IncompatibleArtefactError, match="made for body 0123"):
        train_avatar(d.scans, [d.templates[0], other], with_steps(TINY_TRAIN, 1), d.body)


def test_mismatched_templates_and_folders(stage2_data):
    d = stage2_data
    with pytest.raises(InvalidInputError, match="2 outfit folders but 1 templates"):
        train_avatar(d.scans, d.templates[:1], with_steps(TINY_TRAIN, 1), d.body)


def test_presets_and_config_checks():
    cpu = AvatarTrainConfig.preset("cpu")
    assert cpu.render.resolution == cpu.net.resolution == 128 and cpu.num_threads == 1
    paper = AvatarTrainConfig.preset("paper")
    assert (paper.lr_net, paper.lr_geom, paper.batch_size, paper.epochs) == (3e-4, 5e-4, 4, 401)
    assert paper.total_steps([24, 24, 24]) == 401 * 18
    with pytest.raises(InvalidInputError, match="cpu | paper"):
        AvatarTrainConfig.preset("gpu")
    with pytest.raises(InvalidInputError, match="same resolution"):
        replace(cpu, render=paper.render)
