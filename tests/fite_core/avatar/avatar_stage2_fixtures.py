"""The stage-two tests' session fixtures: the synthetic subject and a tiny trained avatar.

The inputs themselves (tiny configs, stand-in templates, :func:`make_stage2_data`) are in
:mod:`testkit.stage2`, which the benchmarks use too.
"""

from __future__ import annotations

import pytest

from fite_core.avatar.train import AvatarTrainResult, train_avatar
from testkit.stage2 import TINY_TRAIN, Stage2Data, load_stage2_data, with_steps
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.service_fixtures import SMALL_SUBJECT_OUTFITS, small_subject


@pytest.fixture(scope="session")
def stage2_data(tmp_path_factory: pytest.TempPathFactory) -> Stage2Data:
    """The run's small synthetic subject (tight and skirt, 6 frames; shared with the stage-one tests) and
    stand-in templates."""
    return load_stage2_data(small_subject(tmp_path_factory), SMALL_SUBJECT_OUTFITS)


@pytest.fixture(scope="session")
def trained(stage2_data: Stage2Data) -> AvatarTrainResult:
    """A tiny avatar trained a few steps on both outfits."""
    with single_thread():
        return train_avatar(stage2_data.scans, stage2_data.templates, with_steps(TINY_TRAIN, 6), stage2_data.body)
