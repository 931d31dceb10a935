"""read_fit_betas: the optional shape coefficients of a fit file (JSON or npz)."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from fite_core.data import read_fit_betas
from fite_core.data.fit import MAX_BETAS, load_fit
from fite_core.errors import InvalidInputError, ShapeError


def _json(tmp_path: Path, **extra: object) -> Path:
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"pose": [0.0] * 72, "transl": [0.0, 1.0, 0.0], **extra}))
    return path


def test_betas_from_json(tmp_path):
    path = _json(tmp_path, betas=[0.5, -1.25, 2])
    betas = read_fit_betas(path)
    assert betas is not None and betas.dtype == np.float64
    np.testing.assert_array_equal(betas, [0.5, -1.25, 2.0])
    assert load_fit(path).pose.shape == (72,), "the fit itself still reads"


def test_betas_from_npz(tmp_path):
    np.savez(tmp_path / "f.npz", pose=np.zeros(72), transl=np.zeros(3), betas=np.arange(10, dtype=np.float32))
    np.testing.assert_array_equal(read_fit_betas(tmp_path / "f.npz"), np.arange(10.0))


def test_betas_from_a_fite_scan_npz(tmp_path):
    from fite_core.synthetic import generate

    generate(tmp_path / "s", outfits=("tight",), frames=2, seed=0, config="test")
    scan = sorted((tmp_path / "s" / "tight" / "train").glob("*.npz"))[0]
    assert read_fit_betas(scan) is None
    with np.load(scan) as z:
        arrays = dict(z)
    np.savez(tmp_path / "scan.npz", **arrays, betas=np.full(16, 0.1))
    np.testing.assert_allclose(read_fit_betas(tmp_path / "scan.npz"), np.full(16, 0.1))


def test_absent_betas_are_none(tmp_path):
    assert read_fit_betas(_json(tmp_path)) is None
    assert read_fit_betas(_json(tmp_path, betas=None)) is None  # JSON null: absent
    np.savez(tmp_path / "f.npz", pose=np.zeros(72), transl=np.zeros(3))
    assert read_fit_betas(tmp_path / "f.npz") is None


@pytest.mark.parametrize(
    ("betas", "error", "message"),
    [
        ([], ShapeError, "betas has 0 values"),
        ([0.0] * (MAX_BETAS + 1), ShapeError, f"betas has {MAX_BETAS + 1} values"),
        ([[0.0, 1.0]], ShapeError, r"betas has shape \(1, 2\)"),
        (1.5, ShapeError, r"betas has shape \(\)"),
        (["a", "b"], InvalidInputError, "betas is not an array of numbers"),
        ([True, False], InvalidInputError, "betas is not an array of numbers"),
        ([0.0, [1.0, 2.0]], InvalidInputError, "betas is not an array of numbers"),
    ],
)
def test_bad_betas_in_json_say_what_is_accepted(tmp_path, betas, error, message):
    with pytest.raises(error, match=message) as info:
        read_fit_betas(_json(tmp_path, betas=betas))
    assert f"1 to {MAX_BETAS} finite shape coefficients" in str(info.value)
    assert info.value.source == str(tmp_path / "fit.json")


def test_non_finite_betas_are_refused(tmp_path):
    path = tmp_path / "fit.json"
    path.write_text('{"pose": [], "transl": [], "betas": [0.0, NaN, 1.0]}')
    with pytest.raises(InvalidInputError, match=r"betas contains 1 NaN/Inf value\(s\) \(first at index \(1,\)\)"):
        read_fit_betas(path)
    np.savez(tmp_path / "f.npz", betas=np.array([np.inf, 0.0]))
    with pytest.raises(InvalidInputError, match="NaN/Inf"):
        read_fit_betas(tmp_path / "f.npz")


def test_npz_betas_of_the_wrong_shape_or_kind(tmp_path):
    np.savez(tmp_path / "a.npz", betas=np.zeros((1, 10)))
    with pytest.raises(ShapeError, match=r"betas has shape \(1, 10\)"):
        read_fit_betas(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", betas=np.array(["x", "y"]))
    with pytest.raises(InvalidInputError, match="not an array of numbers"):
        read_fit_betas(tmp_path / "b.npz")


def test_pickles_are_never_loaded(tmp_path):
    np.savez(tmp_path / "obj.npz", betas=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InvalidInputError, match="object array.*pickles are never loaded"):
        read_fit_betas(tmp_path / "obj.npz")
    (tmp_path / "p.npz").write_bytes(pickle.dumps({"betas": np.zeros(10)}))
    with pytest.raises(InvalidInputError, match="is a Python pickle"):
        read_fit_betas(tmp_path / "p.npz")


def test_unreadable_fit_files(tmp_path):
    with pytest.raises(InvalidInputError, match="file not found"):
        read_fit_betas(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text('{"betas": [1,')
    with pytest.raises(InvalidInputError, match="cannot be parsed as JSON"):
        read_fit_betas(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(InvalidInputError, match="top level is a list"):
        read_fit_betas(tmp_path / "list.json")
    shutil.copy(tmp_path / "list.json", tmp_path / "f.txt")
    with pytest.raises(InvalidInputError, match=r"unknown fit file type '\.txt'"):
        read_fit_betas(tmp_path / "f.txt")
