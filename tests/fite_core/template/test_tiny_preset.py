# ruff: noqa: F811 (pytest fixtures imported from stage_one_fixtures)
"""The ``tiny`` presets (smoke tests of the service): small, fast, checkpointing often, and a
stage-one template that stage two accepts."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from fite_core.avatar.animate import animate
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.train import train_avatar
from fite_core.errors import InvalidInputError
from fite_core.progress import Progress
from fite_core.template.config import STAGE_ONE_PRESETS, StageOneConfig, TemplateTrainConfig
from fite_core.template.inputs import load_outfit_scans
from fite_core.template.train import TemplateTask, train_template
from fite_core.train import checkpoint_step
from fite_core.train.loop import check_plain
from tests.fite_core.template import stage_one_fixtures as fx
from tests.fite_core.template.stage_one_fixtures import coarse_field, coarse_field_path, data  # noqa: F401 (fixtures)


class Killed(BaseException):
    """Stands for the worker process dying mid-run (no checkpoint on the way out)."""


def kill_at(stage: str, step: int, threads: list[int] | None = None) -> Progress:
    def on_event(ev) -> None:
        if threads is not None:
            threads.append(torch.get_num_threads())
        if ev.stage == stage and ev.step == step:
            raise Killed

    return Progress(callback=on_event)


def test_tiny_stage_one_preset_is_small_and_checkpoints_often():
    cfg = StageOneConfig.preset("tiny")
    assert 50 <= cfg.train.steps <= 300
    assert 1 <= cfg.train.checkpoint_every <= 10
    assert cfg.train.stop_sample_iou is None and not cfg.train.keep_best  # a fixed, short budget
    assert 48 <= cfg.extraction.resolution <= 64 and 1000 <= cfg.extraction.num_points <= 6000
    cpu = StageOneConfig.preset("cpu")
    assert cfg.model.sampling.points_per_scan < cpu.model.sampling.points_per_scan
    assert "smoke tests only" in StageOneConfig.preset.__doc__
    assert cfg.train.num_threads == 1  # on a busy 2-core box two threads were 3x slower


def test_num_threads_is_checked():
    assert TemplateTrainConfig().num_threads is None
    for bad in (0, -1, True, 1.5):
        with pytest.raises(InvalidInputError, match="num_threads"):
            TemplateTrainConfig(num_threads=bad)


def test_stage_one_steps_override():
    cfg = StageOneConfig.preset("tiny")
    short = cfg.with_steps(12)
    assert short.train.steps == 12
    assert replace(short.train, steps=cfg.train.steps) == cfg.train
    assert short.model == cfg.model and short.extraction == cfg.extraction
    assert StageOneConfig.preset("tiny").train.steps == cfg.train.steps, "the preset itself is unchanged"
    with pytest.raises(InvalidInputError, match="steps=0"):
        cfg.with_steps(0)
    with pytest.raises(InvalidInputError, match=r"unknown stage-one preset 'small'.*tiny"):
        StageOneConfig.preset("small")


def test_every_stage_one_preset_round_trips_to_json():
    assert {"paper", "cpu", "tiny"} <= set(STAGE_ONE_PRESETS)
    for name in STAGE_ONE_PRESETS:
        json.dumps(StageOneConfig.preset(name).to_dict())


@pytest.mark.slow
def test_tiny_presets_end_to_end_with_a_kill_and_resume_in_stage_one(data, coarse_field, tmp_path):
    """Stage one (tiny) killed at step 12 resumes from step 10 and gives one watertight template;
    stage two (tiny) trains on that template and animates it; both fast. (Stage two's tiny run killed
    and resumed is test_avatar_tiny_preset.py's, which also compares it with a run straight through.)"""
    body, field = fx.body(), coarse_field
    scans = load_outfit_scans(data / "skirt", body)
    cfg = StageOneConfig.preset("tiny")
    ckpt = tmp_path / "template.ckpt.pt"
    threads_before, threads_during = torch.get_num_threads(), []
    with pytest.raises(Killed):
        train_template(scans, body, field, cfg, kill_at("template.train", 12, threads_during), checkpoint_path=ckpt)
    assert checkpoint_step(ckpt) == 10
    assert set(threads_during) == {1} and torch.get_num_threads() == threads_before  # restored, even on a kill
    # "fast" in CPU seconds of this process, which a loaded machine (other tests beside it under
    # pytest-xdist, other users) does not stretch the way it stretches the wall clock
    t0 = time.process_time()
    one = train_template(scans, body, field, cfg, checkpoint_path=ckpt, resume_from=ckpt)
    stage_one_s = time.process_time() - t0
    assert one.train.steps_done == cfg.train.steps == checkpoint_step(ckpt)
    assert len(one.train.history) == cfg.train.steps
    assert stage_one_s < 60, f"tiny stage one took {stage_one_s:.0f} CPU s"
    template = one.template
    mesh = trimesh.Trimesh(template.vertices, template.faces)
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert 500 < template.vertices.shape[0] < 20_000
    assert template.points.shape == (cfg.extraction.num_points, 3)
    check_plain(TemplateTask(scans, body, field, cfg).extra_state())

    acfg = AvatarTrainConfig.preset("tiny")
    outfits = [scans]
    ackpt = tmp_path / "avatar.ckpt"
    t0 = time.process_time()
    two = train_avatar(outfits, [template], acfg, body, checkpoint_path=ackpt)
    stage_two_s = time.process_time() - t0
    assert two.train.steps_done == acfg.steps == checkpoint_step(ackpt)
    assert stage_two_s < 60, f"tiny stage two took {stage_two_s:.0f} CPU s"
    assert np.isfinite(two.train.final_loss)
    frames = animate(two.avatar, "skirt", scans.poses[:2], np.zeros((2, 3)))
    assert frames.points.shape == (2, cfg.extraction.num_points, 3) and np.isfinite(frames.points).all()
    assert torch.load(ackpt, weights_only=True)["meta"]["config"]["render"]["backend"] == "reference"
