"""The pose-conditioned occupancy network of stage one, in canonical space.

An MLP of ``hidden_layers`` x ``width`` with Softplus(β) activations and weight normalisation.
At hidden layer ``skip_layer`` the input is ``[h, x] / √2`` (the previous layer is 3 narrower, so
the width stays constant) followed by the pose code: the 69 non-root pose values / π through a
linear layer. No positional encoding. Output: one occupancy logit per point.

Sign convention: **inside -> positive logit** (occupancy = sigmoid(logit) > 0.5 inside).

Geometric initialisation (the idea of IGR/SAL, written for this sign): hidden weights
N(0, 2 / fan_out), zero biases, the pose-code columns of the skip layer zero (so the initial
function ignores the pose), and the output layer with weights N(-√π / √fan_in, 1e-4²) and bias
``+init_radius``; then the output layer is rescaled and shifted by a least-squares fit of the radial
profile (see :meth:`OccupancyNetwork._calibrate_output`). The initial logit is approximately
``init_logit_scale · (init_radius - |x - init_center|)``: the negated signed distance of a sphere
(metres; scale 1 by default), positive inside, zero near the radius.

Dimension legend: B batch (poses), N points (any number of extra point dimensions ``...`` is
accepted), E pose-code size, M flat points.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor, nn
from torch.nn.utils.parametrizations import weight_norm

from fite_core.body.joints import POSE_DIM
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.config import NetworkConfig

POINT_DIM = 3
ROOT_DIM = 3  # the global orientation is not part of the pose condition
POSE_FEATURE_DIM = POSE_DIM - ROOT_DIM  # 69
OUTPUT_INIT_STD = 1e-4
CALIBRATION_DIRECTIONS = 64
CALIBRATION_RADII = 11
CALIBRATION_RADIUS_RANGE = (0.5, 1.5)  # x init_radius: the band around the zero level


def fibonacci_sphere(count: int) -> Float[Tensor, "M 3"]:
    """``count`` near-evenly spread unit vectors (deterministic)."""
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    rho = (1.0 - z * z).sqrt()
    return torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), z], -1).float()


def pose_feature(pose: Float[Tensor, "B 72"]) -> Float[Tensor, "B 69"]:
    """The network's pose condition: the non-root axis-angle values divided by π."""
    if pose.ndim != 2 or pose.shape[1] != POSE_DIM:
        raise ShapeError(f"pose has shape {tuple(pose.shape)}", accepted=f"B x {POSE_DIM} axis-angle values")
    return pose[:, ROOT_DIM:] / math.pi


class OccupancyNetwork(nn.Module):
    """Occupancy logits of canonical points given a pose (see the module docstring)."""

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        cfg = config or NetworkConfig()
        if cfg.width <= POINT_DIM:
            raise InvalidInputError(f"width = {cfg.width}", f"a width above {POINT_DIM}")
        self.config = cfg
        self.pose_embedding = nn.Linear(POSE_FEATURE_DIM, cfg.pose_code_dim)
        layers: list[nn.Module] = []
        for k in range(cfg.hidden_layers + 1):
            fan_in = POINT_DIM if k == 0 else cfg.width
            if k == cfg.skip_layer:
                fan_in = cfg.width + cfg.pose_code_dim
            fan_out = 1 if k == cfg.hidden_layers else cfg.width
            if k + 1 == cfg.skip_layer:
                fan_out = cfg.width - POINT_DIM
            lin = nn.Linear(fan_in, fan_out)
            self._geometric_init(lin, k)
            layers.append(lin)
        self.layers = nn.ModuleList(layers)
        self.activation = nn.Softplus(beta=cfg.softplus_beta)
        self.register_buffer("center", torch.tensor(cfg.init_center, dtype=torch.float32), persistent=False)
        self._calibrate_output()
        for layer in self.layers:
            weight_norm(layer, name="weight", dim=0)

    @torch.no_grad()
    def _geometric_init(self, lin: nn.Linear, k: int) -> None:
        cfg = self.config
        if k == cfg.hidden_layers:
            nn.init.normal_(lin.weight, mean=-math.sqrt(math.pi) / math.sqrt(lin.in_features), std=OUTPUT_INIT_STD)
            nn.init.constant_(lin.bias, cfg.init_radius)
            return
        nn.init.normal_(lin.weight, mean=0.0, std=math.sqrt(2.0) / math.sqrt(lin.out_features))
        nn.init.zeros_(lin.bias)
        if k == cfg.skip_layer:
            lin.weight[:, cfg.width :] = 0.0  # the pose-code columns

    @torch.no_grad()
    def _calibrate_output(self) -> None:
        """Scale and shift the output layer so the radial profile fits ``s · (r - |x - c|)`` best.

        A finite-width random MLP only roughly follows the infinite-width argument of the
        geometric initialisation (its slope and offset drift with depth and the skip); a least-
        squares fit of ``a · f + b`` to ``r - |x - c|`` on fixed points (a Fibonacci sphere of
        directions times radii in [r/2, 3r/2]) restores the intended zero level on average.
        """
        cfg = self.config
        dirs = fibonacci_sphere(CALIBRATION_DIRECTIONS)
        lo, hi = CALIBRATION_RADIUS_RANGE
        radii = torch.linspace(lo * cfg.init_radius, hi * cfg.init_radius, CALIBRATION_RADII)
        offsets = (radii[:, None, None] * dirs[None]).reshape(-1, POINT_DIM)
        code = torch.zeros(offsets.shape[0], cfg.pose_code_dim)
        raw = self.decode(offsets + self.center, code)
        target = cfg.init_radius - offsets.norm(dim=-1)
        design = torch.stack([raw, torch.ones_like(raw)], -1)
        scale, shift = (cfg.init_logit_scale * torch.linalg.lstsq(design, target[:, None]).solution[:, 0]).tolist()
        out = self.layers[-1]
        out.weight.mul_(scale)
        out.bias.mul_(scale).add_(shift)

    def embed_pose(self, pose: Float[Tensor, "B 72"]) -> Float[Tensor, "B E"]:
        """The pose code of each pose."""
        return self.pose_embedding(pose_feature(pose))

    def decode(self, points: Float[Tensor, "... 3"], pose_code: Float[Tensor, "... E"]) -> Float[Tensor, "..."]:
        """Logits of points given one pose code per point (both with the same leading dimensions)."""
        if points.shape[-1] != POINT_DIM or points.shape[:-1] != pose_code.shape[:-1]:
            raise ShapeError(
                f"points {tuple(points.shape)} and pose codes {tuple(pose_code.shape)}",
                accepted=f"... x 3 points and ... x {self.config.pose_code_dim} codes with the same leading dimensions",
            )
        x = points - self.center
        h = x
        last = len(self.layers) - 1
        for k, layer in enumerate(self.layers):
            if k == self.config.skip_layer:
                h = torch.cat([torch.cat([h, x], -1) / math.sqrt(2.0), pose_code], -1)
            h = layer(h)
            if k < last:
                h = self.activation(h)
        return h[..., 0]

    def forward(self, points: Float[Tensor, "B N 3"], pose: Float[Tensor, "B 72"]) -> Float[Tensor, "B N"]:
        """Logits of ``points`` (B x ... x 3, any number of point dimensions) in pose ``pose``."""
        if points.ndim < 3 or points.shape[-1] != POINT_DIM or points.shape[0] != pose.shape[0]:
            raise ShapeError(
                f"points {tuple(points.shape)} for poses {tuple(pose.shape)}",
                accepted="points B x N x 3 (or B x ... x 3) and poses B x 72 with the same B",
            )
        code = self.embed_pose(pose)
        view = (code.shape[0],) + (1,) * (points.ndim - 2) + (code.shape[1],)
        code = code.reshape(view).expand(*points.shape[:-1], code.shape[1])
        return self.decode(points, code)
