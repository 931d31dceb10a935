"""Poses of the synthetic scans: frames spread over a real motion, with seeded perturbation.

Dimension legend: T motion frames, N chosen frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.body import POSE_DIM
from fite_core.data.poses import builtin_motion, load_pose_sequence
from fite_core.errors import InvalidInputError

MIN_FRAMES = 2  # at least one training and one test frame
# Joint 0 is the global orientation: it is kept as captured; joints 1..23 are perturbed.
FIRST_PERTURBED_JOINT = 1


@dataclass(frozen=True, eq=False)
class Motion:
    """A motion: SMPL poses and translations per frame."""

    poses: Float[np.ndarray, "T 72"]
    transl: Float[np.ndarray, "T 3"]
    name: str

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])


def load_motion(path: str | Path | None = None) -> Motion:
    """A motion from any pose-sequence file of :mod:`fite_core.data.poses`; the built-in dance when ``None``."""
    seq = builtin_motion("dance") if path is None else load_pose_sequence(path)
    name = Path(seq.source).name if seq.source else ("dance_127f.npz" if path is None else Path(path).name)
    return Motion(poses=np.asarray(seq.poses, np.float64), transl=np.asarray(seq.transl, np.float64), name=name)


def check_frame_count(frames: int, motion: Motion) -> None:
    if not MIN_FRAMES <= frames <= motion.num_frames:
        raise InvalidInputError(
            f"frames = {frames}",
            f"{MIN_FRAMES} to {motion.num_frames} frames (even frames train, odd frames test; "
            f"at most the {motion.num_frames} frames of the motion {motion.name})",
        )


def spread_frames(num_frames: int, motion_frames: int) -> Int[np.ndarray, " N"]:
    """``num_frames`` distinct motion frame indices spread evenly from the first to the last."""
    return np.round(np.linspace(0, motion_frames - 1, num_frames)).astype(np.int64)


@dataclass(frozen=True, eq=False)
class FramePoses:
    """The chosen frames: motion indices, perturbed poses and translations."""

    motion_frames: Int[np.ndarray, " N"]
    poses: Float[np.ndarray, "N 72"]
    transl: Float[np.ndarray, "N 3"]
    rest_frame: bool = False  # frame 0 holds the rest pose instead of motion frame 0's joints


def choose_poses(
    motion: Motion,
    frames: int,
    noise_rad: float,
    rng: np.random.Generator,
    rest_pose: Float[np.ndarray, " 72"] | None = None,
) -> FramePoses:
    """Frames spread over ``motion``, joint angles of joints 1..23 perturbed by N(0, noise_rad²).

    With ``rest_pose``, frame 0 takes that pose's joints 1..23 (the root orientation and the
    translation stay the motion's): a calibration scan, as capture sessions begin with one. The
    other frames, and the noise they get, are the same as without it.
    """
    check_frame_count(frames, motion)
    idx = spread_frames(frames, motion.num_frames)
    poses = motion.poses[idx].copy()
    if rest_pose is not None:
        rest = np.asarray(rest_pose, np.float64).reshape(POSE_DIM)
        poses[0, 3 * FIRST_PERTURBED_JOINT :] = rest[3 * FIRST_PERTURBED_JOINT :]
    noise = noise_rad * rng.standard_normal((frames, POSE_DIM - 3 * FIRST_PERTURBED_JOINT))
    poses[:, 3 * FIRST_PERTURBED_JOINT :] += noise
    # Scan files store float32: pose with exactly the values a reader will load.
    return FramePoses(
        motion_frames=idx,
        poses=poses.astype(np.float32).astype(np.float64),
        transl=motion.transl[idx].astype(np.float32).astype(np.float64),
        rest_frame=rest_pose is not None,
    )
