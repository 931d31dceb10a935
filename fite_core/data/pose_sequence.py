"""The pose sequence (a motion to animate an avatar with) and the rules its readers share.

Dimension legend: T frames, D pose values per frame in a file (72, 156 or 66).

Rules:
- frame rate: the file's (``mocap_framerate``/``mocap_frame_rate``/``fps``), else the caller's
  ``fps``, else :data:`DEFAULT_FPS` (30), noted;
- pose lengths: 72 values per frame (24 SMPL joints x 3); AMASS-style npz files may also hold 156
  (SMPL-H: the first 66 = 22 body joints are kept) or 66 (22 joints) values per frame, and the two
  SMPL hand joints (22, 23) are then set to zero (noted);
- up axis, see :func:`resolve_up_axis`: Z-up motion is converted to Y-up by
  :func:`fite_core.data.axes.z_up_to_y_up`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from jaxtyping import Float

from fite_core.data.fit import Fit
from fite_core.data.validate import (
    NUM_JOINTS,
    POSE_DIM,
    check_angles,
    check_finite,
    check_numeric,
    check_translation_units,
)
from fite_core.errors import InvalidInputError, ResourceLimitError, ShapeError

UpAxis = Literal["auto", "y", "z"]
UP_AXES: tuple[str, ...] = ("auto", "y", "z")
DEFAULT_FPS = 30.0
MAX_FPS = 1000.0
MAX_FRAMES = 100_000
BODY_JOINTS = 22  # SMPL joints 0..21 are shared by SMPL, SMPL-H and SMPL-X; 22, 23 are SMPL's hands
SMPLH_POSE_DIM = 156
BODY_POSE_DIM = 3 * BODY_JOINTS  # 66
# Keys that only AMASS's own files carry: their presence marks a Z-up AMASS file.
AMASS_METADATA_KEYS: tuple[str, ...] = ("gender", "betas", "dmpls", "surface_model_type")
POSES_ACCEPTED = f"{POSE_DIM} values per frame ({NUM_JOINTS} joints x 3, axis-angle, radians)"
AMASS_POSES_ACCEPTED = (
    f"{POSE_DIM} values per frame ({NUM_JOINTS} joints x 3), {SMPLH_POSE_DIM} (SMPL-H: the first "
    f"{BODY_POSE_DIM} are kept) or {BODY_POSE_DIM} ({BODY_JOINTS} joints); the 2 hand joints are then set to zero"
)


@dataclass(frozen=True)
class UpAxisDecision:
    """The up axis of a motion file and why it was chosen."""

    axis: Literal["y", "z"]
    reason: str


def resolve_up_axis(requested: str, declared: str | None = None, keys: tuple[str, ...] = ()) -> UpAxisDecision:
    """The up axis of a motion, by the first rule that applies:

    1. ``requested`` is ``"y"`` or ``"z"``: that axis (the caller knows);
    2. the file declares it (an npz key or JSON field ``up_axis`` holding ``"y"`` or ``"z"``);
    3. the npz holds one of AMASS's metadata keys (:data:`AMASS_METADATA_KEYS`: ``gender``, ``betas``,
       ``dmpls``, ``surface_model_type``): ``"z"``, as AMASS is Z-up;
    4. otherwise ``"y"`` (SMPL's convention; e.g. the plain ``poses``/``trans``/``mocap_framerate``
       layout of the shipped dance, and every per-frame npz or JSON file).
    """
    if requested not in UP_AXES:
        raise InvalidInputError(f"up_axis = {requested!r}", f"one of {UP_AXES}")
    if requested in ("y", "z"):
        return UpAxisDecision(requested, f"{requested.upper()}-up as requested")  # type: ignore[arg-type]
    if declared is not None:
        value = declared.strip().lower()
        if value not in ("y", "z"):
            raise InvalidInputError(f"the file declares up_axis {declared!r}", "up_axis 'y' or 'z'")
        return UpAxisDecision(value, f"{value.upper()}-up as declared in the file")  # type: ignore[arg-type]
    found = [k for k in AMASS_METADATA_KEYS if k in keys]
    if found:
        return UpAxisDecision("z", f"Z-up: AMASS metadata key {found[0]!r} present")
    return UpAxisDecision("y", "Y-up: no AMASS metadata keys and no declared up_axis")


def to_smpl_poses(
    poses: object, source: str | None, amass_lengths: bool = False
) -> tuple[Float[np.ndarray, "T 72"], str | None]:
    """T x 72 poses from T x D values; returns the poses and a note when hand joints were zero-padded."""
    accepted = AMASS_POSES_ACCEPTED if amass_lengths else POSES_ACCEPTED
    arr = check_numeric("poses", poses, source, accepted)
    if arr.ndim != 2:
        raise ShapeError(f"poses have shape {arr.shape}", f"T x D with D = {accepted}", source=source)
    d = arr.shape[1]
    if d == POSE_DIM:
        return arr, None
    if amass_lengths and d in (SMPLH_POSE_DIM, BODY_POSE_DIM):
        out = np.zeros((arr.shape[0], POSE_DIM))
        out[:, :BODY_POSE_DIM] = arr[:, :BODY_POSE_DIM]
        kind = "SMPL-H (156)" if d == SMPLH_POSE_DIM else "22-joint (66)"
        return out, f"{kind} poses: kept the first {BODY_POSE_DIM} values, set the 2 hand joints to zero"
    raise ShapeError(f"poses have {d} values per frame", accepted, source=source)


def check_fps(fps: object, source: str | None) -> float:
    accepted = f"a frame rate in (0, {MAX_FPS:g}] frames per second"
    arr = check_numeric("frame rate", fps, source, accepted).reshape(-1)
    if arr.size != 1 or not np.isfinite(arr[0]) or not 0 < arr[0] <= MAX_FPS:
        raise InvalidInputError(f"frame rate is {arr.tolist()}", accepted, source=source)
    return float(arr[0])


def validate_motion(
    poses: Float[np.ndarray, "T 72"], transl: object, source: str | None
) -> tuple[Float[np.ndarray, "T 72"], Float[np.ndarray, "T 3"]]:
    """Check a motion's arrays: shapes, frame counts, finite, radians, metres."""
    p = check_numeric("poses", poses, source, POSES_ACCEPTED)
    t = check_numeric("transl", transl, source, "T x 3 translations (metres)")
    if p.ndim != 2 or p.shape[1] != POSE_DIM:
        raise ShapeError(f"poses have shape {p.shape}", f"T x {POSE_DIM}: {POSES_ACCEPTED}", source=source)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ShapeError(f"transl has shape {t.shape}", "T x 3 translations (metres)", source=source)
    if p.shape[0] != t.shape[0]:
        raise ShapeError(
            f"mismatched frame counts: poses have {p.shape[0]} frames, transl has {t.shape[0]}",
            "one translation per pose (the same number of frames)",
            source=source,
        )
    if p.shape[0] == 0:
        raise InvalidInputError("the sequence has no frames", "at least one frame", source=source)
    if p.shape[0] > MAX_FRAMES:
        raise ResourceLimitError(f"the sequence has {p.shape[0]} frames", f"at most {MAX_FRAMES} frames", source)
    check_finite("poses", p, source)
    check_finite("transl", t, source)
    check_angles("poses", p, source)
    check_translation_units("transl", t, source)
    return p, t


@dataclass(frozen=True, eq=False)
class PoseSequence:
    """A motion: one SMPL pose and translation per frame, Y-up, metres.

    Attributes:
        poses: axis-angle poses, radians (joint 0 = global orientation).
        transl: body translations, metres.
        fps: frames per second (:data:`DEFAULT_FPS` when the source had none).
        notes: what the reader did (conversions, padding, defaults), in words.
        source: the file or folder it came from.
    """

    poses: Float[np.ndarray, "T 72"]
    transl: Float[np.ndarray, "T 3"]
    fps: float = DEFAULT_FPS
    notes: tuple[str, ...] = ()
    source: str | None = None

    def __post_init__(self) -> None:
        p, t = validate_motion(self.poses, self.transl, self.source)
        object.__setattr__(self, "poses", p)
        object.__setattr__(self, "transl", t)
        object.__setattr__(self, "fps", check_fps(self.fps, self.source))

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps

    def frame(self, index: int) -> Fit:
        """Frame ``index`` as a :class:`Fit`."""
        if not -self.num_frames <= index < self.num_frames:
            raise InvalidInputError(f"frame {index}", f"0 to {self.num_frames - 1}", self.source)
        return Fit(pose=self.poses[index].copy(), transl=self.transl[index].copy())

    def subsample(self, step: int, start: int = 0) -> PoseSequence:
        """Every ``step``-th frame from ``start`` (the frame rate divided accordingly)."""
        if step < 1 or not 0 <= start < self.num_frames:
            raise InvalidInputError(f"step {step}, start {start}", f"step >= 1, start in [0, {self.num_frames - 1}]")
        sl = slice(start, None, step)
        return PoseSequence(self.poses[sl], self.transl[sl], self.fps / step, self.notes, self.source)

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        """Arrays of the plain Y-up npz layout (``up_axis`` = "y" declared, so it reads back unconverted)."""
        return {
            "poses": self.poses.astype(np.float32),
            "trans": self.transl.astype(np.float32),
            "mocap_framerate": np.array(self.fps, dtype=np.float32),
            "up_axis": np.array("y"),
        }
