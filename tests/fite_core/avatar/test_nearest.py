from collections.abc import Iterator

import pytest
import torch

from fite_core.avatar.nearest import (
    gather_points,
    nearest_indices,
    nearest_indices_reference,
    resolve_method,
)
from fite_core.errors import InvalidInputError, ShapeError
from tests.fite_core.avatar.avatar_fixtures import single_thread


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with single_thread():
        yield


def _sets(b: int, m: int, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, m, 3, generator=g, dtype=torch.float64), torch.rand(b, k, 3, generator=g, dtype=torch.float64)


def _dist_of(query: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return (query - gather_points(ref, idx)).norm(dim=-1)


@pytest.mark.parametrize("method", ["cdist", "kdtree"])
@pytest.mark.parametrize(("m", "k"), [(37, 53), (53, 37), (1, 20), (20, 1)])
def test_indices_match_brute_force(method: str, m: int, k: int) -> None:
    query, ref = _sets(2, m, k, seed=m * 100 + k)
    want = nearest_indices_reference(query, ref)
    got = nearest_indices(query, ref, method=method, chunk_size=7)
    assert torch.equal(got, want)


@pytest.mark.parametrize("method", ["cdist", "kdtree"])
def test_ties_give_a_nearest_point(method: str) -> None:
    # duplicated reference points and query points equidistant from two references
    ref = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [0.0, 2, 0]]], dtype=torch.float64)
    query = torch.tensor([[[0.5, 0, 0], [0.0, 0, 0], [1.0, 0.1, 0], [0.0, 1.0, 0], [0.2, 0.3, 0.1]]])
    query = query.double()
    got = nearest_indices(query, ref, method=method)
    want = nearest_indices_reference(query, ref)
    assert torch.allclose(_dist_of(query, ref, got), _dist_of(query, ref, want), atol=1e-12)
    assert want[0, 1] == 0  # the reference loop takes the first of the tied duplicates


def test_auto_picks_kdtree_for_large_cpu_sets() -> None:
    small, big = torch.zeros(1, 10, 3), torch.zeros(1, 1 << 12, 3)
    assert resolve_method("auto", small, small) == "cdist"
    assert resolve_method("auto", big, big) == "kdtree"
    with pytest.raises(InvalidInputError, match="cdist"):
        resolve_method("faiss", small, small)


def test_large_sets_agree_between_methods() -> None:
    query, ref = _sets(1, 3000, 2000, seed=3)
    a = nearest_indices(query, ref, method="cdist")
    b = nearest_indices(query, ref, method="kdtree")
    assert torch.allclose(_dist_of(query, ref, a), _dist_of(query, ref, b), atol=1e-9)


def test_gather_is_differentiable_in_points() -> None:
    points = torch.rand(2, 6, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([[0, 0, 5], [1, 2, 2]])
    gathered = gather_points(points, idx)
    assert torch.equal(gathered[1, 2], points[1, 2])
    gathered.sum().backward()
    assert points.grad is not None
    assert points.grad[0, 0, 0] == 2 and points.grad[0, 1, 0] == 0 and points.grad[1, 2, 1] == 2


def test_bad_shapes_are_rejected() -> None:
    with pytest.raises(ShapeError, match="same B and C"):
        nearest_indices(torch.zeros(1, 4, 3), torch.zeros(2, 4, 3))
    with pytest.raises(ShapeError, match="at least one"):
        nearest_indices(torch.zeros(1, 4, 3), torch.zeros(1, 0, 3))
