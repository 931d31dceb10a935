"""Pose-sequence readers and writers, one dispatcher, and the built-in motions.

Dimension legend: T frames.

Accepted (by :func:`load_pose_sequence`, which picks the reader):

- a **folder** or a **.zip** of per-frame ``.npz`` files, each with ``pose`` (72) and ``transl`` (3)
  (``trans`` accepted; FITE scan npz files qualify), frames ordered by a natural sort of the file
  names (``frame2`` before ``frame10``); in a zip, members in any sub-folder count, except hidden
  files and ``__MACOSX/``; a zip with a member name that escapes its folder (``../``, an absolute
  path) is refused;
- an **AMASS-style .npz**: ``poses`` (T x 72, T x 156 SMPL-H, or T x 66), ``trans`` (T x 3; ``transl``
  accepted), optional ``mocap_framerate`` (or ``mocap_frame_rate``/``fps``) and optional ``up_axis``;
- a **single-frame .npz** with ``pose`` and ``transl`` (a sequence of one frame);
- **JSON**: ``{"poses": [[72 numbers], ...], "transl": [[3 numbers], ...], "fps": 30}`` (``trans``
  accepted; ``fps`` and ``up_axis`` optional), or a list of frames ``[{"pose": [...], "transl": [...]},
  ...]``, or ``{"frames": [<frame>, ...], "fps": 30}``.

Up axis (see :func:`fite_core.data.pose_sequence.resolve_up_axis`): ``up_axis="auto"`` (the default)
takes "y" or "z" from the file's ``up_axis`` if it has one, takes **Z-up for an npz carrying AMASS
metadata** (``gender``, ``betas``, ``dmpls`` or ``surface_model_type``), and **Y-up otherwise** (the
plain ``poses``/``trans``/``mocap_framerate`` layout of the shipped dance, per-frame npz, JSON). Z-up
motion is converted to Y-up (root orientation composed with rot_x(-90 deg), translation rotated;
pass ``root_joint`` for the exact translation, see :mod:`fite_core.data.axes`). Frame rate: the
file's, else ``fps``, else 30.
"""

from __future__ import annotations

import json
import re
import reprlib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float

from fite_core.atomic import atomic_open, save_npz_atomic
from fite_core.data.axes import z_up_to_y_up
from fite_core.data.fit import TRANSL_KEYS, Fit, fit_from_arrays
from fite_core.data.json_text import nesting_guard, read_json
from fite_core.data.npz import check_ratio, read_npz
from fite_core.data.pose_sequence import (
    AMASS_METADATA_KEYS,
    DEFAULT_FPS,
    MAX_FRAMES,
    PoseSequence,
    UpAxis,
    check_fps,
    resolve_up_axis,
    to_smpl_poses,
    validate_motion,
)
from fite_core.data.zips import check_member_names
from fite_core.errors import InvalidInputError, ResourceLimitError

SEQUENCE_ACCEPTED = (
    "a folder or .zip of per-frame .npz files (pose 72, transl 3), an AMASS-style .npz (poses T x 72/156/66, "
    "trans T x 3, mocap_framerate), a single-frame .npz (pose, transl), or .json "
    '({"poses": [[72]...], "transl": [[3]...], "fps": 30} or a list of {"pose", "transl"} frames)'
)
FRAME_ACCEPTED = "a per-frame .npz with keys pose (72 values) and transl (3 values)"
AMASS_ACCEPTED = "an AMASS-style .npz with keys poses (T x 72, 156 or 66), trans (T x 3), optional mocap_framerate"
JSON_ACCEPTED = (
    '{"poses": [[72 numbers], ...], "transl": [[3 numbers], ...], "fps": 30} or a list of '
    '{"pose": [72 numbers], "transl": [3 numbers]} frames'
)
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps")
MAX_FRAME_MEMBER_BYTES = 256 * 2**20
BUILTIN_MOTIONS: dict[str, str] = {"dance": "dance_127f.npz"}
_MOTIONS_DIR = Path(__file__).parent / "assets" / "motions"


def natural_key(name: str) -> list[Any]:
    """Sort key that orders embedded numbers by value (``f2`` < ``f10``)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _finish(
    poses: object,
    transl: object,
    fps: float | None,
    file_fps: object,
    up_axis: UpAxis,
    declared: str | None,
    keys: tuple[str, ...],
    root_joint: Float[np.ndarray, " 3"] | None,
    source: str,
    notes: list[str],
) -> PoseSequence:
    """Frame rate and up-axis rules, then the validated sequence."""
    if file_fps is not None:
        rate = check_fps(file_fps, source)
    elif fps is not None:
        rate = check_fps(fps, source)
    else:
        rate = DEFAULT_FPS
        notes.append(f"no frame rate in the file: {DEFAULT_FPS:g} fps assumed")
    poses, transl = validate_motion(poses, transl, source)
    decision = resolve_up_axis(up_axis, declared, keys)
    if decision.axis == "z":
        converted = z_up_to_y_up(poses, transl, root_joint)
        poses, transl = converted.poses, converted.transl
        notes.append(f"converted to Y-up ({decision.reason})")
    else:
        notes.append(f"kept as is ({decision.reason})")
    return PoseSequence(poses, transl, rate, tuple(notes), source)


def _declared_axis(value: object, source: str) -> str | None:
    if value is None:
        return None
    arr = np.asarray(value)
    if arr.dtype.kind not in "US" or arr.size != 1:
        raise InvalidInputError(f"up_axis is {arr!r}", "up_axis 'y' or 'z' (a string)", source=source)
    text = arr.reshape(()).item()
    return text.decode("ascii", "replace") if isinstance(text, bytes) else str(text)


def _sequence_from_fits(fits: list[Fit], source: str) -> tuple[np.ndarray, np.ndarray]:
    if not fits:
        raise InvalidInputError("no frames found", SEQUENCE_ACCEPTED, source=source)
    if len(fits) > MAX_FRAMES:
        raise ResourceLimitError(f"{len(fits)} frames", f"at most {MAX_FRAMES} frames", source)
    return np.stack([f.pose for f in fits]), np.stack([f.transl for f in fits])


def _frame_from_npz(file: Path | bytes, source: str) -> Fit:
    arrays = read_npz(file, FRAME_ACCEPTED, source, keys=("pose", *TRANSL_KEYS)).arrays
    if "pose" not in arrays:
        raise InvalidInputError("no 'pose' key", FRAME_ACCEPTED, source)
    key = next((k for k in TRANSL_KEYS if k in arrays), None)
    if key is None:
        raise InvalidInputError("no 'transl' key", FRAME_ACCEPTED, source)
    return fit_from_arrays(arrays["pose"], arrays[key], source)


def read_frame_folder(
    path: str | Path, up_axis: UpAxis = "auto", fps: float | None = None, root_joint: np.ndarray | None = None
) -> PoseSequence:
    """A folder of per-frame npz files (not recursive), in natural order of their names."""
    folder = Path(path)
    source = str(folder)
    if not folder.is_dir():
        raise InvalidInputError("not a folder", SEQUENCE_ACCEPTED, source)
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() == ".npz" and not p.name.startswith(".")),
        key=lambda p: natural_key(p.name),
    )
    if not files:
        raise InvalidInputError("the folder holds no .npz frame files", FRAME_ACCEPTED + " per frame", source)
    if len(files) > MAX_FRAMES:
        raise ResourceLimitError(f"{len(files)} frame files", f"at most {MAX_FRAMES} frames", source)
    poses, transl = _sequence_from_fits([_frame_from_npz(p, str(p)) for p in files], source)
    return _finish(poses, transl, fps, None, up_axis, None, (), root_joint, source, [f"{len(files)} frame files"])


def read_frame_zip(
    path: str | Path, up_axis: UpAxis = "auto", fps: float | None = None, root_joint: np.ndarray | None = None
) -> PoseSequence:
    """A zip of per-frame npz files, in natural order of their member names."""
    source = str(path)
    try:
        archive = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise InvalidInputError("file not found", SEQUENCE_ACCEPTED, source) from None
    except (OSError, zipfile.BadZipFile) as err:
        raise InvalidInputError(f"cannot be parsed as a zip archive ({err})", SEQUENCE_ACCEPTED, source) from None
    with archive:
        check_member_names(archive, SEQUENCE_ACCEPTED, source)
        members = [
            m
            for m in archive.infolist()
            if not m.is_dir()
            and m.filename.lower().endswith(".npz")
            and not m.filename.startswith("__MACOSX/")
            and not Path(m.filename).name.startswith(".")
        ]
        if not members:
            raise InvalidInputError("the zip holds no .npz frame files", FRAME_ACCEPTED + " per frame", source)
        if len(members) > MAX_FRAMES:
            raise ResourceLimitError(f"{len(members)} frame files", f"at most {MAX_FRAMES} frames", source)
        members.sort(key=lambda m: natural_key(m.filename))
        fits = []
        for m in members:
            name = f"{source}:{m.filename}"
            if m.file_size > MAX_FRAME_MEMBER_BYTES:
                raise ResourceLimitError(f"{m.file_size} bytes", f"frames of at most {MAX_FRAME_MEMBER_BYTES}", name)
            check_ratio(m, SEQUENCE_ACCEPTED, name)  # before it is inflated into memory
            try:
                data = archive.read(m)
            except (OSError, zipfile.BadZipFile, RuntimeError) as err:
                raise InvalidInputError(f"cannot extract ({err})", SEQUENCE_ACCEPTED, name) from None
            fits.append(_frame_from_npz(data, name))
    poses, transl = _sequence_from_fits(fits, source)
    return _finish(poses, transl, fps, None, up_axis, None, (), root_joint, source, [f"{len(fits)} frame files"])


def read_motion_npz(
    path: str | Path, up_axis: UpAxis = "auto", fps: float | None = None, root_joint: np.ndarray | None = None
) -> PoseSequence:
    """An AMASS-style npz (``poses``, ``trans``, ``mocap_framerate``) or a single-frame npz."""
    source = str(path)
    wanted = ("poses", "pose", *TRANSL_KEYS, *FPS_KEYS, "up_axis")
    contents = read_npz(path, SEQUENCE_ACCEPTED, source, keys=wanted)
    arrays = contents.arrays
    declared = _declared_axis(arrays.get("up_axis"), source)
    file_fps = next((arrays[k] for k in FPS_KEYS if k in arrays), None)
    if "poses" not in arrays and "pose" in arrays:
        key = next((k for k in TRANSL_KEYS if k in arrays), None)
        if key is None:
            raise InvalidInputError("a single-frame npz without a 'transl' key", FRAME_ACCEPTED, source)
        frame = fit_from_arrays(arrays["pose"], arrays[key], source)
        return _finish(
            frame.pose[None],
            frame.transl[None],
            fps,
            file_fps,
            up_axis,
            declared,
            contents.keys,
            root_joint,
            source,
            ["a single frame"],
        )
    if "poses" not in arrays:
        raise InvalidInputError(f"no 'poses' key (keys: {list(contents.keys)[:10]})", AMASS_ACCEPTED, source)
    key = next((k for k in TRANSL_KEYS if k in arrays), None)
    if key is None:
        raise InvalidInputError(f"no 'trans' key (keys: {list(contents.keys)[:10]})", AMASS_ACCEPTED, source)
    poses, note = to_smpl_poses(arrays["poses"], source, amass_lengths=True)
    notes = [note] if note else []
    return _finish(poses, arrays[key], fps, file_fps, up_axis, declared, contents.keys, root_joint, source, notes)


def _json_frames(frames: list[Any], source: str) -> tuple[np.ndarray, np.ndarray]:
    fits = []
    for i, frame in enumerate(frames):
        name = f"{source}: frame {i}"
        if not isinstance(frame, dict) or "pose" not in frame:
            raise InvalidInputError("is not an object with 'pose' and 'transl'", JSON_ACCEPTED, name)
        key = next((k for k in TRANSL_KEYS if k in frame), None)
        if key is None:
            raise InvalidInputError("has no 'transl'", JSON_ACCEPTED, name)
        fits.append(fit_from_arrays(frame["pose"], frame[key], name))
    return _sequence_from_fits(fits, source)


def read_pose_json(
    path: str | Path, up_axis: UpAxis = "auto", fps: float | None = None, root_joint: np.ndarray | None = None
) -> PoseSequence:
    """A JSON pose sequence (see the module docstring); a too deeply nested file is refused (see
    :mod:`fite_core.data.json_text`)."""
    source = str(path)
    with nesting_guard(JSON_ACCEPTED, source):
        return _pose_json(read_json(path, JSON_ACCEPTED, source), up_axis, fps, root_joint, source)


def _pose_json(
    obj: Any, up_axis: UpAxis, fps: float | None, root_joint: np.ndarray | None, source: str
) -> PoseSequence:
    meta: dict[str, Any] = obj if isinstance(obj, dict) else {}
    if isinstance(obj, list):
        poses, transl = _json_frames(obj, source)
    elif isinstance(obj, dict) and isinstance(obj.get("frames"), list):
        poses, transl = _json_frames(obj["frames"], source)
    elif isinstance(obj, dict) and "poses" in obj:
        key = next((k for k in TRANSL_KEYS if k in obj), None)
        if key is None:
            raise InvalidInputError("no 'transl' field", JSON_ACCEPTED, source)
        poses, _ = to_smpl_poses(obj["poses"], source)
        transl = obj[key]
    else:
        raise InvalidInputError("neither 'poses' nor a list of frames", JSON_ACCEPTED, source)
    declared = meta.get("up_axis")
    if declared is not None and not isinstance(declared, str):
        raise InvalidInputError(f"up_axis is {reprlib.repr(declared)}", "up_axis 'y' or 'z' (a string)", source)
    return _finish(poses, transl, fps, meta.get("fps"), up_axis, declared, (), root_joint, source, [])


def load_pose_sequence(
    path: str | Path,
    up_axis: UpAxis = "auto",
    fps: float | None = None,
    root_joint: Float[np.ndarray, " 3"] | None = None,
) -> PoseSequence:
    """Read any accepted pose sequence (module docstring); raises one :class:`InvalidInputError`.

    Args:
        path: a folder, .zip, .npz or .json.
        up_axis: "auto" (the rule of the module docstring), "y" (no conversion) or "z" (convert).
        fps: frame rate used when the file has none (default 30).
        root_joint: rest position of the body's root joint, for the exact Z-up translation.
    """
    p = Path(path)
    if p.is_dir():
        return read_frame_folder(p, up_axis, fps, root_joint)
    suffix = p.suffix.lower()
    readers = {".zip": read_frame_zip, ".npz": read_motion_npz, ".json": read_pose_json}
    if suffix not in readers:
        problem = "not found" if not p.exists() else f"unknown pose-sequence file type {suffix or '(no suffix)'!r}"
        raise InvalidInputError(problem, SEQUENCE_ACCEPTED, str(p))
    return readers[suffix](p, up_axis, fps, root_joint)


def save_pose_sequence(path: str | Path, sequence: PoseSequence) -> Path:
    """Write a sequence as .npz (poses/trans/mocap_framerate, up_axis "y") or .json, atomically."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        return save_npz_atomic(path, **sequence.to_npz_dict())
    if path.suffix.lower() == ".json":
        obj = {
            "poses": sequence.poses.tolist(),
            "transl": sequence.transl.tolist(),
            "fps": sequence.fps,
            "up_axis": "y",
        }
        with atomic_open(path, "w") as fh:
            json.dump(obj, fh)
        return path
    raise InvalidInputError(f"cannot write a pose sequence as {path.suffix!r}", ".npz or .json", str(path))


def builtin_motion(name: str = "dance") -> PoseSequence:
    """A motion shipped with the package (``"dance"``: 127 frames of a real dance at 60 fps, Y-up)."""
    if name not in BUILTIN_MOTIONS:
        raise InvalidInputError(f"no built-in motion {name!r}", f"one of {sorted(BUILTIN_MOTIONS)}")
    return load_pose_sequence(_MOTIONS_DIR / BUILTIN_MOTIONS[name])


__all__ = [
    "AMASS_METADATA_KEYS",
    "BUILTIN_MOTIONS",
    "PoseSequence",
    "builtin_motion",
    "load_pose_sequence",
    "natural_key",
    "read_frame_folder",
    "read_frame_zip",
    "read_motion_npz",
    "read_pose_json",
    "save_pose_sequence",
]
