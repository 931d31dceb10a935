# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""Stage two's ``tiny`` preset (smoke tests of the service): small, fast, checkpointing often."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite_core.avatar.config import AVATAR_TRAIN_PRESETS, AvatarTrainConfig
from fite_core.avatar.render import resolve_backend
from fite_core.avatar.train import train_avatar
from fite_core.errors import InvalidInputError
from fite_core.progress import Progress
from fite_core.train import checkpoint_step
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data  # noqa: F401 (fixture)


class Killed(BaseException):
    """Stands for the worker process dying mid-run (no checkpoint on the way out)."""


def test_tiny_preset_is_small_and_checkpoints_often():
    cfg = AvatarTrainConfig.preset("tiny")
    assert 20 <= cfg.total_steps([3]) <= 40
    assert 1 <= cfg.checkpoint_every <= 5
    assert cfg.render.resolution == cfg.net.resolution <= 64
    assert cfg.render.backend in ("osmesa", "reference")  # never the auto fallback's warning path
    assert resolve_backend(cfg.render.backend) == cfg.render.backend  # usable here, without a display
    assert cfg.points_per_step is not None and cfg.points_per_step <= 1000
    assert cfg.num_threads == 1
    cpu = AvatarTrainConfig.preset("cpu")
    assert sum(cfg.net.unet.widths) < sum(cpu.net.unet.widths)
    assert "smoke tests only" in AvatarTrainConfig.preset.__doc__


def test_steps_override():
    cfg = AvatarTrainConfig.preset("tiny", steps=12)
    assert cfg.steps == 12 and cfg.total_steps([3, 5]) == 12
    assert cfg.net == AVATAR_TRAIN_PRESETS["tiny"].net and AVATAR_TRAIN_PRESETS["tiny"].steps != 12
    with pytest.raises(InvalidInputError, match="steps = -1"):
        AvatarTrainConfig.preset("tiny", steps=-1)
    with pytest.raises(InvalidInputError, match=r"unknown avatar training preset 'small'.*tiny"):
        AvatarTrainConfig.preset("small")
    assert set(AvatarTrainConfig.preset("tiny").to_dict()) >= {"net", "render", "steps"}


def test_tiny_run_killed_mid_way_resumes_from_its_last_checkpoint(stage2_data, tmp_path):
    d = stage2_data
    cfg = AvatarTrainConfig.preset("tiny")
    straight = train_avatar(d.scans, d.templates, cfg, d.body)
    assert straight.train.steps_done == cfg.steps

    def kill_at_12(ev) -> None:
        if ev.stage == "avatar.train" and ev.step == 12:
            raise Killed

    ckpt = tmp_path / "run.ckpt"
    with pytest.raises(Killed):
        train_avatar(d.scans, d.templates, cfg, d.body, Progress(kill_at_12), checkpoint_path=ckpt)
    assert checkpoint_step(ckpt) == 10
    resumed = train_avatar(d.scans, d.templates, cfg, d.body, checkpoint_path=ckpt, resume_from=ckpt)
    assert resumed.train.steps_done == cfg.steps == checkpoint_step(ckpt)
    assert resumed.train.history[-1]["step"] == cfg.steps
    for k, v in straight.avatar.state.items():
        assert torch.allclose(v.float(), resumed.avatar.state[k].float(), atol=1e-6), k
    for name in ("tight", "skirt"):
        assert np.allclose(straight.avatar.outfit(name).geom, resumed.avatar.outfit(name).geom, atol=1e-6)
