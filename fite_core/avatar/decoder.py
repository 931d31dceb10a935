"""Per-outfit geometric features g_k, the template corrector C and the shape decoder D.

- :class:`GeometricFeatures`: one auto-decoded ``N_k x C_geom`` parameter per outfit
  (initialised N(0, std²)), optimised like a network parameter.
- :class:`TemplateCorrector` (C): MLP on g_k only -> c_k = scale x C(g_k), the correction added
  to the template point before LBS.
- :class:`ShapeDecoder` (D): per-point MLP on ``[pose feature, g_k, canonical xyz]``; trunk of
  Linear + BatchNorm + Softplus layers, then the skip (``[trunk output, input]``) feeds two heads
  (residual, normal) of Linear + BatchNorm + Softplus layers ending in a plain 3-wide Linear.
  Per-point MLPs run as Linear layers on the flattened ``(B N) x C`` points, so BatchNorm
  normalises over all points of the batch.

Dimension legend: B batch (poses), N points, G C_geom, P C_pose, M flat points (B N).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor, nn

from fite_core.avatar.config import CorrectorConfig, DecoderConfig, Normalization
from fite_core.errors import InvalidInputError, ShapeError

POINT_DIM = 3
OUTPUT_DIM = 3


class GeometricFeatures(nn.Module):
    """Auto-decoded per-point features, one ``N_k x C_geom`` parameter per outfit."""

    def __init__(self, num_points: Mapping[str, int], dim: int, init_std: float, device: str = "cpu") -> None:
        super().__init__()
        if not num_points:
            raise InvalidInputError("no outfits", "at least one outfit name with its number of template points")
        self.dim = dim
        self.features = nn.ParameterDict()
        for name, n in num_points.items():
            if n < 1:
                raise InvalidInputError(f"outfit {name!r} has {n} template points", "at least one point")
            self.features[name] = nn.Parameter(torch.randn(n, dim, device=device) * init_std)

    @property
    def outfits(self) -> list[str]:
        return list(self.features.keys())

    def forward(self, outfit: str) -> Float[Tensor, "N G"]:
        if outfit not in self.features:
            raise InvalidInputError(f"unknown outfit {outfit!r}", " | ".join(self.outfits))
        return self.features[outfit]


def _norm_layer(kind: Normalization, width: int, groups: int) -> nn.Module | None:
    if kind == "batch":
        return nn.BatchNorm1d(width)
    if kind == "group":
        return nn.GroupNorm(groups, width)
    return None


def _mlp_block(in_dim: int, out_dim: int, beta: float, norm: Normalization, groups: int) -> nn.Sequential:
    layer = _norm_layer(norm, out_dim, groups)
    layers: list[nn.Module] = [nn.Linear(in_dim, out_dim, bias=layer is None)]
    if layer is not None:
        layers.append(layer)
    layers.append(nn.Softplus(beta=beta))
    return nn.Sequential(*layers)


def _stack(dims: tuple[int, ...], beta: float, norm: Normalization = "none", groups: int = 1) -> nn.Sequential:
    """Blocks dims[0] -> dims[1] -> ... -> dims[-1]."""
    return nn.Sequential(*[_mlp_block(a, b, beta, norm, groups) for a, b in zip(dims[:-1], dims[1:], strict=True)])


def _zero_(layer: nn.Linear) -> None:
    nn.init.zeros_(layer.weight)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)


class TemplateCorrector(nn.Module):
    """C: g_k -> c_k (metres), no BatchNorm (it sees one outfit's features only)."""

    def __init__(self, config: CorrectorConfig, geom_dim: int, zero_init_output: bool) -> None:
        super().__init__()
        self.config = config
        dims = (geom_dim, *config.hidden_widths)
        self.hidden = _stack(dims, config.softplus_beta)
        self.out = nn.Linear(dims[-1], OUTPUT_DIM)
        if zero_init_output:
            _zero_(self.out)

    def forward(self, geom: Float[Tensor, "... G"]) -> Float[Tensor, "... 3"]:
        return self.out(self.hidden(geom)) * self.config.scale


class _Head(nn.Module):
    def __init__(self, in_dim: int, config: DecoderConfig) -> None:
        super().__init__()
        dims = (in_dim, *config.head_widths)
        self.hidden = _stack(dims, config.softplus_beta, config.normalization, config.norm_groups)
        self.out = nn.Linear(dims[-1], OUTPUT_DIM)

    def forward(self, x: Float[Tensor, "M C"]) -> Float[Tensor, "M 3"]:
        return self.out(self.hidden(x))


@dataclass(frozen=True)
class DecoderOutput:
    """D's outputs in the local (canonical) frame, before scaling, rotation and normalisation."""

    residual: Float[Tensor, "B N 3"]
    normal: Float[Tensor, "B N 3"]


class ShapeDecoder(nn.Module):
    """D: ``[pose feature, g_k, xyz]`` -> (residual, normal) in the local (canonical) frame, unscaled."""

    def __init__(self, config: DecoderConfig, pose_dim: int, geom_dim: int, zero_init_residual: bool) -> None:
        super().__init__()
        self.config = config
        self.in_dim = pose_dim + geom_dim + POINT_DIM
        dims = (self.in_dim, *config.trunk_widths)
        self.trunk = _stack(dims, config.softplus_beta, config.normalization, config.norm_groups)
        skip_dim = dims[-1] + self.in_dim
        self.residual_head = _Head(skip_dim, config)
        self.normal_head = _Head(skip_dim, config)
        if zero_init_residual:
            _zero_(self.residual_head.out)

    def forward(
        self, pose_feat: Float[Tensor, "B N P"], geom: Float[Tensor, "B N G"], xyz: Float[Tensor, "B N 3"]
    ) -> DecoderOutput:
        """Residual and normal (unnormalised) per point, both in the canonical frame."""
        x = torch.cat([pose_feat, geom, xyz], -1)
        if x.shape[-1] != self.in_dim:
            raise ShapeError(
                f"decoder input has {x.shape[-1]} channels (pose {pose_feat.shape[-1]}, geom {geom.shape[-1]}, "
                f"xyz {xyz.shape[-1]})",
                accepted=f"{self.in_dim} channels in all",
            )
        b, n = x.shape[:2]
        flat = x.reshape(b * n, self.in_dim)
        h = torch.cat([self.trunk(flat), flat], -1)
        residual = self.residual_head(h).reshape(b, n, OUTPUT_DIM)
        normal = self.normal_head(h).reshape(b, n, OUTPUT_DIM)
        return DecoderOutput(residual=residual, normal=normal)
