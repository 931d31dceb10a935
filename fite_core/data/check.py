"""Check one input file of any accepted kind and report what is wrong (``fite data check``).

Kinds and how ``kind="auto"`` recognises them:
- ``poses``: a folder, a ``.zip``, an ``.npz`` with ``poses``, a ``.json`` with ``poses``/``frames``
  or a top-level list;
- ``scan``: an ``.npz`` with every scan key (pose, transl, scan_v, scan_f, scan_pc, scan_n);
- ``fit``: an ``.npz`` with ``pose`` (and none of the scan keys scan_v, scan_f, scan_pc, scan_n: an
  npz with some but not all of them is refused as an incomplete scan), or a ``.json`` object with ``pose``;
- ``mesh``: a ``.ply`` or ``.obj``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fite_core.data.fit import incomplete_scan_error, load_fit
from fite_core.data.json_text import read_json
from fite_core.data.mesh_io import MESH_SUFFIXES, load_mesh
from fite_core.data.npz import read_npz
from fite_core.data.pose_sequence import UpAxis
from fite_core.data.poses import SEQUENCE_ACCEPTED, load_pose_sequence
from fite_core.data.repair import signed_volume, triangle_areas
from fite_core.data.scan import SCAN_KEYS, load_scan
from fite_core.data.validate import MeshCheckConfig
from fite_core.errors import InvalidInputError

FileKind = Literal["auto", "scan", "fit", "mesh", "poses"]
FILE_KINDS: tuple[str, ...] = ("auto", "scan", "fit", "mesh", "poses")
ACCEPTED_FILES = (
    "a scan .npz (pose, transl, scan_v, scan_f, scan_pc, scan_n), a fit (.json or .npz with pose and transl), "
    f"a mesh ({', '.join(MESH_SUFFIXES)}), or a pose sequence: {SEQUENCE_ACCEPTED}"
)
_ROUND = 4


@dataclass(frozen=True)
class CheckReport:
    """Result of :func:`check_file`.

    Attributes:
        path: the file checked.
        kind: what it was read as (``"unknown"`` when not even that could be told).
        valid: whether it is accepted.
        problem: what is wrong (``None`` when valid).
        accepted: what would be accepted (``None`` when valid).
        summary: figures of a valid file (counts, sizes, frame rate).
        repairs: what the reader repaired.
        notes: what the reader did otherwise (conversions, defaults).
    """

    path: str
    kind: str
    valid: bool
    problem: str | None = None
    accepted: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    repairs: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["repairs"], out["notes"] = list(self.repairs), list(self.notes)
        return out


def detect_kind(path: str | Path) -> str:
    """The kind of an input file (module docstring); raises for files of no accepted kind."""
    p = Path(path)
    suffix = p.suffix.lower()
    if p.is_dir() or suffix == ".zip":
        return "poses"
    if suffix in MESH_SUFFIXES:
        return "mesh"
    if not p.exists():
        raise InvalidInputError("file not found", ACCEPTED_FILES, str(p))
    if suffix == ".npz":
        keys = read_npz(p, ACCEPTED_FILES, str(p), keys=()).keys
        if all(k in keys for k in SCAN_KEYS):
            return "scan"
        incomplete = incomplete_scan_error(keys, str(p))
        if incomplete is not None:
            raise incomplete
        if "poses" in keys:
            return "poses"
        if "pose" in keys:
            return "fit"
        if "v_template" in keys:
            raise InvalidInputError("a body model file (inspect it with `fite body info`)", ACCEPTED_FILES, str(p))
        raise InvalidInputError(f"an npz with keys {list(keys)[:12]}", ACCEPTED_FILES, str(p))
    if suffix == ".json":
        obj = read_json(p, ACCEPTED_FILES, str(p))
        if isinstance(obj, list) or (isinstance(obj, dict) and ("poses" in obj or "frames" in obj)):
            return "poses"
        if isinstance(obj, dict) and "pose" in obj:
            return "fit"
        raise InvalidInputError("JSON with neither 'pose' (a fit) nor 'poses' (a sequence)", ACCEPTED_FILES, str(p))
    raise InvalidInputError(f"unknown file type {suffix or '(no suffix)'!r}", ACCEPTED_FILES, str(p))


def _mesh_summary(vertices: np.ndarray, faces: np.ndarray, watertight: bool) -> dict[str, Any]:
    extent = np.ptp(vertices, axis=0)
    summary = {
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "height_m": round(float(extent.max()), _ROUND),
        "extent_m": [round(float(x), _ROUND) for x in extent],
        "area_m2": round(float(triangle_areas(vertices, faces).sum()), _ROUND),
        "watertight": bool(watertight),
    }
    if watertight:
        summary["volume_m3"] = round(signed_volume(vertices, faces), _ROUND + 2)
    return summary


def check_file(
    path: str | Path, kind: FileKind = "auto", up_axis: UpAxis = "auto", config: MeshCheckConfig | None = None
) -> CheckReport:
    """Read ``path`` as ``kind`` with the library's readers and report; never raises for bad input."""
    source = str(path)
    if kind not in FILE_KINDS:
        return CheckReport(source, "unknown", False, f"kind {kind!r}", f"one of {FILE_KINDS}")
    found = kind
    try:
        if found == "auto":
            found = detect_kind(path)
        if found == "scan":
            scan = load_scan(path, config)
            summary = _mesh_summary(scan.vertices, scan.faces, True)
            summary.update(points=int(len(scan.points)), transl=[round(float(x), _ROUND) for x in scan.transl])
            return CheckReport(source, found, True, summary=summary, repairs=scan.repairs)
        if found == "fit":
            fit = load_fit(path)
            angles = np.linalg.norm(fit.pose.reshape(-1, 3), axis=1)
            summary = {
                "pose_values": int(fit.pose.size),
                "largest_joint_angle_rad": round(float(angles.max()), _ROUND),
                "transl": [round(float(x), _ROUND) for x in fit.transl],
            }
            return CheckReport(source, found, True, summary=summary)
        if found == "mesh":
            mesh = load_mesh(path, config)
            return CheckReport(
                source,
                found,
                True,
                summary=_mesh_summary(mesh.vertices, mesh.faces, mesh.watertight),
                repairs=mesh.repairs,
            )
        seq = load_pose_sequence(path, up_axis=up_axis)
        summary = {"frames": seq.num_frames, "fps": seq.fps, "duration_s": round(seq.duration_s, 3)}
        return CheckReport(source, "poses", True, summary=summary, notes=seq.notes)
    except InvalidInputError as err:
        problem = f"{err.source}: {err.problem}" if err.source and err.source != source else err.problem
        return CheckReport(source, found if found != "auto" else "unknown", False, problem, err.accepted)
