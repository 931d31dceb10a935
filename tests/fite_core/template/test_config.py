import json

import pytest

from fite_core.errors import InvalidInputError
from fite_core.template.config import (
    CorrespondenceConfig,
    NetworkConfig,
    SamplingConfig,
    TemplateConfig,
)


def test_presets_and_json_roundtrip():
    paper = TemplateConfig.preset("paper")
    cpu = TemplateConfig.preset("cpu", seed=3)
    assert (paper.network.hidden_layers, paper.network.width, paper.network.skip_layer) == (8, 256, 4)
    assert cpu.network.width < paper.network.width and cpu.seed == 3
    assert paper.correspondence.init_bones == (0, 1, 2, 4, 5, 16, 17, 18, 19)
    assert (paper.sampling.surface_points, paper.sampling.uniform_points, paper.sampling.noise_sigma) == (
        5000,
        625,
        0.025,
    )
    again = TemplateConfig.from_dict(json.loads(json.dumps(cpu.to_dict())))
    assert again == cpu


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: TemplateConfig.preset("huge"), "paper | cpu"),
        (lambda: NetworkConfig(hidden_layers=4, skip_layer=4), r"\[1, 3\]"),
        (lambda: SamplingConfig(noise_sigma=0.0), "positive standard deviation"),
        (lambda: SamplingConfig(surface_source="normals"), "points | vertices"),
        (lambda: CorrespondenceConfig(mode="sometimes"), "recompute | cached"),
        (lambda: CorrespondenceConfig(init_bones=()), "non-empty"),
        (lambda: TemplateConfig.from_dict({"network": {"depth": 3}}), "unknown network config keys"),
    ],
)
def test_bad_values_are_explained(make, match):
    with pytest.raises(InvalidInputError, match=match):
        make()
