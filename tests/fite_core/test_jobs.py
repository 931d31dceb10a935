"""fite_core.jobs: the configs and checks the CLI and the workers share."""

from types import SimpleNamespace

import numpy as np
import pytest

from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import pop_points_for_preset
from fite_core.jobs import avatar_config, avatar_job, pop_point_counts, template_config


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
