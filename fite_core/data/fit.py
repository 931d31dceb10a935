"""Body fits: the SMPL pose and translation of one scan.

Accepted files:
- JSON: ``{"pose": [72 numbers], "transl": [3 numbers]}`` (``"trans"`` is accepted for ``"transl"``;
  other keys are ignored);
- npz: keys ``pose`` (72 values, any shape holding 72) and ``transl`` (3) (``trans`` accepted too),
  e.g. a FITE scan npz.
The pose is axis-angle in radians (24 joints x 3, joint 0 = global orientation), the translation
in metres. Written back as JSON by :func:`save_fit`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float

from fite_core.atomic import atomic_open
from fite_core.data.npz import read_npz
from fite_core.data.validate import POSE_ACCEPTED, check_pose, check_transl
from fite_core.errors import InvalidInputError

FIT_SUFFIXES = (".json", ".npz")
FIT_ACCEPTED = (
    'a fit as JSON {"pose": [72 numbers], "transl": [3 numbers]} or as npz with keys pose (72) and transl (3); '
    f"pose = {POSE_ACCEPTED}, transl in metres"
)
TRANSL_KEYS = ("transl", "trans")


@dataclass(frozen=True, eq=False)
class Fit:
    """An SMPL body fit: pose (72 axis-angle values, radians) and translation (metres)."""

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]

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
    return fit_from_arrays(obj["pose"], obj[key], source)


def load_fit(path: str | Path) -> Fit:
    """Read a fit from JSON or npz (see the module docstring); raises one :class:`InvalidInputError`."""
    path = Path(path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        contents = read_npz(path, FIT_ACCEPTED, source, keys=("pose", *TRANSL_KEYS))
        return _from_mapping(contents.arrays, source)
    if suffix != ".json":
        raise InvalidInputError(f"unknown fit file type {suffix or '(no suffix)'!r}", FIT_ACCEPTED, source)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError("file not found", FIT_ACCEPTED, source) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InvalidInputError(f"cannot read the file as UTF-8 text ({err})", FIT_ACCEPTED, source) from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise InvalidInputError(f"cannot be parsed as JSON ({err})", FIT_ACCEPTED, source) from None
    if not isinstance(obj, dict):
        raise InvalidInputError(f"the JSON top level is a {type(obj).__name__}, not an object", FIT_ACCEPTED, source)
    return _from_mapping(obj, source)


def save_fit(path: str | Path, fit: Fit) -> Path:
    """Write a fit as JSON atomically."""
    with atomic_open(path, "w") as fh:
        json.dump(fit.to_json_dict(), fh)
    return Path(path)
