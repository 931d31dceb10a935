"""Stage two's losses: against a brute-force numpy computation, shifts with known answers, gradients."""

from collections.abc import Iterator

import numpy as np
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
    # mean over every element (points x 3 components) of |-n - n| = 2 |n_c|, as the reference averages
    assert flipped.normal.item() == pytest.approx(2.0 * nrm.abs().mean().item(), rel=1e-4)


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


def _brute_force_loss(
    pred: np.ndarray,
    pred_n: np.ndarray,
    gt: np.ndarray,
    gt_n: np.ndarray,
    res: np.ndarray,
    corr: np.ndarray,
    geom: np.ndarray,
    w: dict[str, float],
) -> dict[str, float]:
    """The reference's losses written out with plain loops (float64): nearest neighbours by scanning every
    point, each term a mean over every element as in FITE's / POP's training code (F.l1_loss(mean),
    torch.mean(r ** 2)); the Chamfer terms a mean over points of the squared (projected) distance."""
    b, n, _ = pred.shape
    m = gt.shape[1]
    p2plane = p2p = normal = 0.0
    for k in range(b):
        for i in range(n):
            j = min(range(m), key=lambda j: sum((pred[k, i, c] - gt[k, j, c]) ** 2 for c in range(3)))
            p2plane += sum((pred[k, i, c] - gt[k, j, c]) * gt_n[k, j, c] for c in range(3)) ** 2
            normal += sum(abs(pred_n[k, i, c] - gt_n[k, j, c]) for c in range(3))
        for j in range(m):
            i = min(range(n), key=lambda i: sum((pred[k, i, c] - gt[k, j, c]) ** 2 for c in range(3)))
            p2p += sum((pred[k, i, c] - gt[k, j, c]) ** 2 for c in range(3))
    terms = {
        "point_to_plane": p2plane / (b * n),
        "point_to_point": p2p / (b * m),
        "normal": normal / (b * n * 3),
        "residual": sum(float(x) ** 2 for x in res.reshape(-1)) / res.size,
        "correction": sum(float(x) ** 2 for x in corr.reshape(-1)) / corr.size,
        "geom": sum(float(x) ** 2 for x in geom.reshape(-1)) / geom.size,
    }
    terms["total"] = sum(w[k] * v for k, v in terms.items())
    return terms


def test_loss_matches_a_brute_force_computation() -> None:
    g = torch.Generator().manual_seed(3)
    b, n, m = 2, 23, 31
    gt = torch.rand(b, m, 3, generator=g, dtype=torch.float64)
    gt_n = torch.nn.functional.normalize(torch.randn(b, m, 3, generator=g, dtype=torch.float64), dim=-1)
    pred = gt[:, :n] + 0.05 * torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    pred_n = torch.nn.functional.normalize(torch.randn(b, n, 3, generator=g, dtype=torch.float64), dim=-1)
    res = 0.01 * torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    corr = 0.005 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    geom = 0.1 * torch.randn(n, 8, generator=g, dtype=torch.float64)
    out = AvatarOutput(points=pred, normals=pred_n, residuals=res, corrections=corr, lbs_points=pred - res)
    cfg = LossConfig(normal=0.7, residual=2e3, correction=4e2, geom=1.5)
    w = {
        "point_to_plane": cfg.point_to_plane,
        "point_to_point": cfg.point_to_point,
        "normal": cfg.normal,
        "residual": cfg.residual,
        "correction": cfg.correction,
        "geom": cfg.geom,
    }
    want = _brute_force_loss(*(t.numpy() for t in (pred, pred_n, gt, gt_n, res, corr, geom)), w)
    for method in ("cdist", "kdtree"):
        terms = avatar_loss(out, geom, gt, gt_n, cfg, method=method)
        got = terms.as_dict()
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=1e-9), (method, key)
        assert terms.normal_weight == 0.7
        assert float(terms.total) == pytest.approx(total_from_terms(terms, cfg), rel=1e-9)
    # the schedule's weight replaces config.normal
    off = avatar_loss(out, geom, gt, gt_n, cfg, normal_weight=0.0)
    assert float(off.total) == pytest.approx(want["total"] - 0.7 * want["normal"], rel=1e-9)
    # and the residual schedule's weight replaces config.residual
    assert terms.residual_weight == 2e3
    half = avatar_loss(out, geom, gt, gt_n, cfg, residual_weight=1e3)
    assert float(half.total) == pytest.approx(want["total"] - 1e3 * want["residual"], rel=1e-9)
    assert half.as_dict()["residual_weight"] == 1e3
    assert float(half.total) == pytest.approx(total_from_terms(half, cfg), rel=1e-9)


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


def _pop_adjust(init: float, epoch: int, mode: str, start: int, every: int) -> float:
    """POP's adjust_loss_weights, epoch by epoch (qianlim/POP lib/utils_train.py), as the reference."""
    if epoch < start:
        return init * 1e-6 if mode == "rise" else init
    return init * ((1.05 if mode == "rise" else 0.85) ** ((epoch - start) // every))


def _pop_schedule(epochs: int) -> LossConfig:
    """POP's schedule (start 250, every 400 epochs) as fractions of ``epochs``."""
    return LossConfig(
        normal_warmup=1e-6,
        normal_start_fraction=250 / epochs,
        normal_ramp=1.05,
        normal_ramp_every_fraction=400 / epochs,
        residual_decay=0.85,
        residual_decay_start_fraction=250 / epochs,
        residual_decay_every_fraction=400 / epochs,
    )


@pytest.mark.parametrize("epochs", [500, 2000])
def test_stepped_schedules_follow_pops_adjust_loss_weights(epochs: int) -> None:
    """500: POP's own run (the ramp and the decay never reach their first period); 2000: four periods."""
    cfg = _pop_schedule(epochs)
    for e in range(epochs):
        assert cfg.normal_weight_at(e, epochs) == pytest.approx(_pop_adjust(1.0, e, "rise", 250, 400), rel=1e-12)
        assert cfg.residual_weight_at(e, epochs) == pytest.approx(_pop_adjust(2e3, e, "decay", 250, 400), rel=1e-12)
    last = epochs - 1
    assert cfg.normal_weight_at(last, epochs) == pytest.approx(1.05 ** ((last - 250) // 400))
    if epochs == 2000:
        assert cfg.residual_weight_at(1849, 2000) == pytest.approx(2e3 * 0.85**3)
        assert cfg.residual_weight_at(1850, 2000) == pytest.approx(2e3 * 0.85**4)


def test_default_schedules_are_fites() -> None:
    cfg = LossConfig()
    assert all(cfg.residual_weight_at(s, 401) == 2e3 for s in range(401))
    assert all(cfg.normal_weight_at(s, 401) == 1.0 for s in range(250, 401))
    assert LossConfig.from_dict(_pop_schedule(500).to_dict()) == _pop_schedule(500)
    with pytest.raises(InvalidInputError, match="residual_decay_start_fraction"):
        LossConfig(residual_decay_start_fraction=1.2)
    with pytest.raises(InvalidInputError, match="normal_ramp_every_fraction"):
        LossConfig(normal_ramp_every_fraction=0.0)
    with pytest.raises(InvalidInputError, match="residual_decay"):
        LossConfig(residual_decay=0.0)
    with pytest.raises(InvalidInputError, match="step -1"):
        cfg.residual_weight_at(-1, 10)
