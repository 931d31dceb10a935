"""Build the free built-in default body ``fite_core/body/assets/default_body.npz`` from Anny.

Anny (PyPI ``anny``, Apache-2.0 code by NAVER Corp., CC0 MakeHuman assets) is a build-time
dependency only: nothing in ``fite_core`` imports it. This script turns Anny's default body into
an SMPL-compatible :class:`fite_core.body.model.BodyModel`:

1. Build Anny's body: its default phenotype except ``height`` 0.6 (a 1.73 m body, close to
   SMPL's neutral template), the 104-bone ``anny`` rig, the triangulated ``anny`` mesh.
2. Re-pose it with Anny's own skinning into an SMPL-like T-pose: each arm is straightened along
   ±X (shoulder, elbow, wrist and knuckles on one horizontal line), palms down (thumb forward);
   each leg is turned about the hip to lean outward by 2.5 degrees (Anny: about 5), the feet
   kept flat and pointing forward; the little toes are splayed by 6 degrees, which removes an
   interpenetration of the 4th and 5th toes in Anny's mesh; spine, neck and head keep Anny's pose.
3. Merge Anny's per-bone weights into the 24 SMPL joints (:func:`smpl_joint_of_bone`: each Anny bone
   goes to one SMPL joint, weights summed) and place each SMPL joint at the head of its Anny
   bone (:data:`JOINT_ANCHORS`; the feet at the toe bases, the hands at the knuckles).
4. Change axes from Anny's (Z up, facing -Y, left at +X) to SMPL's (Y up, facing +Z, left at
   +X), metres, and move the body so the pelvis joint lies where SMPL's rest pelvis lies.
5. Keep the one closed body surface (drop the eyes and the mouth parts, separate closed shells;
   the body surface itself is already closed, no hole needs filling) and check it: watertight,
   edge-manifold, consistently wound, positive volume, no self-intersection.
6. Smooth the merged weights over the body surface (:func:`smooth_weights`: surface heat flow,
   diffusion length :data:`WEIGHT_SMOOTHING_LENGTH` = 4 cm, cotangent Laplacian, all 24 joints at
   once; clipped to >= 0, weights below 1e-3 dropped, rows renormalised). Anny's MakeHuman weights
   switch between joints within about 1 cm (surface gradients |∇w| up to 277 per metre, p99 104
   over the faces where they vary); SMPL's blend over several centimetres, and the diffused
   skinning field (issue 3) assumes such a body. After smoothing: p99 11, max 13 per metre
   (10-90 % ramps of about 10 cm). The length was chosen by measurement (1 to 6 cm tried):
   it is the smallest of them with which the field's 2 cm normal-offset figure passes at 128³,
   while weights spread at most about 3 cm beyond their old support at 0.2 (6 cm at 0.05) and a
   hip's weight crosses the crotch by 2 cm at 0.07 (surface diffusion joins the two legs there).
7. Make the rest body exactly left/right symmetric: Anny's mesh has a mirror-symmetric topology
   (the mirror x -> -x of every vertex is another vertex within 1e-5 m, an involution); vertex
   positions, joint positions and the weights (with the left/right joint swap) are averaged with
   their mirror images.
8. Save (:func:`save_body`: compressed npz, float32; the shape directions in float16).
9. Add a shape space (tools/body_shape_space.py, SMPL's ``shapedirs`` and ``J_regressor``):
   10 principal components of 400 Anny bodies sampled over Anny's phenotype parameters, about
   this body (betas = 0 is this body), each body at betas ±2 checked. ``--shape-only`` keeps an
   already built body and recomputes only this step.

Environment (once, offline afterwards; anny caches its parsed assets under ~/.cache/anny, the
first construction takes about a minute)::

    python3.11 -m venv /tmp/anny-venv
    /tmp/anny-venv/bin/pip install torch==2.13.0 anny==0.6.2 trimesh==5.2.4 scipy==1.17.1 \\
        jaxtyping==0.3.11 numpy==2.4.6
    # (on a machine without the local CPU build of torch, add
    #  --extra-index-url https://download.pytorch.org/whl/cpu)

Run from the repository root (the script puts the root on ``sys.path`` to use ``fite_core``)::

    /tmp/anny-venv/bin/python tools/build_default_body.py [--out fite_core/body/assets/default_body.npz]

Dimension legend: V vertices, F faces, K Anny bones, J SMPL joints (24).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from fite_core.atomic import save_npz_atomic  # noqa: E402
from fite_core.body.joints import (  # noqa: E402
    JOINT_INDEX,
    NUM_SMPL_JOINTS,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
)
from fite_core.body.loaders import load_body_npz  # noqa: E402
from fite_core.body.model import BodyModel  # noqa: E402
from tools.body_mesh_ops import (  # noqa: E402
    MIRROR_MATCH_TOLERANCE,
    MIRROR_X,
    WEIGHT_SMOOTHING_LENGTH,
    check_mesh,
    largest_component,
    mirror_correspondence,
    smooth_weights,
    symmetrize,
    weight_gradient_stats,
)
from tools.body_shape_space import NUM_COMPONENTS, NUM_SAMPLES, Topology, build_shape_space  # noqa: E402

log = logging.getLogger("build_default_body")

DEFAULT_OUT = REPO_ROOT / "fite_core" / "body" / "assets" / "default_body.npz"
BODY_NAME = "anny-default"

# Anny's axes (Z up, facing -Y, left at +X) to SMPL's (Y up, facing +Z, left at +X): a proper
# rotation of -90 degrees about X, (x, y, z) -> (x, z, -y).
ANNY_TO_SMPL_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# SMPL's neutral template has its rest pelvis joint about 0.22 m below the origin, on the
# mid-line; the body is moved so that its pelvis joint lies there (x = 0, y = this, z kept).
SMPL_REST_PELVIS_Y = -0.22
# Anny's phenotype (every other phenotype value is Anny's default, 0.5): height 0.6 gives a
# 1.73 m body, close to SMPL's neutral template, so SMPL motions keep their proportions.
ANNY_PHENOTYPE: dict[str, float] = {"height": 0.6}
# Anny's axes: the direction the body faces (-Y), the body's left (+X) and up (+Z).
ANNY_FORWARD = np.array([0.0, -1.0, 0.0])
ANNY_LEFT = np.array([1.0, 0.0, 0.0])
ANNY_UP = np.array([0.0, 0.0, 1.0])
# T-pose legs: the hip-to-ankle line leans outward by this angle in the frontal plane (SMPL's
# template: about 1.5 degrees; Anny's rest pose: about 5); the feet keep their orientation.
LEG_SPREAD_DEG = 2.5
# Anny's 4th and 5th toes interpenetrate slightly in its rest mesh; the little toe is turned
# outward about its base by this angle, which separates them.
LITTLE_TOE_SPLAY_DEG = 6.0
SIDES = {"L": 1.0, "R": -1.0}
SMPL_SIDE = {"L": "left", "R": "right"}
# Knuckles (metacarpo-phalangeal heads) of the four fingers; finger1 is the thumb.
KNUCKLE_BONES = ("finger2-1", "finger3-1", "finger4-1", "finger5-1")
TOE_BASE_BONES = ("toe1-1", "toe2-1", "toe3-1", "toe4-1", "toe5-1")
# Weight smoothing (step 6 of the module doc): the standard deviation (metres) of the surface heat
# kernel that diffuses the merged weights, the implicit steps it is integrated in, and the weight
# below which a diffused weight is dropped. The length was chosen by measurement (module doc, step 6).
# Tolerances of the build checks.
REST_REPRODUCTION_TOLERANCE = 1e-6  # metres: identity world-orient deltas must give back the rest mesh
WEIGHT_SUM_TOLERANCE = 1e-6
MIN_HEIGHT, MAX_HEIGHT = 1.6, 1.9


# ----------------------------------------------------------------------------- bone mapping
def smpl_joint_of_bone(label: str) -> str:
    """The SMPL joint an Anny bone's weights are merged into (every Anny bone has exactly one)."""
    base, _, side = label.partition(".")
    if side:
        s = SMPL_SIDE[side]
        if base == "pelvis":
            return "pelvis"
        if base.startswith("upperleg"):
            return f"{s}_hip"
        if base.startswith("lowerleg"):
            return f"{s}_knee"
        if base == "foot":
            return f"{s}_ankle"
        if base.startswith("toe"):
            return f"{s}_foot"
        if base in ("clavicle", "shoulder01"):
            return f"{s}_collar"
        if base.startswith("upperarm"):
            return f"{s}_shoulder"
        if base.startswith("lowerarm"):
            return f"{s}_elbow"
        if base in ("wrist", "finger1-1") or base.startswith("metacarpal"):
            return f"{s}_wrist"  # the palm and the thumb's metacarpal move with the wrist
        if base.startswith("finger"):
            return f"{s}_hand"
        if base == "eye":
            return "head"
    table = {
        "root": "pelvis",
        "spine05": "pelvis",
        "spine04": "pelvis",
        "spine03": "spine1",
        "spine02": "spine2",
        "spine01": "spine3",
        "neck01": "neck",
        "neck02": "neck",
        "neck03": "neck",
        "head": "head",
    }
    if label not in table:
        raise KeyError(f"no SMPL joint for the Anny bone {label!r}")
    return table[label]


# Each SMPL joint sits at the head of one Anny bone (or at the mean of several heads).
JOINT_ANCHORS: dict[str, tuple[str, ...]] = {
    "pelvis": ("root",),
    "spine1": ("spine03",),
    "spine2": ("spine02",),
    "spine3": ("spine01",),
    "neck": ("neck01",),
    "head": ("head",),
}
for _side, _s in SMPL_SIDE.items():
    JOINT_ANCHORS.update(
        {
            f"{_s}_hip": (f"upperleg01.{_side}",),
            f"{_s}_knee": (f"lowerleg01.{_side}",),
            f"{_s}_ankle": (f"foot.{_side}",),
            f"{_s}_foot": tuple(f"{b}.{_side}" for b in TOE_BASE_BONES),
            # SMPL's collar joint lies midway along the clavicle, not at the sterno-clavicular joint
            f"{_s}_collar": (f"clavicle.{_side}", f"shoulder01.{_side}"),
            f"{_s}_shoulder": (f"upperarm01.{_side}",),
            f"{_s}_elbow": (f"lowerarm01.{_side}",),
            f"{_s}_wrist": (f"wrist.{_side}",),
            f"{_s}_hand": tuple(f"{b}.{_side}" for b in KNUCKLE_BONES),
        }
    )


# ----------------------------------------------------------------------------- anny
@dataclass(frozen=True)
class AnnyRest:
    """Anny's default body in its own rest pose and axes (float64)."""

    model: object
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    weights: Float[np.ndarray, "V K"]
    bone_labels: tuple[str, ...]
    bone_parents: tuple[int, ...]
    rest_bone_poses: Float[np.ndarray, "K 4 4"]
    phenotype: dict[str, float]

    @property
    def heads(self) -> Float[np.ndarray, "K 3"]:
        return self.rest_bone_poses[:, :3, 3]

    def index(self, label: str) -> int:
        return self.bone_labels.index(label)


def anny_model() -> object:
    """Anny's model with dense LBS (no NVIDIA Warp kernels needed)."""
    import anny

    return anny.Anny(skinning_method="lbs")


def anny_rest(model: object, phenotype: dict[str, float] | None = None) -> AnnyRest:
    """Anny's body of ``phenotype`` (default :data:`ANNY_PHENOTYPE`) in its rest pose."""
    import torch

    phenotype = dict(ANNY_PHENOTYPE if phenotype is None else phenotype)
    with torch.no_grad():
        rest = model(phenotype_kwargs=phenotype)  # type: ignore[operator]  # no pose
    faces = model.get_triangular_faces().cpu().numpy()  # type: ignore[attr-defined]
    return AnnyRest(
        model=model,
        vertices=rest["rest_vertices"][0].cpu().numpy().astype(np.float64),
        faces=faces.astype(np.int64),
        weights=model.dense_vertex_bone_weights.cpu().numpy().astype(np.float64),  # type: ignore[attr-defined]
        bone_labels=tuple(model.bone_labels),  # type: ignore[attr-defined]
        bone_parents=tuple(int(p) for p in model.bone_parents),  # type: ignore[attr-defined]
        rest_bone_poses=rest["rest_bone_poses"][0].cpu().numpy().astype(np.float64),
        phenotype=phenotype,
    )


def load_anny() -> AnnyRest:
    return anny_rest(anny_model())


def pose_anny_world(rest: AnnyRest, world_rotations: Float[np.ndarray, "K 3 3"]) -> tuple[np.ndarray, np.ndarray]:
    """Pose Anny with its own skinning; each bone's world orientation is rotated by ``world_rotations``.

    Uses Anny's ``world-orient`` parameterisation: bone c takes the world orientation
    ``Q_c R_c`` (``R_c`` its rest orientation) and its head follows its parent.
    Returns the posed vertices and the posed bone heads.
    """
    import torch

    model = rest.model
    deltas = np.tile(np.eye(4), (len(rest.bone_labels), 1, 1))
    deltas[:, :3, :3] = world_rotations @ rest.rest_bone_poses[:, :3, :3]
    deltas[0, :3, 3] = rest.heads[0]
    dtype = model.template_vertices.dtype  # type: ignore[attr-defined]
    with torch.no_grad():
        out = model(
            pose_parameters=torch.as_tensor(deltas[None], dtype=dtype),
            phenotype_kwargs=rest.phenotype,
            pose_parameterization="world-orient",
        )
    return out["vertices"][0].cpu().numpy(), out["bone_poses"][0, :, :3, 3].cpu().numpy()


# ----------------------------------------------------------------------------- T-pose
def rotation_about(axis: Float[np.ndarray, " 3"], angle: float) -> Float[np.ndarray, "3 3"]:
    """Rotation matrix of ``angle`` radians about ``axis`` (right-handed)."""
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def minimal_rotation(a: Float[np.ndarray, " 3"], b: Float[np.ndarray, " 3"]) -> Float[np.ndarray, "3 3"]:
    """The rotation of smallest angle taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        raise ValueError("opposite directions: the minimal rotation is not unique")
    return rotation_about(axis, float(np.arctan2(sin, cos)))


def signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> float:
    """Angle about ``axis`` from ``a`` to ``b`` (both projected on the plane normal to it)."""
    axis = axis / np.linalg.norm(axis)
    a = a - (a @ axis) * axis
    b = b - (b @ axis) * axis
    return float(np.arctan2(np.cross(a, b) @ axis, a @ b))


def tpose_world_rotations(rest: AnnyRest) -> Float[np.ndarray, "K 3 3"]:
    """Per-bone world rotations (Anny axes) taking Anny's rest pose to the T-pose.

    Each arm: the upper arm is turned onto ±X, the elbow straightened about its hinge, the hand
    aligned with the forearm, then the forearm twisted (about ±X) so that the palm faces down
    (thumb forward). Other bones inherit their parent's rotation (identity for the trunk and legs).
    """
    h = rest.heads
    own: dict[int, np.ndarray] = {}
    for side, sign in SIDES.items():
        target = sign * ANNY_LEFT
        i = {b: rest.index(f"{b}.{side}") for b in ("upperarm01", "lowerarm01", "lowerarm02", "wrist")}
        knuckles = np.mean([h[rest.index(f"{b}.{side}")] for b in KNUCKLE_BONES], axis=0)
        q_upper = minimal_rotation(h[i["lowerarm01"]] - h[i["upperarm01"]], target)
        q_fore = minimal_rotation(q_upper @ (h[i["wrist"]] - h[i["lowerarm01"]]), target) @ q_upper
        q_hand = minimal_rotation(q_fore @ (knuckles - h[i["wrist"]]), target) @ q_fore
        thumb_side = q_hand @ (h[rest.index(f"finger2-1.{side}")] - h[rest.index(f"finger5-1.{side}")])
        twist = rotation_about(target, signed_angle(thumb_side, ANNY_FORWARD, target))
        log.info("%s arm: forearm twist %.1f deg", side, np.degrees(signed_angle(thumb_side, ANNY_FORWARD, target)))
        own[i["upperarm01"]] = q_upper
        own[i["lowerarm01"]] = q_fore
        own[i["lowerarm02"]] = twist @ q_fore
        own[i["wrist"]] = twist @ q_hand

        hip, foot = rest.index(f"upperleg01.{side}"), rest.index(f"foot.{side}")
        leg = h[foot] - h[hip]
        lean = float(np.arctan2(sign * leg[0], -leg[2]))  # outward lean in the frontal plane
        own[hip] = rotation_about(ANNY_FORWARD, -sign * (lean - np.radians(LEG_SPREAD_DEG)))
        own[foot] = np.eye(3)  # the feet stay flat and pointing forward
        own[rest.index(f"toe5-1.{side}")] = rotation_about(ANNY_UP, sign * np.radians(LITTLE_TOE_SPLAY_DEG))
        log.info("%s leg: lean %.1f deg -> %.1f deg", side, np.degrees(lean), LEG_SPREAD_DEG)
    rotations = np.zeros((len(rest.bone_labels), 3, 3))
    for k, parent in enumerate(rest.bone_parents):
        if k in own:
            rotations[k] = own[k]
        else:
            rotations[k] = np.eye(3) if parent < 0 else rotations[parent]
    return rotations


# ----------------------------------------------------------------------------- merging
def merge_matrix(bone_labels: tuple[str, ...]) -> Float[np.ndarray, "K J"]:
    """0/1 matrix sending each Anny bone to its SMPL joint."""
    m = np.zeros((len(bone_labels), NUM_SMPL_JOINTS))
    for k, label in enumerate(bone_labels):
        m[k, JOINT_INDEX[smpl_joint_of_bone(label)]] = 1.0
    return m


def smpl_joints(rest: AnnyRest, heads: Float[np.ndarray, "K 3"]) -> Float[np.ndarray, "J 3"]:
    joints = np.zeros((NUM_SMPL_JOINTS, 3))
    for name, anchors in JOINT_ANCHORS.items():
        joints[JOINT_INDEX[name]] = np.mean([heads[rest.index(b)] for b in anchors], axis=0)
    return joints


# ----------------------------------------------------------------------------- build
def tpose_smpl(rest: AnnyRest) -> tuple[Float[np.ndarray, "V 3"], Float[np.ndarray, "J 3"]]:
    """Steps 2 and 4 of the module doc: Anny's vertices (all of them) and the SMPL joints in the
    T-pose, SMPL axes, the pelvis joint at ``(0, SMPL_REST_PELVIS_Y, z)``."""
    tpose_vertices, tpose_heads = pose_anny_world(rest, tpose_world_rotations(rest))
    vertices = tpose_vertices @ ANNY_TO_SMPL_AXES.T
    joints = smpl_joints(rest, tpose_heads) @ ANNY_TO_SMPL_AXES.T
    offset = np.array([-joints[0, 0], SMPL_REST_PELVIS_Y - joints[0, 1], 0.0])
    return vertices + offset, joints + offset


def kept_topology(rest: AnnyRest) -> Topology:
    """Step 5's kept component (as Anny vertex indices) and the mirror image of each kept vertex."""
    num = len(rest.vertices)
    _, _, old_index = largest_component(rest.vertices, rest.faces, np.arange(num))
    new_of_old = -np.ones(num, dtype=np.int64)
    new_of_old[old_index] = np.arange(len(old_index))
    mirror = new_of_old[mirror_correspondence(rest.vertices)[old_index]]
    if (mirror < 0).any():
        raise ValueError("the kept component is not closed under the mirror correspondence")
    return Topology(old_index=old_index, mirror=mirror)


def remap_faces(faces: Int[np.ndarray, "F 3"], old_index: Int[np.ndarray, " V"]) -> Int[np.ndarray, "G 3"]:
    """The faces among the kept vertices, re-indexed."""
    new_of_old = -np.ones(int(faces.max()) + 1, dtype=np.int64)
    new_of_old[old_index] = np.arange(len(old_index))
    kept = new_of_old[faces]
    return kept[(kept >= 0).all(1)]


def build_body(rest: AnnyRest, smoothing_length: float = WEIGHT_SMOOTHING_LENGTH) -> BodyModel:
    log.info("anny: %d vertices, %d faces, %d bones", len(rest.vertices), len(rest.faces), len(rest.bone_labels))
    identity = np.tile(np.eye(3), (len(rest.bone_labels), 1, 1))
    same, _ = pose_anny_world(rest, identity)
    err = np.abs(same - rest.vertices).max()
    if err > REST_REPRODUCTION_TOLERANCE:
        raise RuntimeError(f"identity deltas moved Anny's rest mesh by {err:.2e} m")
    vertices, joints = tpose_smpl(rest)
    weights = rest.weights @ merge_matrix(rest.bone_labels)

    topology = kept_topology(rest)
    vertices, weights = vertices[topology.old_index], weights[topology.old_index]
    faces = remap_faces(rest.faces, topology.old_index)
    mirror = topology.mirror
    asymmetry = np.abs(vertices[mirror] * MIRROR_X - vertices).max()
    log.info("T-pose asymmetry before averaging: %.2e m", asymmetry)
    if asymmetry > MIRROR_MATCH_TOLERANCE:
        raise ValueError(f"the T-pose is not left/right symmetric ({asymmetry:.2e} m)")
    before = weight_gradient_stats(vertices, faces, weights)
    weights = smooth_weights(vertices, faces, weights, length=smoothing_length)
    after = weight_gradient_stats(vertices, faces, weights)
    log.info(
        "weights smoothed over %.3f m: |grad w| p50 %.1f -> %.1f, p99 %.1f -> %.1f, max %.1f -> %.1f 1/m; "
        "varying on %.0f%% -> %.0f%% of the area",
        smoothing_length,
        before.p50,
        after.p50,
        before.p99,
        after.p99,
        before.max,
        after.max,
        100 * before.transition_area_fraction,
        100 * after.transition_area_fraction,
    )
    vertices, weights, joints = symmetrize(vertices, faces, weights, joints, mirror)
    weights = np.clip(weights, 0.0, None)
    weights /= weights.sum(1, keepdims=True)
    check_mesh(vertices, faces)
    body = BodyModel(
        vertices=vertices,
        faces=faces,
        weights=weights,
        joints=joints,
        parents=np.array(SMPL_PARENTS, dtype=np.int64),
        joint_names=SMPL_JOINT_NAMES,
        name=BODY_NAME,
    )
    if not MIN_HEIGHT <= body.height <= MAX_HEIGHT:
        raise ValueError(f"height {body.height:.3f} m outside [{MIN_HEIGHT}, {MAX_HEIGHT}]")
    if body.weight_sum_error() > WEIGHT_SUM_TOLERANCE:
        raise ValueError(f"weight rows deviate from one by {body.weight_sum_error():.2e}")
    log.info("height %.3f m", body.height)
    return body


def with_shape_space(body: BodyModel, rest: AnnyRest, num_samples: int = NUM_SAMPLES) -> BodyModel:
    """Step 9: ``body`` with the shape space of tools/body_shape_space.py (shapedirs, J_regressor)."""
    topology = kept_topology(rest)
    if not np.array_equal(remap_faces(rest.faces, topology.old_index), body.faces):
        raise ValueError("the body's faces are not Anny's kept component: build the body again first")

    def tpose_of(phenotype: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        return tpose_smpl(anny_rest(rest.model, phenotype))

    built = build_shape_space(body, tpose_of, ANNY_PHENOTYPE, topology, num_samples=num_samples)
    log.info(
        "shape space: samples projected on %d components, RMS error %.2f mm",
        NUM_COMPONENTS,
        1000 * built.sample_error_rms,
    )
    return replace(
        body, shape_dirs=built.shape_dirs, joint_regressor=built.joint_regressor, shape_space=built.space, _cache={}
    )


def save_body(body: BodyModel, path: Path) -> Path:
    """Step 8: the body as a compressed npz; shapedirs in float16 (checked exact enough at build time)."""
    arrays = body.to_npz_dict()
    if "shapedirs" in arrays:
        arrays["shapedirs"] = arrays["shapedirs"].astype(np.float16)
    return save_npz_atomic(path, compressed=True, **arrays)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output npz (default: the package asset)")
    parser.add_argument(
        "--smoothing-length",
        type=float,
        default=WEIGHT_SMOOTHING_LENGTH,
        help=f"weight smoothing length in metres, 0 for none (default {WEIGHT_SMOOTHING_LENGTH})",
    )
    parser.add_argument(
        "--shape-only",
        action="store_true",
        help="keep the body in --out as it is and (re)compute only its shape space (step 9)",
    )
    parser.add_argument(
        "--shape-samples",
        type=int,
        default=NUM_SAMPLES,
        help=f"Anny bodies sampled for the shape space (default {NUM_SAMPLES})",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    rest = load_anny()
    body = load_body_npz(args.out) if args.shape_only else build_body(rest, args.smoothing_length)
    body = with_shape_space(body, rest, args.shape_samples)
    path = save_body(body, args.out)
    log.info("wrote %s (%d bytes, fingerprint %s)", path, path.stat().st_size, body.fingerprint())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
