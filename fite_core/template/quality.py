"""How good a template is: volumetric IoU against a reference shape, and slice topology.

:func:`template_quality` measures a template against the ground truth a ``fite synth`` outfit
folder holds.

Dimension legend: Q query points, V vertices, F faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.errors import InvalidInputError
from fite_core.synthetic.generator import CANONICAL_FRAMES_FILE, CANONICAL_MESH_FILE
from fite_core.template.sampling import inside_mask

DEFAULT_IOU_POINTS = 200_000
BOX_PADDING_M = 0.05
MID_SHIN_FRACTION = 0.16


@dataclass(frozen=True)
class VolumeIoU:
    """Volumetric IoU of two closed meshes, estimated on uniform points in their joint box."""

    iou: float
    precision: float  # fraction of the prediction's volume inside the reference
    recall: float  # fraction of the reference's volume inside the prediction
    num_points: int


def volumetric_iou(
    pred_vertices: Float[np.ndarray, "V 3"],
    pred_faces: Int[np.ndarray, "F 3"],
    ref_vertices: Float[np.ndarray, "W 3"],
    ref_faces: Int[np.ndarray, "G 3"],
    num_points: int = DEFAULT_IOU_POINTS,
    seed: int = 0,
) -> VolumeIoU:
    """IoU of the volumes of two closed meshes (generalised winding numbers at random points)."""
    if num_points < 1000:
        raise InvalidInputError(f"num_points = {num_points}", "at least 1000 points for a meaningful IoU")
    lo = np.minimum(pred_vertices.min(0), ref_vertices.min(0)) - BOX_PADDING_M
    hi = np.maximum(pred_vertices.max(0), ref_vertices.max(0)) + BOX_PADDING_M
    q = np.random.default_rng(seed).uniform(lo, hi, size=(num_points, 3))
    a = inside_mask(pred_vertices, pred_faces, q)
    b = inside_mask(ref_vertices, ref_faces, q)
    inter = float((a & b).sum())
    union = float((a | b).sum())
    return VolumeIoU(
        iou=inter / union if union else 1.0,
        precision=inter / max(float(a.sum()), 1.0),
        recall=inter / max(float(b.sum()), 1.0),
        num_points=num_points,
    )


@dataclass(frozen=True)
class TemplateQuality:
    """A template against the ground truth of a ``fite synth`` outfit folder.

    Attributes:
        canonical: IoU against ``gt_canonical.ply`` (the garment without pose-dependent deformation).
        at_template_pose: IoU against the ground truth of the scan the template was extracted for
            (``gt_canonical_frames.npz``: the canonical garment with that frame's hem swing and
            wrinkles). Paper Eq. 7 extracts the canonical shape *conditioned on that pose*, so this
            is the shape a perfect stage one returns; ``None`` if the folder has no such file or the
            template's scan is not in it.
        template_scan: the scan (relative to the outfit folder) the template was extracted for.
        mid_shin_loops: closed loops of the template in the horizontal plane at mid-shin height of
            the canonical body (a dress that joins the legs has 1, bare legs 2); ``None`` without a
            body in the template.
    """

    canonical: VolumeIoU
    at_template_pose: VolumeIoU | None
    template_scan: str | None
    mid_shin_loops: int | None


def mid_shin_height(body_vertices: Float[np.ndarray, "V 3"]) -> float:
    """Mid-shin height of an upright (Y-up) body: 16% of its height above its lowest point (adult
    proportions: ankles at ~4.5%, knees at ~28%)."""
    lo, hi = float(body_vertices[:, 1].min()), float(body_vertices[:, 1].max())
    return lo + MID_SHIN_FRACTION * (hi - lo)


def template_quality(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    outfit_dir: str | Path,
    template_scan: str | Path | None = None,
    body_vertices: Float[np.ndarray, "W 3"] | None = None,
    num_points: int = DEFAULT_IOU_POINTS,
    seed: int = 0,
) -> TemplateQuality:
    """IoUs and the mid-shin slice of a template mesh against a ``fite synth`` outfit folder.

    Raises:
        InvalidInputError: the folder has no ``gt_canonical.ply``.
    """
    from fite_core.data.mesh_io import load_mesh
    from fite_core.synthetic.extract import section_loops

    root = Path(outfit_dir)
    gt_path = root / CANONICAL_MESH_FILE
    if not gt_path.is_file():
        raise InvalidInputError(
            f"no {CANONICAL_MESH_FILE} in {str(root)!r}", "an outfit folder written by `fite synth`"
        )
    gt = load_mesh(gt_path)
    canonical = volumetric_iou(vertices, faces, gt.vertices, gt.faces, num_points, seed)
    rel = None
    at_pose = None
    if template_scan is not None:
        scan = Path(template_scan)
        rel = f"{scan.parent.name}/{scan.name}"
        frames_path = root / CANONICAL_FRAMES_FILE
        if frames_path.is_file():
            with np.load(frames_path, allow_pickle=False) as data:
                files = [str(f) for f in data["files"]]
                if rel in files:
                    posed_gt = data["vertices"][files.index(rel)].astype(np.float64)
                    at_pose = volumetric_iou(vertices, faces, posed_gt, gt.faces, num_points, seed)
    loops = None
    if body_vertices is not None:
        loops = section_loops(np.asarray(vertices), np.asarray(faces), mid_shin_height(body_vertices))
    return TemplateQuality(canonical=canonical, at_template_pose=at_pose, template_scan=rel, mid_shin_loops=loops)
