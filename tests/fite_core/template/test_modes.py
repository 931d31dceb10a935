import numpy as np
import pytest
import torch
import trimesh

from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError
from fite_core.template.aggregation import masked_bce, training_occupancy
from fite_core.template.config import CPU_NETWORK, CorrespondenceConfig, SamplingConfig
from fite_core.template.correspondence import CorrespondenceSearch, skin_with_field
from fite_core.template.correspondence_modes import (
    CachedCorrespondences,
    RecomputeCorrespondences,
    make_correspondence_provider,
)
from fite_core.template.network import OccupancyNetwork
from fite_core.template.sampling import sample_training_set
from testkit.analytic_body import analytic_transforms, analytic_weights, random_pose
from tests.fite_core.template.agreement import agreeing_points, assert_searches_agree


def _scans(poses: torch.Tensor) -> list[Scan]:
    """Posed 'scans': a sphere around the pelvis skinned with the analytic field (closed meshes)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    canon = torch.as_tensor(sphere.vertices, dtype=torch.float32)[None]
    scans = []
    for k in range(poses.shape[0]):
        verts = skin_with_field(canon, analytic_weights, analytic_transforms(poses[k : k + 1]))[0].double().numpy()
        scans.append(
            Scan(poses[k].double().numpy(), np.zeros(3), verts, np.asarray(sphere.faces), verts, np.zeros_like(verts))
        )
    return scans


def test_cached_and_recompute_give_the_same_loss_and_gradients():
    poses = random_pose(3, std=0.2, seed=3)
    scans = _scans(poses)
    transforms = analytic_transforms(poses)
    samples = sample_training_set(
        scans, SamplingConfig(surface_points=120, uniform_points=30), np.random.default_rng(0)
    )
    search = CorrespondenceSearch(analytic_weights, CorrespondenceConfig())
    torch.manual_seed(0)
    net = OccupancyNetwork(CPU_NETWORK)

    def corr_of(provider):
        batch = provider.prepare(samples).select([2, 0])
        return batch, provider.get(batch)

    def loss_and_grads(batch, corr, points):
        net.zero_grad()
        occ = training_occupancy(net, corr.candidates, corr.valid, poses[batch.scan_index])
        loss = masked_bce(occ.value, batch.labels, occ.has_candidate & points)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in net.parameters()]

    cached = make_correspondence_provider(search, transforms, "cached")
    recompute = make_correspondence_provider(search, transforms, "recompute")
    assert isinstance(cached, CachedCorrespondences) and isinstance(recompute, RecomputeCorrespondences)
    (batch_c, corr_c), (batch_r, corr_r) = corr_of(cached), corr_of(recompute)
    assert torch.equal(batch_c.points, batch_r.points)
    assert corr_c.has_candidate.float().mean() > 0.9
    # The cache searched all three scans at once, recompute only the batch: another summation order,
    # so compare as chunked searches are compared, and the losses over the points whose masks agree.
    cfg = search.config
    assert_searches_agree(corr_c, corr_r, cfg.tolerance, cfg.merge_distance, cfg.max_steps // 2)
    same = agreeing_points(corr_c, corr_r)
    assert same.float().mean() > 0.99
    loss_c, grads_c = loss_and_grads(batch_c, corr_c, same)
    loss_r, grads_r = loss_and_grads(batch_r, corr_r, same)
    assert torch.allclose(loss_c, loss_r, rtol=1e-5, atol=1e-7)
    for gc, gr in zip(grads_c, grads_r, strict=True):
        assert torch.allclose(gc, gr, rtol=1e-4, atol=1e-7)
    assert any(float(g.abs().max()) > 0 for g in grads_c)


def test_cached_mode_needs_prepared_samples():
    poses = random_pose(2, seed=4)
    samples = sample_training_set(_scans(poses), SamplingConfig(surface_points=10, uniform_points=2))
    provider = make_correspondence_provider(
        CorrespondenceSearch(analytic_weights, CorrespondenceConfig(mode="cached")), analytic_transforms(poses)
    )
    with pytest.raises(InvalidInputError, match="prepare"):
        provider.get(samples.select([0]))
    prepared = provider.prepare(samples)
    assert prepared.correspondences is not None
    assert torch.equal(provider.get(prepared.select([1])).candidates, prepared.correspondences.candidates[1:])
    with pytest.raises(InvalidInputError, match="recompute | cached"):
        make_correspondence_provider(provider.search, analytic_transforms(poses), "never")
    bad = samples.select([0])
    bad = type(bad)(bad.points, bad.labels, torch.tensor([5]))
    with pytest.raises(InvalidInputError, match="indices below 2"):
        make_correspondence_provider(provider.search, analytic_transforms(poses), "recompute").get(bad)
