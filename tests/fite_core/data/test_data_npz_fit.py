"""Safe npz reading (no pickles, no object arrays) and body fits (JSON / npz)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from fite_core.data.fit import Fit, fit_from_arrays, load_fit, save_fit
from fite_core.data.npz import read_npz
from fite_core.errors import InvalidInputError, ShapeError
from tests.fite_core.data.data_fixtures import random_pose, write_fit_json

ACCEPTED = "test arrays"


def test_object_array_is_refused_with_its_key(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, pose=np.zeros(72), meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InvalidInputError, match=r"key 'meta' holds an object array.*pickles are never loaded"):
        read_npz(path, ACCEPTED)
    # even when the key is not asked for
    with pytest.raises(InvalidInputError, match="object array"):
        read_npz(path, ACCEPTED, keys=("pose",))


def test_pickle_file_is_refused(tmp_path):
    path = tmp_path / "p.npz"
    path.write_bytes(pickle.dumps({"pose": np.zeros(72)}))
    with pytest.raises(InvalidInputError, match="is a Python pickle, not an npz archive; pickles are never loaded"):
        read_npz(path, ACCEPTED)


def test_npy_renamed_is_refused(tmp_path):
    path = tmp_path / "a.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(InvalidInputError, match=r"cannot be parsed as an npz \(zip\) archive; accepted: test arrays"):
        read_npz(path, ACCEPTED)


def test_empty_and_missing(tmp_path):
    (tmp_path / "e.npz").write_bytes(b"")
    with pytest.raises(InvalidInputError, match="is empty"):
        read_npz(tmp_path / "e.npz", ACCEPTED)
    with pytest.raises(InvalidInputError, match="file not found"):
        read_npz(tmp_path / "none.npz", ACCEPTED)


def test_reads_requested_keys_only(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, a=np.arange(3), b=np.ones(2), name=np.array("male"))
    got = read_npz(path, ACCEPTED, keys=("a", "zz"))
    assert got.keys == ("a", "b", "name") and list(got.arrays) == ["a"]
    assert read_npz(path.read_bytes(), ACCEPTED).arrays["name"].item() == "male"


# ------------------------------------------------------------------------------------------- fits


def test_fit_json_and_npz_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pose, transl = random_pose(rng), np.array([0.1, 1.0, -0.2])
    fit = load_fit(write_fit_json(tmp_path / "f.json", pose, transl))
    np.testing.assert_allclose(fit.pose, pose)
    np.testing.assert_allclose(fit.transl, transl)
    np.savez(tmp_path / "f.npz", pose=pose.reshape(1, 72), trans=transl)
    np.testing.assert_allclose(load_fit(tmp_path / "f.npz").pose, pose)
    back = load_fit(save_fit(tmp_path / "g.json", Fit(pose, transl)))
    np.testing.assert_allclose(back.pose, pose)


@pytest.mark.parametrize(
    ("pose_len", "pattern"),
    [(69, r"pose has 69 values; accepted: 72 axis-angle values"), (66, r"pose has 66 values \(22 joints")],
)
def test_fit_wrong_pose_length(tmp_path, pose_len, pattern):
    path = write_fit_json(tmp_path / "f.json", np.zeros(pose_len), np.zeros(3))
    with pytest.raises(ShapeError, match=pattern):
        load_fit(path)


def test_fit_wrong_transl_length(tmp_path):
    with pytest.raises(ShapeError, match=r"transl has 2 values; accepted: 3 values \(metres\)"):
        load_fit(write_fit_json(tmp_path / "f.json", np.zeros(72), np.zeros(2)))


def test_fit_nan_in_json(tmp_path):
    path = tmp_path / "f.json"
    path.write_text('{"pose": [' + ", ".join(["0"] * 71 + ["NaN"]) + '], "transl": [0, 0, 0]}')
    with pytest.raises(InvalidInputError, match=r"pose contains 1 NaN/Inf value\(s\) \(first at index \(71,\)\)"):
        load_fit(path)


def test_fit_unparsable_json(tmp_path):
    path = tmp_path / "f.json"
    path.write_text('{"pose": [0, 0')
    with pytest.raises(InvalidInputError, match=r"cannot be parsed as JSON.*accepted: a fit as JSON"):
        load_fit(path)


def test_fit_non_numeric_and_missing_keys(tmp_path):
    path = tmp_path / "f.json"
    path.write_text(json.dumps({"pose": ["a"] * 72, "transl": [0, 0, 0]}))
    with pytest.raises(InvalidInputError, match="pose is not an array of numbers"):
        load_fit(path)
    path.write_text(json.dumps({"transl": [0, 0, 0]}))
    with pytest.raises(InvalidInputError, match="no 'pose' key"):
        load_fit(path)
    path.write_text(json.dumps([1, 2]))
    with pytest.raises(InvalidInputError, match="top level is a list, not an object"):
        load_fit(path)


def test_fit_in_degrees_and_millimetres():
    with pytest.raises(InvalidInputError, match=r"joint rotation of 90.0 \(degrees\?\)"):
        fit_from_arrays(np.r_[np.zeros(69), 90.0, 0.0, 0.0], np.zeros(3))
    with pytest.raises(InvalidInputError, match=r"transl reaches 950.0 units \(centimetres or millimetres\?\)"):
        fit_from_arrays(np.zeros(72), [0.0, 950.0, 0.0])


def test_fit_unknown_type(tmp_path):
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(InvalidInputError, match=r"unknown fit file type '\.txt'.*accepted: a fit as JSON"):
        load_fit(tmp_path / "f.txt")
