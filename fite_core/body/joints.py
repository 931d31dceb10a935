"""The SMPL skeleton: 24 joints, their order, names and parent table.

Conventions (SMPL's, followed by every body in this project): Y up, the body faces +Z,
the body's left side is at +X, metres. Pose = 72 axis-angle values, 3 per joint in this
order; joint 0 (pelvis) carries the global orientation.
"""

from __future__ import annotations

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)

SMPL_PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

NUM_SMPL_JOINTS = 24
POSE_DIM = 3 * NUM_SMPL_JOINTS  # 72

JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


def mirror_joint_permutation(names: tuple[str, ...] = SMPL_JOINT_NAMES) -> list[int]:
    """Index of each joint's left/right mirror (itself for joints on the mid-line)."""
    index = {n: i for i, n in enumerate(names)}
    perm = []
    for n in names:
        if n.startswith("left_"):
            perm.append(index["right_" + n[5:]])
        elif n.startswith("right_"):
            perm.append(index["left_" + n[6:]])
        else:
            perm.append(index[n])
    return perm
