"""The compact binary format of animated point clouds for web viewers (``application/vnd.fite.points``).

One file holds T frames of N points with normals. It is made to be read in a browser with no parser
beyond ``JSON.parse`` and typed arrays: after a small JSON header, the payload is one flat array,
frame after frame, positions then normals, so ``new Float32Array(buf, offset, T * N * 6)`` (or
``Int16Array``) views it without copying. :data:`DESCRIPTION` is the format's specification (it is
published in the OpenAPI description).

Dimension letters: T frames, N points per frame.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from jaxtyping import Float

from fite_core.errors import InvalidInputError, ShapeError

MEDIA_TYPE = "application/vnd.fite.points"
MAGIC = b"FITEPTS1"
VERSION = 1
ENCODINGS = ("float32", "int16")

#: int16 positions span [-Q, Q] (2Q = 65534 steps); normals are round(n * Q) in [-Q, Q].
Q = 32767
_STEPS = 2 * Q
_PREFIX = struct.Struct("<8sI")  # magic, header length
_ALIGN = 4
_ITEM_BYTES = {"float32": 4, "int16": 2}
_DTYPES = {"float32": np.dtype("<f4"), "int16": np.dtype("<i2")}

DESCRIPTION = f"""\
**FITE points** (`{MEDIA_TYPE}`): animated point clouds with normals, for web viewers.
All numbers are little-endian.

| offset | size | content |
|---|---|---|
| 0 | 8 | magic, the ASCII bytes `FITEPTS1` |
| 8 | 4 | `H`: the header's length in bytes (uint32) |
| 12 | `H` | the header: a UTF-8 JSON object, padded at its end with spaces so that `12 + H` is a multiple of 4 |
| `12 + H` | the rest | the payload |

Header members:

- `"version"`: `1`.
- `"frames"`: `T`, the number of frames (at least 1).
- `"points"`: `N`, the number of points of every frame (at least 1).
- `"encoding"`: `"float32"` or `"int16"`.
- `"fps"`: frames per second (a number), or `null` when unknown.
- `"first_frame"`: the index, in the whole animation, of this file's first frame (a file may hold a slice).
- `"bbox_min"`, `"bbox_max"` (`int16` only): 3 numbers each, the per-axis minimum and maximum over all
  positions of the file.

Payload: for each frame in order, the positions (`N x 3`: x, y, z of point 0, then of point 1, ...) followed
by the normals (`N x 3`). There are no gaps: the payload is exactly `T * N * 6` values
(`T * N * 24` bytes in `float32`, `T * N * 12` bytes in `int16`), so frame `t`'s positions start at
payload byte `t * N * 6 * s` and its normals at `(t * N * 6 + N * 3) * s`, with `s` = 4 or 2 bytes. The
payload starts at a multiple of 4 bytes, so it can be viewed as a `Float32Array` / `Int16Array`
without copying.

- `float32`: IEEE 754 single-precision values as they are.
- `int16`: a position value `p` on axis `a` is stored as
  `q = round((p - bbox_min[a]) / (bbox_max[a] - bbox_min[a]) * 65534) - 32767` (in `[-32767, 32767]`) and
  read as `p = bbox_min[a] + (q + 32767) / 65534 * (bbox_max[a] - bbox_min[a])`, so the error is at most
  half of `(bbox_max[a] - bbox_min[a]) / 65534`; an axis with `bbox_max[a] == bbox_min[a]` stores `0` and
  reads as `bbox_min[a]`. A normal component `n` is stored as `round(n * 32767)` clipped to
  `[-32767, 32767]` and read as `q / 32767`.
"""


@dataclass(frozen=True, eq=False)
class DecodedFrames:
    """A decoded file.

    Attributes:
        header: the JSON header as read.
        points: positions, float32 of shape (T, N, 3).
        normals: normals, float32 of shape (T, N, 3).
    """

    header: dict[str, Any]
    points: Float[np.ndarray, "T N 3"]
    normals: Float[np.ndarray, "T N 3"]

    @property
    def frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[1])


def _as_frames(name: str, arr: Any) -> np.ndarray:
    try:
        a = np.asarray(arr)
    except ValueError as e:  # ragged nested lists
        raise ShapeError(f"{name} is not a rectangular array ({e})", accepted="shape (T, N, 3) or (N, 3)") from None
    if a.dtype.kind not in "fiu":
        raise InvalidInputError(f"{name} has dtype {a.dtype}", accepted="an array of floats")
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[2] != 3:
        raise ShapeError(f"{name} has shape {tuple(np.shape(arr))}", accepted="shape (T, N, 3) or (N, 3)")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ShapeError(
            f"{name} has shape {tuple(np.shape(arr))}", accepted="at least one frame and one point: (T>=1, N>=1, 3)"
        )
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise InvalidInputError(f"{name} has {bad} non-finite values (NaN or infinity)", accepted="finite numbers")
    return a


def _check_fps(fps: float | None) -> float | None:
    if fps is None:
        return None
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.integer | np.floating):
        raise InvalidInputError(f"fps is {fps!r}", accepted="a positive finite number, or None")
    f = float(fps)
    if not math.isfinite(f) or f <= 0:
        raise InvalidInputError(f"fps is {fps!r}", accepted="a positive finite number, or None")
    return f


def _check_first_frame(first_frame: int) -> int:
    if isinstance(first_frame, bool) or not isinstance(first_frame, int | np.integer) or first_frame < 0:
        raise InvalidInputError(f"first_frame is {first_frame!r}", accepted="an integer >= 0")
    return int(first_frame)


def _quantise_positions(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    extent = hi - lo
    safe = np.where(extent > 0, extent, 1.0)
    q = np.rint((p - lo) / safe * _STEPS) - Q
    q = np.where(extent > 0, q, 0.0)
    return np.clip(q, -Q, Q).astype("<i2")


def _quantise_normals(n: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(n * Q), -Q, Q).astype("<i2")


def encode_frames(
    points: Float[np.ndarray, "T N 3"] | Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "T N 3"] | Float[np.ndarray, "N 3"],
    encoding: str = "float32",
    fps: float | None = None,
    first_frame: int = 0,
) -> bytes:
    """Encode frames of points with normals (see :data:`DESCRIPTION`).

    Args:
        points: positions, (T, N, 3), or (N, 3) for one frame.
        normals: normals of the same shape as ``points``.
        encoding: ``"float32"`` (exact for float32 input) or ``"int16"`` (half the size, quantised).
        fps: frames per second, or ``None`` when unknown.
        first_frame: index of the first frame in the whole animation.

    Raises:
        ShapeError: a shape is not (T, N, 3) / (N, 3), or the two shapes differ.
        InvalidInputError: non-finite values, an unknown encoding, a bad ``fps`` or ``first_frame``.
    """
    if encoding not in ENCODINGS:
        raise InvalidInputError(f"encoding is {encoding!r}", accepted=" or ".join(repr(e) for e in ENCODINGS))
    p = _as_frames("points", points)
    n = _as_frames("normals", normals)
    if p.shape != n.shape:
        raise ShapeError(
            f"points have shape {tuple(np.shape(points))} but normals {tuple(np.shape(normals))}",
            accepted="normals of the same shape as points",
        )
    t, npts, _ = p.shape
    header: dict[str, Any] = {
        "version": VERSION,
        "frames": int(t),
        "points": int(npts),
        "encoding": encoding,
        "fps": _check_fps(fps),
        "first_frame": _check_first_frame(first_frame),
    }
    if encoding == "float32":
        pp, nn = p.astype("<f4"), n.astype("<f4")
    else:
        lo = p.reshape(-1, 3).min(axis=0)
        hi = p.reshape(-1, 3).max(axis=0)
        header["bbox_min"] = [float(x) for x in lo]
        header["bbox_max"] = [float(x) for x in hi]
        pp, nn = _quantise_positions(p, lo, hi), _quantise_normals(n)
    payload = np.stack([pp, nn], axis=1)  # (T, 2, N, 3): per frame, positions then normals
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    head += b" " * (-(_PREFIX.size + len(head)) % _ALIGN)
    return _PREFIX.pack(MAGIC, len(head)) + head + payload.tobytes()


def _bad(problem: str, accepted: str | None = None) -> InvalidInputError:
    return InvalidInputError(problem, accepted=accepted, source="FITE points data")


def _int_member(header: dict[str, Any], key: str, minimum: int) -> int:
    v = header.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise _bad(f"header member {key!r} is {v!r}", f"an integer >= {minimum}")
    return v


def _bbox_member(header: dict[str, Any], key: str) -> np.ndarray:
    v = header.get(key)
    ok = isinstance(v, list) and len(v) == 3
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if not ok:
        raise _bad(f"header member {key!r} is {v!r}", "3 finite numbers")
    return np.asarray(v, dtype=np.float64)


def _check_header(header: Any) -> tuple[str, int, int]:
    if not isinstance(header, dict):
        raise _bad(f"the header is a JSON {type(header).__name__}", "a JSON object")
    if header.get("version") != VERSION:
        raise _bad(f"version {header.get('version')!r}", f"version {VERSION}")
    encoding = header.get("encoding")
    if encoding not in ENCODINGS:
        raise _bad(f"encoding {encoding!r}", " or ".join(repr(e) for e in ENCODINGS))
    frames = _int_member(header, "frames", 1)
    npts = _int_member(header, "points", 1)
    _int_member(header, "first_frame", 0)
    fps = header.get("fps")
    if fps is not None and (
        isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0
    ):
        raise _bad(f"header member 'fps' is {fps!r}", "a positive number or null")
    return encoding, frames, npts


def decode(data: bytes) -> DecodedFrames:
    """Read a file written by :func:`encode_frames` (or any writer of :data:`DESCRIPTION`).

    Raises:
        InvalidInputError: a wrong magic, a truncated file, a bad header, a payload whose size does not
            match the header.
    """
    buf = memoryview(data).cast("B")
    if len(buf) < _PREFIX.size:
        raise _bad(f"{len(buf)} bytes, shorter than the {_PREFIX.size}-byte prefix", "magic + header length + header")
    magic, hlen = _PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise _bad(f"magic {bytes(magic)!r}", f"data starting with {MAGIC!r}")
    start = _PREFIX.size + hlen
    if start > len(buf):
        raise _bad(f"the header is {hlen} bytes but only {len(buf) - _PREFIX.size} follow the prefix (truncated)")
    if start % _ALIGN:
        raise _bad(f"the payload starts at byte {start}", f"a payload starting at a multiple of {_ALIGN} bytes")
    try:
        header = json.loads(bytes(buf[_PREFIX.size : start]).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise _bad(f"the header is not UTF-8 JSON ({e})", "a UTF-8 JSON object padded with spaces") from None
    encoding, frames, npts = _check_header(header)
    values = frames * npts * 6
    want = values * _ITEM_BYTES[encoding]
    have = len(buf) - start
    if have != want:
        what = "truncated" if have < want else "trailing bytes"
        raise _bad(
            f"the payload has {have} bytes but {frames} frames x {npts} points of {encoding} need {want} ({what})",
            "a payload of exactly frames x points x 6 values",
        )
    raw = np.frombuffer(buf, dtype=_DTYPES[encoding], count=values, offset=start).reshape(frames, 2, npts, 3)
    if encoding == "float32":
        pts = raw[:, 0].astype(np.float32)
        nrm = raw[:, 1].astype(np.float32)
    else:
        lo = _bbox_member(header, "bbox_min")
        hi = _bbox_member(header, "bbox_max")
        if (hi < lo).any():
            raise _bad(f"bbox_max {hi.tolist()} is below bbox_min {lo.tolist()}", "bbox_max >= bbox_min on each axis")
        pts = (lo + (raw[:, 0].astype(np.float64) + Q) / _STEPS * (hi - lo)).astype(np.float32)
        nrm = (raw[:, 1].astype(np.float64) / Q).astype(np.float32)
    return DecodedFrames(header=header, points=pts, normals=nrm)
