from collections.abc import Iterator

import pytest
import torch

from fite_core.avatar.config import LossConfig
from fite_core.avatar.losses import avatar_loss, chamfer_terms, total_from_terms
from fite_core.avatar.model import AvatarOutput
from fite_core.errors import InvalidInputError
from tests.fite_core.avatar.avatar_fixtures import single_thread, sphere_points


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with single_thread():
        yield


def test_shifted_copy_gives_the_squared_shift() -> None:
    pts, nrm = sphere_points(300)
    d = 0.003
    pred = (pts + d * nrm)[None]
    terms = chamfer_terms(pred, nrm[None], pts[None], nrm[None], method="cdist")
    assert terms.point_to_plane.item() == pytest.approx(d * d, rel=1e-3)
    assert terms.point_to_point.item() == pytest.approx(d * d, rel=1e-3)
    assert terms.normal.item() == pytest.approx(0.0, abs=1e-6)
    flipped = chamfer_terms(pred, -nrm[None], pts[None], nrm[None], method="kdtree")
    assert flipped.normal.item() == pytest.approx(2.0 * nrm.abs().sum(-1).mean().item(), rel=1e-4)


def test_chamfer_gradient_matches_finite_differences() -> None:
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(1, 15, 3, generator=g, dtype=torch.float64)
    gt_n = torch.nn.functional.normalize(torch.randn(1, 15, 3, generator=g, dtype=torch.float64), dim=-1)
    pred = torch.rand(1, 11, 3, generator=g, dtype=torch.float64)
    normals = torch.nn.functional.normalize(torch.randn(1, 11, 3, generator=g, dtype=torch.float64), dim=-1)

    def loss(p: torch.Tensor) -> torch.Tensor:
        t = chamfer_terms(p, normals, gt, gt_n, method="cdist")
        return t.point_to_plane + t.point_to_point

    p = pred.clone().requires_grad_(True)
    loss(p).backward()
    assert p.grad is not None
    eps = 1e-6
    fd = torch.zeros_like(pred)
    for i in range(pred.shape[1]):
        for c in range(3):
            dp = torch.zeros_like(pred)
            dp[0, i, c] = eps
            fd[0, i, c] = (loss(pred + dp) - loss(pred - dp)) / (2 * eps)
    assert torch.allclose(p.grad, fd, atol=1e-7)
    assert p.grad.abs().max() > 1e-3


def test_weighted_total_and_report() -> None:
    pts, nrm = sphere_points(200)
    b = 2
    pred = (pts + 0.002).expand(b, -1, -1)
    out = AvatarOutput(
        points=pred,
        normals=nrm.expand(b, -1, -1),
        residuals=torch.full((b, 200, 3), 0.001),
        corrections=torch.full((200, 3), 0.002),
        lbs_points=pred,
    )
    geom = torch.full((200, 8), 0.1)
    cfg = LossConfig()
    terms = avatar_loss(out, geom, pts.expand(b, -1, -1), nrm.expand(b, -1, -1), cfg)
    assert terms.residual == pytest.approx(3e-6)
    assert terms.correction == pytest.approx(1.2e-5)
    assert terms.geom == pytest.approx(0.01)
    assert terms.normal_weight == 1.0
    assert float(terms.total) == pytest.approx(total_from_terms(terms, cfg), rel=1e-5)
    assert set(terms.as_dict()) >= {"total", "point_to_plane", "point_to_point", "normal", "residual"}


def test_normal_schedule_follows_the_reference() -> None:
    cfg = LossConfig()
    assert (cfg.point_to_plane, cfg.point_to_point, cfg.normal, cfg.residual, cfg.correction, cfg.geom) == (
        1e4,
        1e4,
        1.0,
        2e3,
        4e2,
        1.0,
    )
    assert cfg.normal_start_epoch(401) == 250
    assert cfg.normal_weight_at(249, 401) == 0.0
    assert cfg.normal_weight_at(250, 401) == 1.0
    assert cfg.normal_weight_at(5, 10) == 0.0 and cfg.normal_weight_at(6, 10) == 1.0
    assert LossConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InvalidInputError, match="fraction"):
        LossConfig(normal_start_fraction=1.5)
