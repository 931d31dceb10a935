"""api.core.pointbin: the compact binary format of animated point clouds."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from api.core.pointbin import DESCRIPTION, ENCODINGS, MAGIC, MEDIA_TYPE, decode, encode_frames
from fite_core.errors import InvalidInputError, ShapeError


def _frames(t=3, n=101, seed=0, scale=1.0, offset=0.0):
    rng = np.random.default_rng(seed)
    p = (rng.normal(size=(t, n, 3)) * scale + offset).astype(np.float32)
    nrm = rng.normal(size=(t, n, 3))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    return p, nrm.astype(np.float32)


def _split(data: bytes):
    magic, hlen = struct.unpack_from("<8sI", data, 0)
    head = data[12 : 12 + hlen]
    return magic, hlen, head, data[12 + hlen :]


def test_constants():
    assert MEDIA_TYPE == "application/vnd.fite.points"
    assert ENCODINGS == ("float32", "int16")
    assert MAGIC == b"FITEPTS1"


@pytest.mark.parametrize("n", [1, 2, 5, 101])
def test_float32_round_trip_is_exact(n):
    p, nrm = _frames(t=4, n=n)
    out = decode(encode_frames(p, nrm, fps=30.0, first_frame=7))
    assert out.points.dtype == np.float32 and out.normals.dtype == np.float32
    assert out.points.shape == (4, n, 3) and out.normals.shape == (4, n, 3)
    np.testing.assert_array_equal(out.points, p)
    np.testing.assert_array_equal(out.normals, nrm)
    assert out.frames == 4 and out.n_points == n


def test_float64_input_is_stored_as_float32():
    p, nrm = _frames()
    out = decode(encode_frames(p.astype(np.float64) + 1e-9, nrm.astype(np.float64)))
    np.testing.assert_array_equal(out.points, (p.astype(np.float64) + 1e-9).astype(np.float32))


def test_single_frame_n_by_3():
    p, nrm = _frames(t=1, n=10)
    out = decode(encode_frames(p[0], nrm[0]))
    assert out.points.shape == (1, 10, 3)
    assert out.header["frames"] == 1
    np.testing.assert_array_equal(out.points[0], p[0])


def test_float32_payload_layout_positions_then_normals_per_frame():
    p, nrm = _frames(t=2, n=3)
    data = encode_frames(p, nrm)
    _, hlen, _, payload = _split(data)
    vals = np.frombuffer(payload, dtype="<f4").reshape(2, 6 * 3)
    for t in range(2):
        np.testing.assert_array_equal(vals[t, :9], p[t].ravel())
        np.testing.assert_array_equal(vals[t, 9:], nrm[t].ravel())


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_header_members(encoding):
    p, nrm = _frames(t=5, n=17)
    data = encode_frames(p, nrm, encoding=encoding, fps=24.0, first_frame=10)
    magic, hlen, head, payload = _split(data)
    assert magic == MAGIC
    h = json.loads(head.decode("utf-8"))
    assert h["version"] == 1
    assert h["frames"] == 5 and h["points"] == 17
    assert h["encoding"] == encoding
    assert h["fps"] == 24.0
    assert h["first_frame"] == 10
    item = 4 if encoding == "float32" else 2
    assert len(payload) == 5 * 17 * 6 * item
    if encoding == "int16":
        np.testing.assert_allclose(h["bbox_min"], p.reshape(-1, 3).min(axis=0), rtol=0, atol=0)
        np.testing.assert_allclose(h["bbox_max"], p.reshape(-1, 3).max(axis=0), rtol=0, atol=0)
    else:
        assert "bbox_min" not in h and "bbox_max" not in h
    assert decode(data).header == h


def test_fps_none_is_null():
    p, nrm = _frames(t=1, n=2)
    _, _, head, _ = _split(encode_frames(p, nrm))
    assert b'"fps":null' in head
    assert json.loads(head)["fps"] is None


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("first_frame", [0, 5, 123456])
def test_payload_is_aligned_and_header_padded_with_spaces(encoding, n, first_frame):
    p, nrm = _frames(t=2, n=n)
    data = encode_frames(p, nrm, encoding=encoding, first_frame=first_frame)
    _, hlen, head, _ = _split(data)
    assert (12 + hlen) % 4 == 0
    text = head.decode("utf-8")
    assert text.rstrip(" ") == json.dumps(json.loads(text), separators=(",", ":"))
    assert len(text) - len(text.rstrip(" ")) < 4
    # a typed array view straight on the payload works
    dtype = "<f4" if encoding == "float32" else "<i2"
    arr = np.frombuffer(data, dtype=dtype, offset=12 + hlen)
    assert arr.size == 2 * n * 6


def test_int16_error_bounds():
    p, nrm = _frames(t=6, n=500, seed=3, scale=0.4, offset=np.array([0.1, 1.0, -0.3]))
    out = decode(encode_frames(p, nrm, encoding="int16"))
    extent = p.reshape(-1, 3).max(axis=0).astype(np.float64) - p.reshape(-1, 3).min(axis=0)
    err = np.abs(out.points.astype(np.float64) - p).reshape(-1, 3).max(axis=0)
    assert (err <= extent / 65534).all(), (err, extent / 65534)
    assert (err > 0).any()  # it is quantised, not stored exactly
    nerr = np.abs(out.normals.astype(np.float64) - nrm).max()
    assert nerr <= 1 / 32767 + 1e-7


def test_int16_uses_the_whole_range_and_the_formula():
    p = np.array([[[0.0, 2.0, -1.0], [1.0, 4.0, 1.0], [0.5, 3.0, 0.0]]])
    nrm = np.array([[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.6, 0.8, 0.0]]])
    data = encode_frames(p, nrm, encoding="int16")
    _, hlen, _, payload = _split(data)
    q = np.frombuffer(payload, dtype="<i2").reshape(2, 3, 3)
    np.testing.assert_array_equal(q[0], [[-32767, -32767, -32767], [32767, 32767, 32767], [0, 0, 0]])
    np.testing.assert_array_equal(q[1], [[32767, 0, 0], [0, -32767, 0], [round(0.6 * 32767), round(0.8 * 32767), 0]])


def test_int16_flat_axis_stores_zero_and_decodes_to_min():
    p, nrm = _frames(t=2, n=20)
    p[..., 2] = 1.25
    data = encode_frames(p, nrm, encoding="int16")
    _, hlen, _, payload = _split(data)
    q = np.frombuffer(payload, dtype="<i2").reshape(2, 2, 20, 3)
    assert (q[:, 0, :, 2] == 0).all()
    out = decode(data)
    assert (out.points[..., 2] == np.float32(1.25)).all()


def test_int16_single_point_all_axes_flat():
    out = decode(encode_frames(np.array([[3.0, -2.0, 0.5]]), np.array([[0.0, 0.0, 1.0]]), encoding="int16"))
    np.testing.assert_array_equal(out.points, [[[3.0, -2.0, 0.5]]])
    np.testing.assert_array_equal(out.normals, [[[0.0, 0.0, 1.0]]])


def test_int16_normals_clipped():
    p = np.zeros((1, 2, 3))
    nrm = np.array([[[2.0, -3.0, 0.0], [1.0, -1.0, 0.0]]])
    out = decode(encode_frames(p, nrm, encoding="int16"))
    np.testing.assert_array_equal(out.normals[0, 0], [1.0, -1.0, 0.0])


def test_int16_far_from_origin_keeps_the_bound():
    p, nrm = _frames(t=2, n=200, scale=1e-3, offset=100.0)
    p = p.astype(np.float64)
    out = decode(encode_frames(p, nrm, encoding="int16"))
    extent = p.reshape(-1, 3).max(axis=0) - p.reshape(-1, 3).min(axis=0)
    err = np.abs(out.points.astype(np.float64) - p).reshape(-1, 3).max(axis=0)
    # float32 spacing at 100 is 7.6e-6, above extent/65534 here: the bound is the float32 rounding then
    assert (err <= np.maximum(extent / 65534, np.spacing(np.float32(100.0)))).all()


def test_int16_is_half_the_float32_payload():
    p, nrm = _frames(t=3, n=64)
    a, b = encode_frames(p, nrm), encode_frames(p, nrm, encoding="int16")
    assert len(_split(a)[3]) == 2 * len(_split(b)[3])


def test_description_documents_the_layout():
    for needle in (
        "FITEPTS1",
        "uint32",
        "multiple of 4",
        "little-endian",
        "65534",
        "32767",
        "bbox_min",
        "bbox_max",
        "first_frame",
        "fps",
        "float32",
        "int16",
        MEDIA_TYPE,
    ):
        assert needle in DESCRIPTION, needle


# ---- bad inputs to encode_frames ---------------------------------------------------------------


@pytest.mark.parametrize(
    "shape_p, shape_n",
    [((2, 5, 2), (2, 5, 2)), ((5,), (5,)), ((1, 2, 5, 3), (1, 2, 5, 3)), ((2, 5, 3), (2, 4, 3)), ((0, 3), (0, 3))],
)
def test_encode_refuses_bad_shapes(shape_p, shape_n):
    with pytest.raises(ShapeError) as e:
        encode_frames(np.zeros(shape_p), np.zeros(shape_n))
    assert "shape" in str(e.value)
    assert str(shape_p) in str(e.value) or str(shape_n) in str(e.value)


def test_encode_refuses_ragged_lists():
    with pytest.raises(ShapeError):
        encode_frames([[0.0, 1.0, 2.0], [1.0, 2.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("which", ["points", "normals"])
def test_encode_refuses_non_finite(bad, which):
    p, nrm = _frames(t=2, n=4)
    (p if which == "points" else nrm)[1, 2, 0] = bad
    with pytest.raises(InvalidInputError) as e:
        encode_frames(p, nrm, encoding="int16")
    assert which in str(e.value) and "non-finite" in str(e.value)
    assert not isinstance(e.value, ShapeError)


def test_encode_refuses_unknown_encoding_and_bad_options():
    p, nrm = _frames(t=1, n=2)
    with pytest.raises(InvalidInputError, match="float16"):
        encode_frames(p, nrm, encoding="float16")
    for fps in (0, -1.0, float("nan"), float("inf"), "30", True):
        with pytest.raises(InvalidInputError, match="fps"):
            encode_frames(p, nrm, fps=fps)
    for ff in (-1, 1.5, "0", None):
        with pytest.raises(InvalidInputError, match="first_frame"):
            encode_frames(p, nrm, first_frame=ff)
    with pytest.raises(InvalidInputError, match="dtype"):
        encode_frames(np.array([["a", "b", "c"]]), np.zeros((1, 3)))


def test_encode_accepts_integer_fps_and_numpy_first_frame():
    p, nrm = _frames(t=1, n=2)
    h = decode(encode_frames(p, nrm, fps=25, first_frame=np.int64(3))).header
    assert h["fps"] == 25.0 and h["first_frame"] == 3


# ---- bad data to decode ------------------------------------------------------------------------


def _rebuild(header: dict, payload: bytes, pad_to: int = 4) -> bytes:
    head = json.dumps(header).encode()
    head += b" " * (-(12 + len(head)) % pad_to)
    return struct.pack("<8sI", MAGIC, len(head)) + head + payload


def test_decode_refuses_bad_magic():
    data = bytearray(encode_frames(*_frames(t=1, n=2)))
    data[:8] = b"FITEPTS2"
    with pytest.raises(InvalidInputError, match="magic"):
        decode(bytes(data))


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_decode_refuses_truncated_data(encoding):
    data = encode_frames(*_frames(t=2, n=5), encoding=encoding)
    hlen = struct.unpack_from("<I", data, 8)[0]
    for cut in (0, 4, 11, 12, 12 + hlen // 2, 12 + hlen + 1, len(data) - 1):
        with pytest.raises(InvalidInputError):
            decode(data[:cut])
    with pytest.raises(InvalidInputError, match="truncated"):
        decode(data[:-2])


def test_decode_refuses_trailing_bytes():
    data = encode_frames(*_frames(t=2, n=5))
    with pytest.raises(InvalidInputError, match="trailing"):
        decode(data + b"\0\0\0\0")


def test_decode_refuses_inconsistent_sizes():
    data = encode_frames(*_frames(t=2, n=5))
    _, _, head, payload = _split(data)
    h = json.loads(head)
    for key, value in (("frames", 3), ("points", 4), ("encoding", "int16")):
        with pytest.raises(InvalidInputError, match="payload"):
            decode(_rebuild({**h, key: value}, payload))


@pytest.mark.parametrize(
    "change",
    [
        {"version": 2},
        {"encoding": "float16"},
        {"frames": 0},
        {"frames": "2"},
        {"points": -1},
        {"points": 2.0},
        {"first_frame": -3},
        {"fps": -1},
        {"fps": "x"},
    ],
)
def test_decode_refuses_bad_header_members(change):
    data = encode_frames(*_frames(t=2, n=5))
    _, _, head, payload = _split(data)
    with pytest.raises(InvalidInputError):
        decode(_rebuild({**json.loads(head), **change}, payload))


@pytest.mark.parametrize(
    "change",
    [{"bbox_min": None}, {"bbox_max": [0.0, 1.0]}, {"bbox_min": [0, "a", 1]}, {"bbox_min": [10.0, 10.0, 10.0]}],
)
def test_decode_refuses_bad_bbox(change):
    data = encode_frames(*_frames(t=2, n=5), encoding="int16")
    _, _, head, payload = _split(data)
    h = {**json.loads(head), **change}
    h = {k: v for k, v in h.items() if v is not None}
    with pytest.raises(InvalidInputError, match="bbox"):
        decode(_rebuild(h, payload))


def test_decode_refuses_bad_header_text_and_misalignment():
    data = encode_frames(*_frames(t=1, n=2))
    _, _, head, payload = _split(data)
    bad_json = b"{not json" + b" " * (-(12 + 9) % 4)
    with pytest.raises(InvalidInputError, match="JSON"):
        decode(struct.pack("<8sI", MAGIC, len(bad_json)) + bad_json + payload)
    not_utf8 = b'{"a":"\xff"}'
    not_utf8 += b" " * (-(12 + len(not_utf8)) % 4)
    with pytest.raises(InvalidInputError, match="UTF-8"):
        decode(struct.pack("<8sI", MAGIC, len(not_utf8)) + not_utf8 + payload)
    arr = b"[1,2,3]" + b" " * (-(12 + 7) % 4)
    with pytest.raises(InvalidInputError, match="object"):
        decode(struct.pack("<8sI", MAGIC, len(arr)) + arr + payload)
    h = json.loads(head)
    text = json.dumps(h).encode()
    text += b" " * ((-(12 + len(text)) % 4) + 1)  # one space too many: payload misaligned
    with pytest.raises(InvalidInputError, match="multiple of 4"):
        decode(struct.pack("<8sI", MAGIC, len(text)) + text + payload)


def test_decode_accepts_bytearray_and_memoryview():
    p, nrm = _frames(t=2, n=3)
    data = encode_frames(p, nrm)
    for d in (bytearray(data), memoryview(data)):
        np.testing.assert_array_equal(decode(d).points, p)


def test_decoded_is_frozen():
    out = decode(encode_frames(*_frames(t=1, n=2)))
    with pytest.raises(AttributeError):
        out.points = None  # type: ignore[misc]


def test_error_source_names_the_format():
    with pytest.raises(InvalidInputError) as e:
        decode(b"nope")
    assert e.value.source == "FITE points data"


def test_import_does_not_pull_torch():
    code = "import sys, api.core.pointbin, api.http.ranges, api.http.uploads; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])
