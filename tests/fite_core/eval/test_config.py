import json

import pytest

from fite_core.data.poisson import PoissonConfig
from fite_core.errors import InvalidInputError
from fite_core.eval.config import EVAL_PRESETS, EvalConfig, resolve_config


def test_presets() -> None:
    paper = EvalConfig.preset("paper")
    assert paper.mode == "protocol" and paper.num_samples == 200_000 and paper.poisson.depth == 9
    fast = EvalConfig.preset("fast")
    assert fast.mode == "protocol" and fast.num_samples < paper.num_samples
    assert EvalConfig.preset("points").mode == "points"
    assert EvalConfig.preset("fast", seed=3).seed == 3
    assert resolve_config("paper") == paper and resolve_config(fast) is fast


@pytest.mark.parametrize("name", sorted(EVAL_PRESETS))
def test_round_trip_through_json(name) -> None:
    cfg = EvalConfig.preset(name)
    assert EvalConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: EvalConfig.preset("huge"), "unknown evaluation preset"),
        (lambda: EvalConfig(mode="mesh"), "evaluation mode"),
        (lambda: EvalConfig(num_samples=0), "num_samples"),
        (lambda: EvalConfig(num_samples=True), "num_samples"),
        (lambda: EvalConfig(chunk_size=-1), "chunk_size"),
        (lambda: EvalConfig(workers=0), "workers"),
        (lambda: EvalConfig(seed=-1), "seed"),
        (lambda: EvalConfig(poisson={"depth": 8}), "PoissonConfig"),
        (lambda: EvalConfig.from_dict({"samples": 3}), "unknown evaluation config keys"),
        (lambda: EvalConfig.from_dict({"poisson": {"deep": 3}}), "unknown poisson config keys"),
        (lambda: PoissonConfig(point_weight=-1.0), "point_weight"),
        (lambda: PoissonConfig(threads=0), "threads"),
        (lambda: resolve_config(3), "EvalConfig or a preset name"),
    ],
)
def test_bad_config_raises(make, match) -> None:
    with pytest.raises(InvalidInputError, match=match):
        make()
