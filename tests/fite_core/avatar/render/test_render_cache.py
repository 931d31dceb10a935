"""The position-map cache: hits, lazy posing of misses, LRU bound, disk layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite_core.avatar.render import PosMapCache, RenderConfig, render_position_maps
from fite_core.errors import InvalidInputError

REF = RenderConfig(resolution=32, backend="reference")


def _poses(n: int) -> np.ndarray:
    return np.arange(n * 72, dtype=np.float32).reshape(n, 72) / 1000.0


def test_each_pose_renders_once_and_misses_are_posed_lazily(blob_mesh, blob_posed):
    cache = PosMapCache()
    calls: list[list[int]] = []

    def posed_fn(idx: list[int]) -> np.ndarray:
        calls.append(idx)
        return blob_posed[idx]

    poses = _poses(3)
    first = cache.render(blob_mesh, posed_fn, REF, poses=poses[:2])
    assert calls == [[0, 1]] and cache.stats.rendered == 2 and first.backend == "reference"
    second = cache.render(blob_mesh, posed_fn, REF, poses=poses)
    assert calls == [[0, 1], [2]] and cache.stats.rendered == 3 and cache.stats.memory_hits == 2
    assert torch.equal(second.maps[:2], first.maps)
    direct = render_position_maps(blob_mesh, blob_posed, REF)
    assert torch.equal(second.maps, direct.maps) and torch.equal(second.masks, direct.masks)
    third = cache.render(blob_mesh, posed_fn, REF, poses=poses)
    assert third.backend == "cache" and len(calls) == 2


def test_key_by_posed_positions_and_by_config(blob_mesh, blob_posed):
    cache = PosMapCache()
    cache.render(blob_mesh, blob_posed, REF)
    cache.render(blob_mesh, blob_posed, REF)
    assert cache.stats.rendered == 3 and cache.stats.memory_hits == 3
    cache.render(blob_mesh, blob_posed[:1], RenderConfig(resolution=16, backend="reference"))
    assert cache.stats.rendered == 4  # another resolution is another entry


def test_memory_layer_is_bounded_lru(blob_mesh, blob_posed):
    entry_bytes = 4 * 3 * 32 * 32 * 4 + 4 * 32 * 32
    cache = PosMapCache(max_bytes=2 * entry_bytes)
    poses = _poses(3)
    cache.render(blob_mesh, blob_posed, REF, poses=poses)
    assert len(cache) == 2 and cache.memory_bytes == 2 * entry_bytes
    cache.render(blob_mesh, blob_posed[2:], REF, poses=poses[2:])  # most recent: a hit
    assert cache.stats.memory_hits == 1
    cache.render(blob_mesh, blob_posed[:1], REF, poses=poses[:1])  # evicted first: rendered again
    assert cache.stats.rendered == 4


def test_disk_layer_survives_a_new_cache_and_ignores_corrupt_files(tmp_path, blob_mesh, blob_posed):
    poses = _poses(2)
    a = PosMapCache(directory=tmp_path)
    ref = a.render(blob_mesh, blob_posed[:2], REF, poses=poses)
    files = sorted(tmp_path.rglob("*.npz"))
    assert len(files) == 2 and not list(tmp_path.rglob("*.tmp*"))
    b = PosMapCache(directory=tmp_path)
    again = b.render(blob_mesh, blob_posed[:2], REF, poses=poses)
    assert b.stats.disk_hits == 2 and b.stats.rendered == 0
    assert torch.equal(again.maps, ref.maps) and torch.equal(again.masks, ref.masks)
    files[0].write_bytes(b"not an npz")
    c = PosMapCache(directory=tmp_path)
    fixed = c.render(blob_mesh, blob_posed[:2], REF, poses=poses)
    assert c.stats.rendered == 1 and c.stats.disk_hits == 1
    assert torch.equal(fixed.maps, ref.maps)


def test_cache_input_errors(blob_mesh, blob_posed):
    cache = PosMapCache()
    with pytest.raises(InvalidInputError, match="pose keys"):
        cache.render(blob_mesh, lambda idx: blob_posed[idx], REF)
    with pytest.raises(InvalidInputError, match="2 pose keys for 3"):
        cache.render(blob_mesh, blob_posed, REF, poses=_poses(2))
    with pytest.raises(InvalidInputError, match="returned 1 poses for 2"):
        cache.render(blob_mesh, lambda idx: blob_posed[:1], REF, poses=_poses(2))
    with pytest.raises(InvalidInputError, match="max_bytes"):
        PosMapCache(max_bytes=-1)
