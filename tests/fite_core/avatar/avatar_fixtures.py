"""Small synthetic inputs for the stage-two network tests (no body model needed)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor

from fite_core.avatar.config import AvatarNetConfig, CorrectorConfig, DecoderConfig, UNetConfig
from fite_core.body.lbs import homogeneous, rodrigues

NUM_JOINTS = 5

TINY = AvatarNetConfig(
    unet=UNetConfig(resolution=16, widths=(4, 8, 8), out_channels=4),
    decoder=DecoderConfig(trunk_widths=(32, 32), head_widths=(32,)),
    corrector=CorrectorConfig(hidden_widths=(16, 16)),
    geom_dim=8,
)


def sphere_points(n: int, radius: float = 0.4, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Points on a sphere (inside the reference render box) and their outward normals."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return d * radius + torch.tensor([0.0, -0.2, 0.0]), d


def random_weights(n: int, j: int = NUM_JOINTS, seed: int = 0) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(3.0 * torch.randn(n, j, generator=g), -1)


def random_transforms(b: int, j: int = NUM_JOINTS, seed: int = 0, angle: float = 0.5) -> Tensor:
    """Random rigid transforms per pose and joint (B J 4 4)."""
    g = torch.Generator().manual_seed(seed)
    rot = rodrigues(angle * torch.randn(b, j, 3, generator=g))
    return homogeneous(rot, 0.1 * torch.randn(b, j, 3, generator=g))


def random_posmaps(b: int, config: AvatarNetConfig, seed: int = 0) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    r = config.resolution
    return 0.5 * torch.randn(b, config.num_views, 3, r, r, generator=g)


@contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one thread: these tests use tiny tensors, for which a second OpenMP thread only
    adds synchronisation (and, on a loaded 2-core machine, waits of up to a second per op)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
