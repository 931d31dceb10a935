import math

import pytest
import torch

from fite_core.errors import ShapeError
from fite_core.template.aggregation import (
    candidate_logits,
    candidate_logits_dense,
    masked_bce,
    max_logit,
    soft_blend,
)
from fite_core.template.config import CPU_NETWORK
from fite_core.template.network import OccupancyNetwork


def _by_hand(logits, valid, s=5.0):
    """One point at a time, straight from the definition."""
    out = torch.zeros(logits.shape[:2])
    for b in range(logits.shape[0]):
        for n in range(logits.shape[1]):
            p = [torch.sigmoid(v) for v, ok in zip(logits[b, n], valid[b, n], strict=True) if ok]
            if p:
                w = [math.exp(s * float(q)) for q in p]
                out[b, n] = sum(wi * float(q) for wi, q in zip(w, p, strict=True)) / sum(w)
    return out


def test_soft_blend_matches_its_definition_and_ignores_invalid():
    g = torch.Generator().manual_seed(0)
    logits = 3 * torch.randn(2, 6, 4, generator=g)
    valid = torch.rand(2, 6, 4, generator=g) > 0.4
    valid[0, 0] = False
    res = soft_blend(logits, valid)
    assert torch.allclose(res.value, _by_hand(logits, valid), atol=1e-6)
    assert not res.has_candidate[0, 0] and res.value[0, 0] == 0.0
    # an invalid candidate's value does not matter
    changed = torch.where(valid, logits, torch.full_like(logits, 50.0))
    assert torch.allclose(soft_blend(changed, valid).value, res.value)
    # the soft blend lies between the mean and the max probability of the valid candidates
    p = torch.sigmoid(logits)
    for b, n in [(0, 1), (1, 2), (1, 5)]:
        if valid[b, n].any():
            q = p[b, n][valid[b, n]]
            assert q.mean() - 1e-6 <= res.value[b, n] <= q.max() + 1e-6


def test_max_logit_takes_the_largest_valid_and_minus_inf_without_candidates():
    logits = torch.tensor([[[1.0, 5.0, -2.0], [0.0, 1.0, 2.0]]])
    valid = torch.tensor([[[True, False, True], [False, False, False]]])
    res = max_logit(logits, valid)
    assert res.value[0, 0] == 1.0 and res.value[0, 1] == float("-inf")
    assert res.has_candidate.tolist() == [[True, False]]
    with pytest.raises(ShapeError, match="B x N x I"):
        max_logit(logits, valid[..., :2])


def test_packed_candidate_logits_match_dense_values_and_gradients():
    torch.manual_seed(0)
    net = OccupancyNetwork(CPU_NETWORK)
    cands = 0.5 * torch.randn(2, 7, 3, 3)
    valid = torch.rand(2, 7, 3) > 0.5
    pose = 0.3 * torch.randn(2, 72)
    labels = (torch.rand(2, 7) > 0.5).float()

    def loss_and_grads(fn):
        net.zero_grad()
        logits = fn(net, cands, valid, pose)
        blend = soft_blend(logits, valid)
        loss = masked_bce(blend.value, labels, blend.has_candidate)
        loss.backward()
        return logits.detach(), loss.detach(), [p.grad.clone() for p in net.parameters()]

    a_logits, a_loss, a_grads = loss_and_grads(candidate_logits)
    b_logits, b_loss, b_grads = loss_and_grads(candidate_logits_dense)
    assert torch.allclose(a_logits[valid], b_logits[valid], atol=1e-6)
    assert (a_logits[~valid] == float("-inf")).all()
    assert torch.allclose(a_loss, b_loss, atol=1e-6)
    for ga, gb in zip(a_grads, b_grads, strict=True):
        assert torch.isfinite(ga).all()
        assert torch.allclose(ga, gb, atol=1e-6)


def test_masked_bce_leaves_out_points_without_candidates():
    prob = torch.tensor([[0.9, 0.2, 0.0]])
    labels = torch.tensor([[1.0, 0.0, 1.0]])
    mask = torch.tensor([[True, True, False]])
    expected = -(math.log(0.9) + math.log(0.8)) / 2
    assert abs(float(masked_bce(prob, labels, mask)) - expected) < 1e-6
    empty = masked_bce(prob.requires_grad_(), labels, torch.zeros_like(mask))
    assert float(empty.detach()) == 0.0 and empty.requires_grad
