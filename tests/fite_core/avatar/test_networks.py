from collections.abc import Iterator
from dataclasses import replace

import pytest
import torch

from fite_core.avatar.config import AvatarNetConfig, DecoderConfig, UNetConfig, levels_for_resolution
from fite_core.avatar.decoder import GeometricFeatures, ShapeDecoder, TemplateCorrector
from fite_core.avatar.features import sample_features, sample_features_reference
from fite_core.avatar.unet import PoseEncoder, UNet
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.train import count_parameters
from tests.fite_core.avatar.avatar_fixtures import TINY, single_thread


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with single_thread():
        yield


PAPER_UNET_PARAMS = 2.6e6


def test_depth_follows_resolution() -> None:
    assert levels_for_resolution(256) == 7 and levels_for_resolution(128) == 6
    assert AvatarNetConfig.preset("paper").unet.levels == 7
    assert AvatarNetConfig.preset("cpu").unet.levels == 6
    with pytest.raises(InvalidInputError, match="power of two"):
        levels_for_resolution(100)
    with pytest.raises(InvalidInputError, match="7 entries"):
        UNetConfig(resolution=256, widths=(8, 8))


def test_paper_sizes_by_parameter_count() -> None:
    cfg = AvatarNetConfig.preset("paper")
    assert (cfg.resolution, cfg.pose_dim, cfg.geom_dim) == (256, 64, 64)
    unet = count_parameters(UNet(cfg.unet))
    assert abs(unet - PAPER_UNET_PARAMS) / PAPER_UNET_PARAMS < 0.05
    decoder = ShapeDecoder(cfg.decoder, cfg.pose_dim, cfg.geom_dim, zero_init_residual=True)
    assert decoder.in_dim == 131
    assert decoder.trunk[0][0].in_features == 131 and decoder.residual_head.hidden[0][0].in_features == 256 + 131
    corrector = TemplateCorrector(cfg.corrector, cfg.geom_dim, zero_init_output=True)
    assert [m.out_features for m in corrector.modules() if isinstance(m, torch.nn.Linear)] == [64, 64, 64, 3]
    cpu = AvatarNetConfig.preset("cpu")
    assert count_parameters(UNet(cpu.unet)) < unet / 4


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_unet_shapes(name: str) -> None:
    cfg = AvatarNetConfig.preset(name)
    r = cfg.resolution
    enc = PoseEncoder(cfg.unet, cfg.num_views)
    with torch.no_grad():
        out = enc(torch.randn(1, cfg.num_views, 3, r, r))
    assert out.shape == (1, 4, 16, r, r)
    with pytest.raises(ShapeError, match="x 4 x 3 x"):
        enc(torch.randn(1, 3, 3, r, r))


def test_config_round_trip_and_presets() -> None:
    for name in ("cpu", "paper"):
        cfg = AvatarNetConfig.preset(name)
        assert AvatarNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InvalidInputError, match="cpu"):
        AvatarNetConfig.preset("huge")
    with pytest.raises(InvalidInputError, match="unknown avatar network config keys"):
        AvatarNetConfig.from_dict({"widht": 3})


def test_feature_sampling_matches_reference() -> None:
    g = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 4, 5, 7, 9, generator=g, dtype=torch.float64)
    uv = torch.rand(4, 50, 2, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some outside the image
    fast = sample_features(maps, uv)
    slow = sample_features_reference(maps, uv)
    assert fast.shape == (2, 50, 20)
    assert torch.allclose(fast, slow, atol=1e-12)
    per_pose = uv.expand(2, -1, -1, -1)
    assert torch.allclose(sample_features(maps, per_pose), fast)


def test_pixel_centres_read_pixels_and_views_concatenate() -> None:
    h, w = 4, 6
    maps = torch.arange(2 * 3 * h * w, dtype=torch.float64).reshape(1, 2, 3, h, w)
    row, col = 2, 5
    u = (2 * col + 1) / w - 1
    v = (2 * row + 1) / h - 1
    uv = torch.tensor([[[u, v]], [[u, v]]], dtype=torch.float64)
    feat = sample_features(maps, uv)[0, 0]
    assert torch.equal(feat, torch.cat([maps[0, 0, :, row, col], maps[0, 1, :, row, col]]))


def test_default_projection_is_the_renderers() -> None:
    from fite_core.avatar.features import default_projection
    from fite_core.avatar.render.views import project_to_views

    assert default_projection() is project_to_views
    assert default_projection()(torch.zeros(3, 3)).shape == (4, 3, 2)


def test_decoder_and_corrector_shapes() -> None:
    dec = ShapeDecoder(TINY.decoder, TINY.pose_dim, TINY.geom_dim, zero_init_residual=True)
    b, n = 2, 10
    out = dec(torch.randn(b, n, TINY.pose_dim), torch.randn(b, n, TINY.geom_dim), torch.randn(b, n, 3))
    assert out.residual.shape == (b, n, 3) and out.normal.shape == (b, n, 3)
    assert torch.equal(out.residual, torch.zeros(b, n, 3))
    with pytest.raises(ShapeError, match="channels"):
        dec(torch.randn(b, n, TINY.pose_dim + 1), torch.randn(b, n, TINY.geom_dim), torch.randn(b, n, 3))
    cor = TemplateCorrector(TINY.corrector, TINY.geom_dim, zero_init_output=False)
    c = cor(torch.randn(n, TINY.geom_dim))
    assert c.shape == (n, 3) and 0 < c.abs().max() < 0.05


def test_geometric_features() -> None:
    torch.manual_seed(0)
    geom = GeometricFeatures({"tight": 5000, "dress": 300}, dim=64, init_std=0.01)
    assert geom("tight").shape == (5000, 64) and geom("dress").shape == (300, 64)
    assert geom("tight").std().item() == pytest.approx(0.01, rel=0.05)
    assert geom.outfits == ["tight", "dress"]
    with pytest.raises(InvalidInputError, match="tight"):
        geom("skirt")


def _decoder_inputs(b: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, n, TINY.pose_dim, generator=g),
        torch.randn(b, n, TINY.geom_dim, generator=g),
        torch.randn(b, n, 3, generator=g),
    )


def _group_decoder() -> ShapeDecoder:
    cfg = replace(TINY.decoder, normalization="group", norm_groups=4)
    torch.manual_seed(0)
    dec = ShapeDecoder(cfg, TINY.pose_dim, TINY.geom_dim, zero_init_residual=False)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in dec.modules())
    assert sum(isinstance(m, torch.nn.GroupNorm) for m in dec.modules()) == len(cfg.trunk_widths) + 2 * len(
        cfg.head_widths
    )
    return dec


def test_group_norm_decoder_is_the_same_in_training_and_at_animation() -> None:
    dec = _group_decoder()
    x = _decoder_inputs(3, 20)
    dec.train()
    train_out = dec(*x)
    dec.eval()
    eval_out = dec(*x)
    assert torch.equal(train_out.residual, eval_out.residual) and torch.equal(train_out.normal, eval_out.normal)
    assert dec.state_dict().keys() == {k for k in dec.state_dict() if "running_" not in k}


def test_group_norm_decoder_decodes_each_point_on_its_own() -> None:
    """A point's output does not depend on the other poses (outfits) of its batch, unlike BatchNorm's."""
    x = _decoder_inputs(3, 20)
    others = _decoder_inputs(3, 20, seed=1)
    mixed = tuple(torch.cat([a[:1], b[1:]]) for a, b in zip(x, others, strict=True))
    dec = _group_decoder().train()
    assert torch.allclose(dec(*x).residual[0], dec(*mixed).residual[0], atol=1e-6)
    bn = ShapeDecoder(TINY.decoder, TINY.pose_dim, TINY.geom_dim, zero_init_residual=False).train()
    assert not torch.allclose(bn(*x).residual[0], bn(*mixed).residual[0], atol=1e-6)


def test_decoder_normalization_is_checked_and_old_configs_keep_batch_norm() -> None:
    with pytest.raises(InvalidInputError, match="batch | group | none"):
        DecoderConfig(normalization="layer")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="multiples of norm_groups"):
        DecoderConfig(trunk_widths=(30,), head_widths=(32,), normalization="group", norm_groups=8)
    old = AvatarNetConfig().to_dict()
    for key in ("normalization", "norm_groups"):
        del old["decoder"][key]
    assert AvatarNetConfig.from_dict(old).decoder.normalization == "batch"  # avatars saved before the field
    plain = ShapeDecoder(replace(TINY.decoder, normalization="none"), TINY.pose_dim, TINY.geom_dim, True)
    assert not any(isinstance(m, torch.nn.BatchNorm1d | torch.nn.GroupNorm) for m in plain.modules())
