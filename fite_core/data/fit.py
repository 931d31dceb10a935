"""Body fits: the SMPL pose and translation of one scan.

Accepted files:
- JSON: ``{"pose": [72 numbers], "transl": [3 numbers]}`` (``"trans"`` is accepted for ``"transl"``;
  other keys are ignored);
- npz: keys ``pose`` (72 values, any shape holding 72) and ``transl`` (3) (``trans`` accepted too),
  e.g. a FITE scan npz; an npz with some but not all of the scan keys (:data:`SCAN_ARRAY_KEYS`) is
  refused as an incomplete scan.
The pose is axis-angle in radians (24 joints x 3, joint 0 = global orientation), the translation
in metres. Written back as JSON by :func:`save_fit`.

Either kind of file may also hold the body's shape, ``betas`` (1 to :data:`MAX_BETAS` SMPL shape
coefficients, a flat list / 1-D array), read by :func:`read_fit_betas`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float

from fite_core.atomic import atomic_open
from fite_core.data.json_text import nesting_guard, read_json
from fite_core.data.npz import read_npz
from fite_core.data.validate import POSE_ACCEPTED, check_finite, check_numeric, check_pose, check_transl
from fite_core.errors import InvalidInputError, ShapeError

FIT_SUFFIXES = (".json", ".npz")
FIT_ACCEPTED = (
    'a fit as JSON {"pose": [72 numbers], "transl": [3 numbers]} or as npz with keys pose (72) and transl (3); '
    f"pose = {POSE_ACCEPTED}, transl in metres"
)
TRANSL_KEYS = ("transl", "trans")
BETAS_KEY = "betas"
MAX_BETAS = 300  # SMPL-X's full shape space; SMPL has 10 (300 in its full release)
BETAS_ACCEPTED = f"optional betas: a flat list (1-D array) of 1 to {MAX_BETAS} finite shape coefficients"
# The mesh and samples of a FITE scan npz (fite_core.data.scan): an npz with some but not all of them
# is an incomplete scan, never read as a fit.
SCAN_ARRAY_KEYS = ("scan_v", "scan_f", "scan_pc", "scan_n")
SCAN_ARRAYS_ACCEPTED = (
    "a complete scan npz (pose, transl, scan_v, scan_f, scan_pc, scan_n), or a fit npz (pose, transl) "
    "with none of the scan keys"
)


@dataclass(frozen=True, eq=False)
class Fit:
    """An SMPL body fit: pose (72 axis-angle values, radians) and translation (metres); ``betas``: the
    body's shape when the fit's file holds one (:func:`load_fit` reads it in the same pass), else None."""

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]
    betas: Float[np.ndarray, " S"] | None = None

    def to_json_dict(self) -> dict[str, list[float]]:
        return {"pose": [float(x) for x in self.pose], "transl": [float(x) for x in self.transl]}


def fit_from_arrays(pose: object, transl: object, source: str | None = None) -> Fit:
    """A validated :class:`Fit` from array-likes."""
    return Fit(pose=check_pose(pose, source), transl=check_transl(transl, source))


def _from_mapping(obj: dict[str, Any], source: str) -> Fit:
    if "pose" not in obj:
        raise InvalidInputError(f"no 'pose' key (keys: {sorted(obj)[:10]})", FIT_ACCEPTED, source)
    key = next((k for k in TRANSL_KEYS if k in obj), None)
    if key is None:
        raise InvalidInputError(f"no 'transl' key (keys: {sorted(obj)[:10]})", FIT_ACCEPTED, source)
    fit = fit_from_arrays(obj["pose"], obj[key], source)
    betas = obj.get(BETAS_KEY)
    return fit if betas is None else replace(fit, betas=check_betas(betas, source))


def missing_scan_keys(keys: tuple[str, ...] | list[str]) -> list[str]:
    """The scan keys (:data:`SCAN_ARRAY_KEYS`) an npz lacks when it has some of them (an incomplete
    scan); empty when it has all or none."""
    missing = [k for k in SCAN_ARRAY_KEYS if k not in keys]
    return missing if len(missing) < len(SCAN_ARRAY_KEYS) else []


def incomplete_scan_error(keys: tuple[str, ...] | list[str], source: str | None) -> InvalidInputError | None:
    """The error for an npz that holds some but not all scan keys, else ``None``."""
    missing = missing_scan_keys(keys)
    if not missing:
        return None
    present = [k for k in SCAN_ARRAY_KEYS if k in keys]
    return InvalidInputError(
        f"looks like an incomplete scan: it has {present} but lacks {missing}", SCAN_ARRAYS_ACCEPTED, source
    )


def load_fit(path: str | Path) -> Fit:
    """Read a fit from JSON or npz (see the module docstring), its optional betas too (checked by
    :func:`check_betas`), in one read of the file; raises one :class:`InvalidInputError`."""
    path = Path(path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        contents = read_npz(path, FIT_ACCEPTED, source, keys=("pose", *TRANSL_KEYS, BETAS_KEY))
        incomplete = incomplete_scan_error(contents.keys, source)
        if incomplete is not None:
            raise incomplete
        return _from_mapping(contents.arrays, source)
    if suffix != ".json":
        raise InvalidInputError(f"unknown fit file type {suffix or '(no suffix)'!r}", FIT_ACCEPTED, source)
    with nesting_guard(FIT_ACCEPTED, source):
        return _from_mapping(_read_json_object(path, source), source)


def check_betas(betas: object, source: str | None = None, name: str = BETAS_KEY) -> Float[np.ndarray, " S"]:
    """Shape coefficients: a 1-D array of 1 to :data:`MAX_BETAS` finite numbers (float64)."""
    arr = check_numeric(name, betas, source, BETAS_ACCEPTED)
    if arr.ndim != 1:
        raise ShapeError(f"{name} has shape {arr.shape}", BETAS_ACCEPTED, source=source)
    if not 1 <= arr.size <= MAX_BETAS:
        raise ShapeError(f"{name} has {arr.size} values", BETAS_ACCEPTED, source=source)
    check_finite(name, arr, source)
    return arr


def read_fit_betas(path: str | Path) -> Float[np.ndarray, " S"] | None:
    """The optional ``betas`` of a fit file: JSON key ``"betas"`` (``null`` counts as absent) or npz
    key ``betas`` (a FITE scan npz too); ``None`` when the file has none.

    Only the betas are read and checked (:func:`check_betas`), not the pose; npz files are read
    without unpickling (:func:`fite_core.data.npz.read_npz`).

    Raises:
        InvalidInputError: unreadable file, unknown type, or betas that are not 1 to
            :data:`MAX_BETAS` finite numbers in a flat list.
    """
    path = Path(path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        value: object = read_npz(path, FIT_ACCEPTED, source, keys=(BETAS_KEY,)).arrays.get(BETAS_KEY)
    elif suffix == ".json":
        value = _read_json_object(path, source).get(BETAS_KEY)
    else:
        raise InvalidInputError(f"unknown fit file type {suffix or '(no suffix)'!r}", FIT_ACCEPTED, source)
    with nesting_guard(FIT_ACCEPTED, source):
        return None if value is None else check_betas(value, source)


def _read_json_object(path: Path, source: str) -> dict[str, Any]:
    """The top-level JSON object of a fit file (a too deeply nested file is refused, see
    :mod:`fite_core.data.json_text`)."""
    obj = read_json(path, FIT_ACCEPTED, source)
    if not isinstance(obj, dict):
        raise InvalidInputError(f"the JSON top level is a {type(obj).__name__}, not an object", FIT_ACCEPTED, source)
    return obj


def save_fit(path: str | Path, fit: Fit) -> Path:
    """Write a fit as JSON atomically."""
    with atomic_open(path, "w") as fh:
        json.dump(fit.to_json_dict(), fh)
    return Path(path)
