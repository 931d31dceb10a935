"""Body models on the SMPL skeleton: the model, LBS maths, loaders, canonical pose.

The LBS maths live in :mod:`fite_core.body.lbs` (``from fite_core.body import lbs``).
"""

from fite_core.body.canonical import CanonicalPoseConfig, canonical_pose
from fite_core.body.joints import JOINT_INDEX, NUM_SMPL_JOINTS, POSE_DIM, SMPL_JOINT_NAMES, SMPL_PARENTS
from fite_core.body.lbs import LBSOutput, rodrigues, skin_points
from fite_core.body.loaders import DEFAULT_BODY, default_body_path, load_body
from fite_core.body.model import BodyModel

__all__ = [
    "DEFAULT_BODY",
    "JOINT_INDEX",
    "NUM_SMPL_JOINTS",
    "POSE_DIM",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "BodyModel",
    "CanonicalPoseConfig",
    "LBSOutput",
    "canonical_pose",
    "default_body_path",
    "load_body",
    "rodrigues",
    "skin_points",
]
