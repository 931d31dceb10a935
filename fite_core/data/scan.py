"""FITE scan files (npz, compatible with the reference code).

Keys: ``pose`` (72), ``transl`` (3), ``scan_v`` (V x 3), ``scan_f`` (F x 3, a closed mesh),
``scan_pc`` (N x 3 surface samples), ``scan_n`` (N x 3 unit normals). Dimension legend:
V vertices, F faces, N sampled points.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import save_npz_atomic
from fite_core.errors import InvalidInputError, ShapeError

SCAN_KEYS = ("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n")
_ACCEPTED = "an npz with keys pose (72), transl (3), scan_v (V x 3), scan_f (F x 3), scan_pc (N x 3), scan_n (N x 3)"


@dataclass(frozen=True, eq=False)
class Scan:
    """One posed scan with its body fit.

    Attributes:
        pose: SMPL axis-angle pose (joint 0 = global orientation).
        transl: body translation, metres.
        vertices: closed scan mesh vertices (``scan_v``), metres, in the posed space.
        faces: scan mesh triangles (``scan_f``).
        points: uniform surface samples (``scan_pc``).
        normals: unit normals at ``points`` (``scan_n``).
    """

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        return {
            "pose": self.pose.astype(np.float32),
            "transl": self.transl.astype(np.float32),
            "scan_v": self.vertices.astype(np.float32),
            "scan_f": self.faces.astype(np.int32),
            "scan_pc": self.points.astype(np.float32),
            "scan_n": self.normals.astype(np.float32),
        }


def save_scan(path: str | Path, scan: Scan) -> Path:
    """Write a scan npz atomically."""
    return save_npz_atomic(path, **scan.to_npz_dict())


def load_scan(path: str | Path) -> Scan:
    """Read a scan npz (no pickles) and check shapes; raises :class:`InvalidInputError`."""
    path = Path(path)
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise InvalidInputError(f"cannot read as npz ({err})", _ACCEPTED, source=src) from None
    missing = [k for k in SCAN_KEYS if k not in arrays]
    if missing:
        raise InvalidInputError(f"missing keys {missing}", _ACCEPTED, source=src)
    pose = arrays["pose"].reshape(-1)
    if pose.shape != (72,):
        raise ShapeError(f"pose has {pose.size} values", "72 axis-angle values (24 joints x 3)", source=src)
    transl = arrays["transl"].reshape(-1)
    if transl.shape != (3,):
        raise ShapeError(f"transl has {transl.size} values", "3 values (metres)", source=src)
    for key in ("scan_v", "scan_f", "scan_pc", "scan_n"):
        a = arrays[key]
        if a.ndim != 2 or a.shape[1] != 3:
            raise ShapeError(f"{key} has shape {a.shape}", f"{key} of shape K x 3", source=src)
    if arrays["scan_pc"].shape != arrays["scan_n"].shape:
        raise ShapeError(
            f"scan_pc {arrays['scan_pc'].shape} and scan_n {arrays['scan_n'].shape} differ",
            "one normal per point",
            source=src,
        )
    return Scan(
        pose=pose.astype(np.float64),
        transl=transl.astype(np.float64),
        vertices=arrays["scan_v"].astype(np.float64),
        faces=arrays["scan_f"].astype(np.int64),
        points=arrays["scan_pc"].astype(np.float64),
        normals=arrays["scan_n"].astype(np.float64),
    )
