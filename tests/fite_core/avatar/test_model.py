import math
from collections.abc import Iterator

import pytest
import torch

from fite_core.avatar.config import AvatarNetConfig, LossConfig
from fite_core.avatar.decoder import GeometricFeatures
from fite_core.avatar.losses import avatar_loss
from fite_core.avatar.model import PointAvatar
from fite_core.body.lbs import homogeneous, rodrigues, skin_points
from fite_core.errors import ShapeError
from tests.fite_core.avatar.avatar_fixtures import (
    NUM_JOINTS,
    TINY,
    random_posmaps,
    random_transforms,
    random_weights,
    single_thread,
    sphere_points,
)


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with single_thread():
        yield


N = 64
STEPS = 40


def _inputs(cfg: AvatarNetConfig, b: int = 2, n: int = N):
    pts, nrm = sphere_points(n)
    return random_posmaps(b, cfg), pts, nrm, random_weights(n), random_transforms(b)


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_shapes_and_unit_normals(name: str) -> None:
    torch.manual_seed(0)
    cfg = AvatarNetConfig.preset(name)
    model = PointAvatar(cfg)
    maps, pts, _, w, tr = _inputs(cfg, b=1)
    geom = 0.01 * torch.randn(N, cfg.geom_dim)
    with torch.no_grad():
        out = model(maps, pts, w, geom, tr, transl=torch.ones(1, 3))
    for t in (out.points, out.normals, out.residuals, out.lbs_points):
        assert t.shape == (1, N, 3)
    assert out.corrections.shape == (N, 3)
    assert torch.allclose(out.normals.norm(dim=-1), torch.ones(1, N), atol=1e-5)


def test_zero_features_start_from_the_lbs_template() -> None:
    torch.manual_seed(0)
    model = PointAvatar(TINY)
    maps, pts, _, w, tr = _inputs(TINY)
    transl = torch.tensor([[0.1, 0.2, 0.3], [-1.0, 0.0, 2.0]])
    out = model(maps, pts, w, torch.zeros(N, TINY.geom_dim), tr, transl=transl)
    want = skin_points(pts.expand(2, -1, -1), w, tr) + transl[:, None]
    assert torch.equal(out.corrections, torch.zeros(N, 3))
    assert torch.equal(out.residuals, torch.zeros(2, N, 3))
    assert torch.allclose(out.points, want, atol=1e-6)


def test_global_rotation_rotates_residuals_and_normals() -> None:
    torch.manual_seed(0)
    model = PointAvatar(TINY.__class__(**{**TINY.__dict__, "zero_init_outputs": False})).eval()
    maps, pts, _, w, tr = _inputs(TINY)
    geom = 0.3 * torch.randn(N, TINY.geom_dim)
    rot = rodrigues(torch.tensor([0.3, -1.1, 0.7]))
    rot_h = homogeneous(rot, torch.zeros(3))
    with torch.no_grad():
        a = model(maps, pts, w, geom, tr)
        b = model(maps, pts, w, geom, rot_h @ tr)
    assert a.residuals.abs().max() > 1e-4
    assert torch.allclose(b.residuals, a.residuals @ rot.T, atol=1e-6)
    assert torch.allclose(b.normals, a.normals @ rot.T, atol=1e-5)
    assert torch.allclose(b.points, a.points @ rot.T, atol=1e-5)


def test_gradients_reach_every_part() -> None:
    torch.manual_seed(0)
    cfg = TINY.__class__(**{**TINY.__dict__, "zero_init_outputs": False})
    model = PointAvatar(cfg)
    feats = GeometricFeatures({"a": N}, cfg.geom_dim, cfg.geom_init_std)
    maps, pts, nrm, w, tr = _inputs(cfg)
    out = model(maps, pts, w, feats("a"), tr)
    gt = skin_points(pts.expand(2, -1, -1), w, tr) + 0.01
    avatar_loss(out, feats("a"), gt, nrm.expand(2, -1, -1), LossConfig()).total.backward()
    parts = {f"unet{i}": u for i, u in enumerate(model.encoder.unets)}
    parts.update(corrector=model.corrector, decoder=model.decoder)
    for name, part in parts.items():
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, name
    assert feats("a").grad is not None and feats("a").grad.abs().sum() > 0


def test_tiny_overfit_reduces_the_loss() -> None:
    torch.manual_seed(0)
    model = PointAvatar(TINY)
    feats = GeometricFeatures({"a": N}, TINY.geom_dim, TINY.geom_init_std)
    maps, pts, nrm, w, _ = _inputs(TINY, b=1)
    tr = torch.eye(4).expand(1, NUM_JOINTS, 4, 4)
    offset = torch.tensor([0.01, 0.0, -0.005])
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(1))
    gt_pts, gt_n = (pts[perm] + offset)[None], nrm[perm]
    cfg = LossConfig()
    opt = torch.optim.Adam([*model.parameters(), *feats.parameters()], lr=3e-3)
    losses = []
    for _ in range(STEPS):
        opt.zero_grad()
        out = model(maps, pts, w, feats("a"), tr)
        terms = avatar_loss(out, feats("a"), gt_pts, gt_n[None], cfg, normal_weight=cfg.normal_warmup)
        terms.total.backward()
        opt.step()
        losses.append(float(terms.total.detach()))
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < losses[0] / 3


def test_bad_inputs_say_what_is_accepted() -> None:
    model = PointAvatar(TINY)
    maps, pts, _, w, tr = _inputs(TINY)
    geom = torch.zeros(N, TINY.geom_dim)
    with pytest.raises(ShapeError, match="x 4 x 4"):
        model(maps, pts, w, geom, tr[:, :3])
    with pytest.raises(ShapeError, match=f"{N} x {TINY.geom_dim}"):
        model(maps, pts, w, geom[:5], tr)
    with pytest.raises(ShapeError, match="B x 4 x 3 x 16 x 16"):
        model(maps[..., :8], pts, w, geom, tr)


def test_per_pose_point_sets_equal_one_shared_set_and_mix_outfits() -> None:
    """Points, weights, features and uv given per pose (B x N x ...) give exactly what the shared
    set gives; with two different sets each pose gets its own set's output (eval mode: BatchNorm
    by its running statistics, so the poses do not see each other)."""
    torch.manual_seed(0)
    model = PointAvatar(TINY).eval()
    maps, pts, _, w, tr = _inputs(TINY)
    geom = 0.1 * torch.randn(N, TINY.geom_dim)
    with torch.no_grad():
        shared = model(maps, pts, w, geom, tr)
        per_pose = model(maps, pts.expand(2, -1, -1), w.expand(2, -1, -1), geom.expand(2, -1, -1), tr)
        assert per_pose.corrections.shape == (2, N, 3)
        for a, b in ((shared.points, per_pose.points), (shared.normals, per_pose.normals)):
            assert torch.allclose(a, b, atol=1e-6)
        other_pts, _ = sphere_points(N)
        other_pts = 0.5 * other_pts[torch.randperm(N)]
        other_geom = 0.1 * torch.randn(N, TINY.geom_dim)
        mixed = model(maps, torch.stack([pts, other_pts]), torch.stack([w, w]), torch.stack([geom, other_geom]), tr)
        alone = model(maps[1:], other_pts, w, other_geom, tr[1:])
    assert torch.allclose(mixed.points[0], shared.points[0], atol=1e-6)
    assert torch.allclose(mixed.points[1], alone.points[0], atol=1e-6)
    with pytest.raises(ShapeError, match="2 x 64 x 8|geom"):
        model(maps, pts.expand(2, -1, -1), w.expand(2, -1, -1), geom, tr)
