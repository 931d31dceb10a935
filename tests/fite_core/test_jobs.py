"""fite_core.jobs: the configs and checks the CLI and the workers share."""

# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
from types import SimpleNamespace

import numpy as np
import pytest

from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import pop_points_for_preset
from fite_core.jobs import avatar_config, avatar_job, pop_point_counts, template_config
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)


def test_template_config_replaces_steps_threads_and_mode():
    cfg = template_config("tiny", steps=7, threads=1, mode="recompute")
    assert cfg.train.num_threads == 1 and cfg.model.correspondence.mode == "recompute"
    assert cfg == template_config("tiny", 7, 1, "recompute")
    assert template_config("tiny") != cfg
    with pytest.raises(InvalidInputError, match="steps = 0"):
        template_config("tiny", steps=0)


def test_avatar_config_replaces_steps_and_threads():
    cfg = avatar_config("tiny", steps=3, threads=1)
    assert cfg.steps == 3 and cfg.num_threads == 1
    with pytest.raises(InvalidInputError, match="threads = -1"):
        avatar_config("tiny", threads=-1)


def test_pop_points_follow_the_fite_templates_else_the_choice_else_the_preset():
    tpl = [SimpleNamespace(points=np.zeros((n, 3))) for n in (300, 500)]
    assert pop_point_counts(tpl, 2, None, "cpu") == [300, 500]
    assert pop_point_counts(tpl[:1], 2, 123, "cpu") == 123  # not every outfit has a template
    assert pop_point_counts([], 2, None, "cpu") == pop_points_for_preset("cpu")


def test_points_only_with_the_baseline():
    with pytest.raises(InvalidInputError, match="points only with the pop baseline"):
        avatar_job([], [], None, avatar_config("tiny"), baseline=None, points=10)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="unknown baseline"):
        avatar_job([], [], None, avatar_config("tiny"), baseline="snarf")  # type: ignore[arg-type]


# ---- the entries of the animation jobs, on a tiny trained avatar ----------------------------------


@pytest.fixture(scope="module")
def two_poses():
    from fite_core.data import PoseSequence

    poses = np.zeros((2, 72))
    poses[1, 16 * 3 + 2] = 0.5
    return PoseSequence(poses=poses, transl=np.zeros((2, 3)), fps=24.0, source="test")


@pytest.mark.parametrize("method", ["fite", "lbs"])
def test_animation_job_writes_what_the_stage_functions_compute(trained, two_poses, tmp_path, method):
    from fite_core.avatar.animate import animate
    from fite_core.eval.baselines import animate_lbs
    from fite_core.jobs import AnimationConfig, animation_job

    avatar = trained.avatar
    result = animation_job(avatar, "skirt", two_poses, tmp_path / "frames", AnimationConfig(method, batch_size=1))
    if method == "lbs":
        direct = animate_lbs(avatar, "skirt", two_poses.poses, two_poses.transl)
    else:
        direct = animate(avatar, "skirt", two_poses.poses, two_poses.transl)
    np.testing.assert_allclose(result.frames.points, direct.points, atol=1e-5)
    assert [p.name for p in result.paths] == ["frame_0000.ply", "frame_0001.ply"]
    assert all(p.is_file() for p in result.paths) and result.method == method


def test_the_animation_entries_refuse_bad_choices_before_any_work(trained, two_poses, tmp_path):
    from fite_core.jobs import AnimationConfig, ExportConfig, animation_job, preview_job

    avatar = trained.avatar
    with pytest.raises(InvalidInputError, match="unknown method 'magic'"):
        AnimationConfig(method="magic")
    with pytest.raises(InvalidInputError, match="no outfit 'cape'"):
        animation_job(avatar, "cape", two_poses, tmp_path / "a")
    with pytest.raises(InvalidInputError, match="batch_size = 0"):
        ExportConfig(batch_size=0)
    with pytest.raises(InvalidInputError, match="fps -1"):
        ExportConfig(fps=-1.0)
    with pytest.raises(InvalidInputError, match="unknown export format 'fbx'"):
        ExportConfig("fbx")
    with pytest.raises(InvalidInputError, match=r"frame 2; accepted: a frame of the sequence, 0\.\.1"):
        preview_job(avatar, "skirt", two_poses, frame=2)
    assert not any(tmp_path.iterdir())


def test_export_job_takes_the_motions_frame_rate_unless_told(trained, two_poses, tmp_path):
    import pygltflib

    from fite_core.jobs import ExportConfig, export_job

    def fps(path):
        return pygltflib.GLTF2().load(str(path)).asset.extras["fps"]

    result = export_job(trained.avatar, "skirt", two_poses, tmp_path / "a.glb", ExportConfig(normals=False))
    assert result.frames == 2 and fps(result.path) == 24.0
    faster = export_job(trained.avatar, "skirt", two_poses, tmp_path / "b.glb", ExportConfig(normals=False, fps=48.0))
    assert fps(faster.path) == 48.0


def test_skinning_config_takes_the_resolutions_preset():
    from fite_core.jobs import skinning_config
    from fite_core.skinning import SKINNING_PRESETS

    assert skinning_config(64) == SKINNING_PRESETS["64"]
    assert skinning_config(32, margin=1.2).resolution == 32 and skinning_config(32, margin=1.2).margin == 1.2
    with pytest.raises(InvalidInputError, match="resolution = 0"):
        skinning_config(0)
