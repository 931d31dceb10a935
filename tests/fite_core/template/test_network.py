import math
from dataclasses import replace

import pytest
import torch

from fite_core.errors import ShapeError
from fite_core.template.config import CPU_NETWORK, NetworkConfig
from fite_core.template.network import OccupancyNetwork, fibonacci_sphere
from fite_core.train import count_parameters

PAPER_PARAMETERS = 466_000  # FITE_NOTES.md: "about 466k parameters"


def test_paper_network_has_about_466k_parameters():
    net = OccupancyNetwork(NetworkConfig())
    assert abs(count_parameters(net) - PAPER_PARAMETERS) / PAPER_PARAMETERS < 0.01
    assert count_parameters(OccupancyNetwork(CPU_NETWORK)) < count_parameters(net) / 4


@pytest.mark.parametrize("config", [NetworkConfig(), CPU_NETWORK], ids=["paper", "cpu"])
def test_geometric_init_is_a_sphere_of_positive_inside(config):
    torch.manual_seed(0)
    net = OccupancyNetwork(config)
    centre = torch.tensor(config.init_center)
    r = config.init_radius
    dirs = fibonacci_sphere(200)
    pose = 0.3 * torch.randn(2, 72)
    radii = torch.linspace(0.0, 2.0 * r, 41)
    pts = centre + radii[:, None, None] * dirs[None]  # radii x dirs x 3
    with torch.no_grad():
        logit = net(pts.reshape(1, -1, 3).expand(2, -1, -1), pose).reshape(2, len(radii), -1)
    assert torch.allclose(logit[0], logit[1])  # the pose code enters with zero weights at init
    logit = logit[0]
    assert (logit[0] > 0).all()  # centre inside
    assert (logit[-1] < 0).all()  # twice the radius: outside in every direction
    # first sign change along each ray, on average at the radius
    crossing = radii[(logit < 0).float().argmax(0)]
    assert abs(float(crossing.mean()) - r) < 0.1 * r
    # the mean profile falls monotonically, like r - |x - c|, with a slope of about -1 near the radius
    mean_profile = logit.mean(1)
    assert (mean_profile.diff() < 0).all()
    band = (radii >= 0.5 * r) & (radii <= 1.5 * r)
    slope = (mean_profile[band][-1] - mean_profile[band][0]) / (radii[band][-1] - radii[band][0])
    assert -1.3 < float(slope) < -0.6


def test_shapes_gradients_and_checks():
    net = OccupancyNetwork(CPU_NETWORK)
    pts = torch.randn(2, 5, 3)
    pose = torch.randn(2, 72, requires_grad=True)
    out = net(pts, pose)
    assert out.shape == (2, 5)
    assert net(torch.randn(2, 4, 3, 3), pose).shape == (2, 4, 3)
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    assert pose.grad is not None
    # the pose code enters at the skip layer: with zero weights at init, pose grads come from later training only
    net.layers[CPU_NETWORK.skip_layer].parametrizations.weight.original1.data.normal_()
    a, b = net(pts, torch.zeros(2, 72)), net(pts, torch.full((2, 72), 0.5))
    assert not torch.allclose(a, b)
    with pytest.raises(ShapeError, match="B x 72"):
        net(pts, torch.zeros(2, 69))
    with pytest.raises(ShapeError, match="same B"):
        net(pts, torch.zeros(3, 72))


def test_pose_feature_scale():
    net = OccupancyNetwork(CPU_NETWORK)
    pose = torch.zeros(1, 72)
    pose[0, :3] = 1.0  # the root is not part of the condition
    assert torch.allclose(net.embed_pose(pose), net.embed_pose(torch.zeros(1, 72)))
    pose[0, 5] = math.pi
    expected = net.pose_embedding.bias + net.pose_embedding.weight[:, 2]
    assert torch.allclose(net.embed_pose(pose)[0], expected)


def test_init_logit_scale_scales_the_initial_function():
    torch.manual_seed(0)
    base = OccupancyNetwork(CPU_NETWORK)
    torch.manual_seed(0)
    sharp = OccupancyNetwork(replace(CPU_NETWORK, init_logit_scale=10.0))
    pts, pose = torch.randn(1, 50, 3), torch.zeros(1, 72)
    with torch.no_grad():
        assert torch.allclose(sharp(pts, pose), 10.0 * base(pts, pose), rtol=1e-4, atol=1e-5)
