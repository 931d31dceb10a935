"""Bounded decompression of npz archives (fite_core/data/npz.py): unknown scan members refused before
anything is inflated, a per-member ratio cap, a per-input budget, the same in zips of frames."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from fite_core.data import load_pose_sequence, load_scan
from fite_core.data.npz import DecompressionBudget, read_npz
from fite_core.errors import InvalidInputError, ResourceLimitError
from tests.bombs import stored_zip, zero_npz


@pytest.fixture
def opened(monkeypatch) -> list[str]:
    """Names of the zip members opened (inflated, if only their header) while the test runs."""
    names: list[str] = []
    real = zipfile.ZipFile.open

    def spy(self, name, *args, **kwargs):
        names.append(name if isinstance(name, str) else name.filename)
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    return names


def test_a_scan_with_unknown_members_is_refused_before_any_is_inflated(tmp_path, opened) -> None:
    path = zero_npz(tmp_path / "bomb.npz", ("blob_a", "blob_b"), mib=64, extra={"pose": np.zeros(72)})
    with pytest.raises(InvalidInputError, match=r"not keys of this format: \['blob_a.npy', 'blob_b.npy'\]") as e:
        load_scan(path)
    assert "allowed keys: pose, transl, scan_v" in e.value.accepted
    assert opened == []


def test_members_not_asked_for_are_never_inflated(tmp_path, opened) -> None:
    """A pose read (any extra key allowed, as AMASS files carry many) opens only the headers of others."""
    path = zero_npz(tmp_path / "f.npz", ("blob",), mib=64, extra={"pose": np.zeros(72), "transl": np.zeros(3)})
    got = read_npz(path, "x", keys=("pose", "transl"))
    assert sorted(got.arrays) == ["pose", "transl"] and "blob" in got.keys
    assert opened.count("blob.npy") == 1  # its header only (the object-array and shape checks)


def test_a_loaded_member_over_the_ratio_cap_is_refused(tmp_path) -> None:
    path = zero_npz(tmp_path / "z.npz", ("a",), mib=8)
    with pytest.raises(ResourceLimitError, match=r"member 'a.npy' unpacks to 8 MiB from .* a decompression bomb"):
        read_npz(path, "x", keys=("a",))
    small = tmp_path / "small.npz"
    np.savez_compressed(small, a=np.zeros(2**17 - 100))  # under the ratio floor: a zero pose is fine
    assert read_npz(small, "x").arrays["a"].size == 2**17 - 100


def test_the_budget_is_shared_by_the_reads_of_one_input(tmp_path) -> None:
    path = tmp_path / "r.npz"
    np.savez(path, a=np.random.default_rng(0).random(100_000))  # 800 KB, incompressible
    budget = DecompressionBudget(1_000_000)
    read_npz(path, "x", budget=budget)
    assert 800_000 <= budget.used_bytes < 1_000_000
    with pytest.raises(ResourceLimitError, match=r"over the input's budget of 976.6 KiB unpacked"):
        read_npz(path, "x", budget=budget)


def test_a_frame_zip_member_over_the_ratio_cap_is_refused(tmp_path) -> None:
    frame = zero_npz(tmp_path / "f.npz", ("pose",), mib=8)
    nested = stored_zip(tmp_path / "frames.zip", {"0001.npz": frame})
    # the frame is stored in the zip (ratio 1) but its own member is a bomb: refused when the frame is read
    with pytest.raises(ResourceLimitError, match="decompression bomb"):
        load_pose_sequence(nested)
    deflated = tmp_path / "deflated.zip"
    with zipfile.ZipFile(deflated, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("0001.npz", bytes(16 * 2**20))  # a 16 MiB "frame" of zeros: refused before it is read
    with pytest.raises(ResourceLimitError, match=r"member '0001.npz' unpacks to 16 MiB"):
        load_pose_sequence(deflated)
